"""Build the embedded default memory and task list from LIBERO's task definitions.

    python scripts/build_default_memory.py PATH/TO/data/libero

writes `town_core/data/default_memory.json` (48 entries: the 40 tasks of libero_spatial,
libero_object, libero_goal and libero_10, and the first 8 distinct single pick-and-place tasks of
libero_90) and `town_core/data/libero_tasks.jsonl` (every original LIBERO task: suite, task,
evaluation instruction, goal). Only LIBERO originals are read (MIT, copyright 2023 Lifelong Robot
Learning); LIBERO-Plus rewrites are never copied. The output is deterministic.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from town_core.libero import capsule_matches_goal, pick_place_goals
from town_core.parser import ARTICULATED, CLAUSE_WORDS, parse_task
from town_core.text import match_relation

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
EXTRA_SUITE, EXTRA_COUNT = "libero_90", 8
OUT = Path(__file__).resolve().parent.parent / "town_core" / "data"
LICENSE = (
    "Derived from LIBERO task definitions (bddl files), MIT License, Copyright (c) 2023 Lifelong Robot Learning. "
    "Built by scripts/build_default_memory.py."
)


def core_noun_phrase(obj: str) -> str:
    """The object phrase up to its first clause or relation word ("black bowl between ..." -> "black bowl")."""
    words = obj.split()
    cut = next((i for i, w in enumerate(words) if w in CLAUSE_WORDS or match_relation(words, i)), len(words))
    return " ".join(words[:cut])


def context_for(task: dict[str, object]) -> dict[str, str] | None:
    """The single pick-and-place the task demonstrates, cross-checked against its bddl goal."""
    goal = task["goal"]
    assert isinstance(goal, list)
    if len(goal) != 1 or len(pick_place_goals(goal)) != 1:
        return None
    parse = parse_task(str(task["eval_instruction"]))
    # A spatial task's location clause ("the black bowl in the top drawer of ...") names where the
    # object is, not what is moved: the entry's context is the object's core noun phrase.
    allowed = {"object_clause", "ambiguous_relation", "articulated"}
    obj = core_noun_phrase(parse.obj)
    if not parse.rel or set(parse.issues) - allowed or ARTICULATED & set(f"{obj} {parse.tgt}".split()):
        return None
    if not capsule_matches_goal(obj, parse.tgt, goal):
        return None
    return {"object": obj, "relation": parse.rel, "target": parse.tgt}


def raw_plan(instruction: str, context: dict[str, str] | None) -> str:
    """A step-by-step plan in the style a language planner emits (the text raw_append injects)."""
    if context is None:
        return (
            f"Step 1: identify every object named in the task '{instruction}'. "
            "Step 2: move the gripper to the first object and act on it. "
            "Step 3: repeat for the remaining objects, then check that the goal holds."
        )
    o, r, t = context["object"], context["relation"], context["target"]
    return (
        f"Step 1: move the gripper above the {o}. Step 2: lower the gripper and close it on the {o}. "
        f"Step 3: lift the {o}. Step 4: move it over the {t}. Step 5: place it {r} the {t} and open the gripper."
    )


def entry(task: dict[str, object]) -> dict[str, object]:
    context = context_for(task)
    instruction = str(task["eval_instruction"])
    fields = context or {"object": "", "relation": "", "target": ""}
    return {
        "id": f"{task['suite']}/{task['task']}",
        "description": instruction,
        "context": fields,
        "raw_plan": raw_plan(instruction, context),
        "hint": f"{fields['object']} -> {fields['target']}" if context else instruction,
        "source": {"suite": str(task["suite"]), "task": str(task["task"]), "goal": json.dumps(task["goal"])},
    }


def read_originals(root: Path, suite: str) -> list[dict[str, object]]:
    rows = [json.loads(line) for line in (root / f"{suite}.jsonl").read_text(encoding="utf-8").splitlines() if line]
    return [r for r in rows if r["kind"] == "original"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("libero_dir", type=Path, help="folder with libero_*.jsonl")
    args = parser.parse_args(argv)
    entries = [entry(t) for s in SUITES for t in read_originals(args.libero_dir, s)]
    seen = {e["description"] for e in entries}
    for task in read_originals(args.libero_dir, EXTRA_SUITE):
        if sum(1 for e in entries if e["source"]["suite"] == EXTRA_SUITE) == EXTRA_COUNT:  # type: ignore[index]
            break
        if (
            task["eval_instruction"] in seen
            or context_for(task) is None
            or parse_task(str(task["eval_instruction"])).issues
        ):
            continue
        seen.add(task["eval_instruction"])
        entries.append(entry(task))
    if len(entries) != 48:
        print(f"expected 48 entries, built {len(entries)}", file=sys.stderr)
        return 1
    memory = {
        "format": "town-memory",
        "version": 1,
        "license": LICENSE,
        "description": "TOWN-VLA default memory: 48 LIBERO demonstrations.",
        "entries": entries,
    }
    (OUT / "default_memory.json").write_text(json.dumps(memory, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    tasks = [
        {"suite": t["suite"], "task": t["task"], "instruction": t["eval_instruction"], "goal": t["goal"]}
        for s in (*SUITES, EXTRA_SUITE)
        for t in read_originals(args.libero_dir, s)
    ]
    (OUT / "libero_tasks.jsonl").write_text(
        "".join(json.dumps(t, ensure_ascii=False) + "\n" for t in tasks), encoding="utf-8"
    )
    with_context = sum(1 for e in entries if e["context"]["object"])  # type: ignore[index]
    print(f"wrote 48 entries ({with_context} with a pick-and-place context) and {len(tasks)} tasks to {OUT}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
