"""The language-axis rewriter: deterministic, varied, same task, own wording; and how the grammar reads its output."""

from __future__ import annotations

import collections
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from replay.policy.grammar import Plan, find_mentions, parse_command
from replay.sim.instructions import normalize
from replay.sim.language import PHRASE_TABLES, REWRITER_VERSION, rewrite, rewriter_fingerprint

# The LIBERO task folder, named by TOWN_LIBERO_DIR (never a path outside the repository); the check skips without it.
LIBERO_PLUS = Path(os.environ.get("TOWN_LIBERO_DIR", "/nonexistent"))
SEEDS = range(20)
GROCERIES = ("alphabet soup", "cream cheese", "tomato sauce", "butter", "ketchup", "milk", "orange juice",
             "chocolate pudding", "bbq sauce", "salad dressing")  # fmt: skip

SIM_TASKS = (
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "pick up the black bowl from table center and place it on the plate",
    "pick up the black bowl next to the cookie box and place it on the plate",
    "pick up the black bowl next to the plate and place it on the plate",
    "pick up the black bowl next to the ramekin and place it on the plate",
    "pick up the black bowl on the cookie box and place it on the plate",
    "pick up the black bowl on the ramekin and place it on the plate",
    *(f"pick up the {x} and place it in the basket" for x in GROCERIES),
    "put the bowl on the plate",
    "put the bowl on the stove",
    "put the bowl on top of the cabinet",
    "put the cream cheese in the bowl",
    "put the wine bottle on top of the cabinet",
    "put both the alphabet soup and the cream cheese box in the basket",
    "put both the alphabet soup and the tomato sauce in the basket",
    "put both the cream cheese box and the butter in the basket",
    "put the white mug on the left plate and put the yellow and white mug on the right plate",
)
IDS = [task[:60] for task in SIM_TASKS]


def names_of(plan: Plan) -> set[str]:
    """Every object a plan refers to: objects, targets and location anchors."""
    names: set[str] = set()
    for step in plan.steps:
        names |= {step.obj.name, step.target.name}
        if step.obj.location is not None:
            names |= set(step.obj.location.anchors)
    return names


def test_sim_tasks_are_templates() -> None:
    for task in SIM_TASKS:
        plan = parse_command(task)
        assert plan is not None and plan.mode == "template", task


@pytest.mark.parametrize("task", SIM_TASKS, ids=IDS)
def test_rewrite_is_deterministic_varied_and_new(task: str) -> None:
    rewrites = [rewrite(task, seed) for seed in SEEDS]
    assert rewrites == [rewrite(task, seed) for seed in SEEDS]
    assert len(set(rewrites)) >= 5
    for text in rewrites:
        assert normalize(text).rstrip("?") != normalize(task)
        assert text == " ".join(text.split()) and text


def test_rewrite_does_not_depend_on_the_process() -> None:
    tasks = SIM_TASKS[:3]
    script = (
        "import json, sys; from replay.sim.language import rewrite; "
        f"print(json.dumps([rewrite(t, s) for t in {list(tasks)!r} for s in range(5)]))"
    )
    environment = {**os.environ, "PYTHONHASHSEED": "12345"}
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True, env=environment,
        cwd=Path(__file__).resolve().parents[2],
    )  # fmt: skip
    assert json.loads(result.stdout) == [rewrite(t, s) for t in tasks for s in range(5)]


def test_seeds_and_instructions_both_matter() -> None:
    assert rewrite(SIM_TASKS[0], 0) != rewrite(SIM_TASKS[0], 1) or rewrite(SIM_TASKS[0], 2) != rewrite(SIM_TASKS[0], 3)
    assert rewrite("pick up the milk and place it in the basket", 0) != rewrite(
        "pick up the ketchup and place it in the basket", 0
    )


@pytest.mark.parametrize("task", SIM_TASKS, ids=IDS)
def test_rewrite_keeps_the_task(task: str) -> None:
    plan = parse_command(task)
    assert plan is not None
    allowed = names_of(plan)
    sides = {step.target.side for step in plan.steps} - {None}
    for seed in SEEDS:
        text = rewrite(task, seed)
        mentioned = {ref.name for ref in find_mentions(text)}
        assert mentioned <= allowed, (text, mentioned - allowed)
        for side in sides:
            assert re.search(rf"\b{side}\b", text.lower()), (text, side)


@pytest.mark.parametrize("text", ["turn on the stove", "open the middle drawer of the cabinet", "Do a little dance."])
def test_untemplated_instructions_are_only_wrapped(text: str) -> None:
    for seed in SEEDS:
        out = rewrite(text, seed)
        assert normalize(text) in normalize(out)
        assert normalize(out).rstrip("?") != normalize(text)


def test_fingerprint_names_the_tables() -> None:
    fingerprint = rewriter_fingerprint()
    assert re.fullmatch(r"[0-9a-f]{64}", fingerprint)
    assert rewriter_fingerprint() == fingerprint
    assert REWRITER_VERSION
    assert all(PHRASE_TABLES[key] for key in PHRASE_TABLES)


def _plain(text: str) -> str:
    # LIBERO-Plus drops punctuation ("thats"), so compare on letters, digits and single spaces.
    return " ".join(re.sub(r"[^a-z0-9]+", " ", text.lower().replace("'", "").replace("\u2019", "")).split())


@pytest.mark.skipif(not LIBERO_PLUS.is_dir(), reason="set TOWN_LIBERO_DIR to the LIBERO task folder")
def test_no_libero_plus_sentence_is_copied() -> None:
    sentences: set[str] = set()
    for path in sorted(LIBERO_PLUS.glob("*.jsonl")):
        for line in path.read_text(encoding="utf-8").splitlines():
            row = json.loads(line)
            if row.get("kind") == "language":
                sentences.add(_plain(row["eval_instruction"]))
    assert sentences
    entries = [phrase for phrases in PHRASE_TABLES.values() for phrase in phrases]
    for entry in entries:
        assert _plain(re.sub(r"\{\w+\}", " ", entry)) not in sentences, entry
    # Object descriptions are the distinctive part of a rewrite: none of two words or more (a single word such as
    # "hamper" is just English) may occur inside a LIBERO-Plus sentence.
    corpus = "|".join(f" {s} " for s in sentences)
    for key, phrases in PHRASE_TABLES.items():
        if key.startswith("describe:"):
            for phrase in phrases:
                core = _plain(phrase).removeprefix("the ")
                assert len(core.split()) < 2 or f" {core} " not in corpus, phrase
    for task in SIM_TASKS:
        for seed in SEEDS:
            assert _plain(rewrite(task, seed)) not in sentences


def test_report_how_the_grammar_reads_rewrites(capsys: pytest.CaptureFixture[str]) -> None:
    counts: collections.Counter[str] = collections.Counter()
    for task in SIM_TASKS:
        original = parse_command(task)
        assert original is not None
        wanted = [(s.obj.name, s.relation, s.target.name, s.target.side) for s in original.steps]
        for seed in SEEDS:
            plan = parse_command(rewrite(task, seed))
            if plan is None:
                counts["none"] += 1
                continue
            counts[plan.mode] += 1
            got = [(s.obj.name, s.relation, s.target.name, s.target.side) for s in plan.steps]
            counts[f"{plan.mode}:{'same task' if got == wanted else 'other task'}"] += 1
    total = len(SIM_TASKS) * len(SEEDS)
    shares = {key: counts[key] / total for key in ("template", "keywords", "none")}
    with capsys.disabled():
        print(f"\nrewrites of {len(SIM_TASKS)} sim tasks x {len(SEEDS)} seeds = {total}:")
        for key in ("template", "keywords", "none"):
            print(f"  {key:9s} {shares[key]:.3f} ({counts[key]})")
        for key in sorted(k for k in counts if ":" in k):
            print(f"  {key:24s} {counts[key] / total:.3f} ({counts[key]})")
    assert sum(shares.values()) == pytest.approx(1.0)
    # Like LIBERO-Plus: a real share for the keyword fallback and a real share of instructions it cannot read.
    assert 0.25 <= shares["keywords"] + shares["template"] <= 0.75
