"""`town fuzz`: a clean build passes, planted bugs are found, shrunk, traced and reproduced.

The planted builds live at module level so that the reproducer `town fuzz` writes can import
them by name (`tests.town_fuzz.test_fuzz.SpaceOnRejection`) in a fresh pytest process.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from schema.cli_support import Parser
from schema.hashing import sha256_text
from schema.records import Check
from town_cli.main import main
from town_core.encoders import CachedEncoder
from town_core.interface import Resolution, TownInterface
from town_core.memory import Memory
from town_core.render import prompt_renderer
from town_fuzz.cli import add_arguments as add_fuzz_arguments
from town_fuzz.cli import describe
from town_fuzz.oracle import DEFAULT_EXAMPLES, NO_LEAK
from town_fuzz.reproducer import REPRODUCER_NAME, TRACE_NAME, write_reproducer
from town_fuzz.search import FuzzResult, fuzz
from verifier.scan import check_file
from verifier.spec import word_set

ROOT = Path(__file__).resolve().parents[2]
MakeTown = Callable[..., TownInterface]
# Small budget for clean runs (each example is a MiniLM forward on a new text).
QUICK_EXAMPLES = 40
SEED = 20240611


class SpaceOnRejection(TownInterface):
    """Planted bug: a rejected route's prompt gains a trailing space (hashes kept consistent)."""

    def resolve(self, instruction: str, *, label: str | None = None, input_id: str | None = None) -> Resolution:
        res = super().resolve(instruction, label=label, input_id=input_id)
        if res.state != "rejected":
            return res
        prompt = res.route.resolved_prompt + " "
        route = res.route.model_copy(update={"resolved_prompt": prompt, "resolved_prompt_sha256": sha256_text(prompt)})
        return dataclasses.replace(res, prompt=prompt, prompt_sha256=route.resolved_prompt_sha256, route=route)


class ThirdCandidate(TownInterface):
    """Planted bug: the cascade inspects a third candidate after two rejections (budget counts it)."""

    def resolve(self, instruction: str, *, label: str | None = None, input_id: str | None = None) -> Resolution:
        res = super().resolve(instruction, label=label, input_id=input_id)
        route = res.route
        if route.state != "rejected" or len(route.order) <= len(route.checks):
            return res
        extra = Check(rank=len(route.checks) + 1, entry_id=route.order[len(route.checks)], eligible=False,
                      reasons=route.checks[-1].reasons)  # fmt: skip
        checks = (*route.checks, extra)
        budget = route.budget.model_copy(update={"checks": len(checks)})
        return dataclasses.replace(res, route=route.model_copy(update={"checks": checks, "budget": budget}))


class LeakyStrict(TownInterface):
    """Planted bug: an authorized prompt gains a word of the authorized entry's raw plan."""

    def resolve(self, instruction: str, *, label: str | None = None, input_id: str | None = None) -> Resolution:
        res = super().resolve(instruction, label=label, input_id=input_id)
        route = res.route
        if route.authorized_entry_id is None:
            return res
        plan = self.memory.by_id(route.authorized_entry_id).raw_plan
        extra = sorted(word_set(plan) - word_set(instruction))
        if not extra:
            return res
        text = f"{route.resolved_instruction} {extra[0]}"
        prompt = prompt_renderer(self.config.renderer)(text)
        route = route.model_copy(update={
            "resolved_instruction": text, "resolved_instruction_sha256": sha256_text(text),
            "resolved_prompt": prompt, "resolved_prompt_sha256": sha256_text(prompt),
        })  # fmt: skip
        return dataclasses.replace(res, resolved_instruction=text, prompt=prompt, prompt_sha256=sha256_text(prompt),
                                   route=route)  # fmt: skip


class CrashOnBowl(TownInterface):
    """Planted bug: resolve raises on any instruction that mentions a bowl."""

    def resolve(self, instruction: str, *, label: str | None = None, input_id: str | None = None) -> Resolution:
        if "bowl" in instruction.lower():
            raise IndexError("planted: no bowls")
        return super().resolve(instruction, label=label, input_id=input_id)


def factory_of(
    cls: type[TownInterface], encoder: CachedEncoder, loaded: Memory, **config: object
) -> Callable[[], TownInterface]:
    """Builds `cls` with the shared encoder and an already loaded memory (`config` may name its file)."""
    from town_core.config import TownConfig

    return lambda: cls(TownConfig(**config), memory=loaded, encoder=encoder, run_id="fuzz-test")  # type: ignore[arg-type]


def run_pytest(path: Path) -> subprocess.CompletedProcess[str]:
    """Run a reproducer in a fresh process from the project root (so `town_core` and `tests` import)."""
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)  # fmt: skip


def flagged(result: FuzzResult) -> set[str]:
    """Properties `town-verify`'s scanner flags as violations in the written trace."""
    assert result.trace is not None
    report = check_file(result.trace)
    return {pid for pid, tally in report.tallies.items() if tally.violations}


@pytest.mark.slow
@pytest.mark.parametrize("profile", ["strict", "paper"])
def test_a_clean_run_on_the_real_interface_finds_nothing(
    cached_minilm: CachedEncoder, default_memory: Memory, tmp_path: Path, profile: str
) -> None:
    out = tmp_path / "out"
    result = fuzz(factory_of(TownInterface, cached_minilm, default_memory, profile=profile),
                  examples=QUICK_EXAMPLES, seed=SEED, out=out)  # fmt: skip
    assert result.exit_code == 0 and result.counterexamples == ()
    assert result.examples >= QUICK_EXAMPLES and result.examples_per_second > 0
    assert not out.exists(), "a clean run writes nothing"


@pytest.mark.slow
def test_space_on_rejection_is_found_by_i1_alone_within_the_default_budget(
    cached_minilm: CachedEncoder, default_memory: Memory, tmp_path: Path
) -> None:
    result = fuzz(factory_of(SpaceOnRejection, cached_minilm, default_memory), seed=SEED, out=tmp_path)
    assert result.exit_code == 1
    found = result.counterexample
    assert found is not None and found.properties == ("I1",)
    assert found.route is not None and found.route.state == "rejected"
    # Shrunk: hypothesis minimises toward the empty instruction, which strict rejects.
    assert found.example.instruction == ""
    assert result.examples <= DEFAULT_EXAMPLES
    assert flagged(result) == {"I1"}
    assert result.reproducer == tmp_path / REPRODUCER_NAME and result.trace == tmp_path / TRACE_NAME
    text = result.reproducer.read_text(encoding="utf-8")
    assert "from tests.town_fuzz.test_fuzz import SpaceOnRejection as Interface" in text
    # The oracle's module, not the search's: a reproducer runs without hypothesis.
    assert "from town_fuzz.oracle import property_reasons" in text and "town_fuzz.search" not in text
    assert "where `town_core`, `town_fuzz` and `tests.town_fuzz.test_fuzz` import" in text
    assert "memory=None," in text and "profile='strict'," in text
    run = run_pytest(result.reproducer)
    assert run.returncode == 1, run.stdout + run.stderr
    assert "I1 fails on ''" in run.stdout
    printed = describe(result, "setup")
    assert "property:   I1 (" in printed and "input:      '' (label None)" in printed
    assert str(result.trace) in printed and str(result.reproducer) in printed

    # The same cases against the honest build pass: the reproducer asserts the property, it does not just fail.
    honest = TownInterface(encoder=cached_minilm, memory=default_memory)
    fixed = tmp_path / "fixed" / REPRODUCER_NAME
    fixed.parent.mkdir()
    write_reproducer(fixed, honest, list(result.counterexamples))
    run = run_pytest(fixed)
    assert run.returncode == 0, run.stdout + run.stderr


@pytest.mark.slow
def test_a_third_inspected_candidate_is_found_by_i3_and_c1(
    cached_minilm: CachedEncoder, default_memory: Memory, tmp_path: Path
) -> None:
    memory_file = tmp_path / "my_memory.json"
    entries = [e.model_dump(mode="json") for e in default_memory.entries]
    memory_file.write_text(json.dumps({"format": "town-memory", "version": 1, "entries": entries}), encoding="utf-8")
    factory = factory_of(ThirdCandidate, cached_minilm, default_memory, profile="paper", memory=str(memory_file))
    result = fuzz(factory, seed=SEED, out=tmp_path / "out")
    assert result.exit_code == 1 and result.counterexample is not None
    assert result.counterexample.property_id == "I3"
    assert set(result.counterexample.properties) >= {"I3", "C1"}
    route = result.counterexample.route
    assert route is not None and len(route.checks) == route.budget.checks == 3
    assert flagged(result) >= {"I3", "C1"}
    assert result.reproducer is not None
    text = result.reproducer.read_text(encoding="utf-8")
    assert f"memory={str(memory_file.resolve())!r}," in text and "profile='paper'," in text
    run = run_pytest(result.reproducer)
    assert run.returncode == 1, run.stdout + run.stderr
    assert "I3 fails on" in run.stdout and "above the bound 2" in run.stdout


def test_a_leaked_memory_word_is_found_by_the_no_leak_check(
    cached_minilm: CachedEncoder, default_memory: Memory, tmp_path: Path
) -> None:
    result = fuzz(factory_of(LeakyStrict, cached_minilm, default_memory), seed=SEED, out=tmp_path)
    assert result.exit_code == 1
    leaks = [c for c in result.counterexamples if NO_LEAK in c.properties]
    assert leaks, [c.properties for c in result.counterexamples]
    route = leaks[0].route
    assert route is not None and route.state == "authorized"
    # The verifier sees it too: the capsule no longer matches, and strict makes W1 a violation.
    assert flagged(result) >= {"C3", "W1"}


def test_a_crash_is_a_counterexample_without_a_route(
    cached_minilm: CachedEncoder, default_memory: Memory, tmp_path: Path
) -> None:
    result = fuzz(factory_of(CrashOnBowl, cached_minilm, default_memory), seed=SEED, out=tmp_path)
    found = result.counterexample
    assert result.exit_code == 1 and found is not None
    assert found.properties == ("crash",) and found.route is None
    assert "bowl" in found.example.instruction.lower()
    assert found.findings[0].reasons == ("IndexError: planted: no bowls",)
    assert result.trace is not None and check_file(result.trace).routes == 0
    assert result.reproducer is not None and "('crash', " in result.reproducer.read_text(encoding="utf-8")


@pytest.mark.slow
def test_the_seed_makes_a_run_reproducible(
    cached_minilm: CachedEncoder, default_memory: Memory, tmp_path: Path
) -> None:
    factory = factory_of(ThirdCandidate, cached_minilm, default_memory)
    first = fuzz(factory, examples=60, seed=7, out=tmp_path / "a")
    second = fuzz(factory, examples=60, seed=7, out=tmp_path / "b")
    assert first.counterexample is not None and second.counterexample is not None
    assert first.counterexample.example == second.counterexample.example
    assert first.examples == second.examples


def parse(argv: list[str]) -> argparse.Namespace:
    parser = Parser(prog="town fuzz")
    add_fuzz_arguments(parser)
    return parser.parse_args(argv)


def write(path: Path, text: str) -> str:
    path.write_text(text, encoding="utf-8")
    return str(path)


BAD_INPUTS: list[tuple[str, Callable[[Path], list[str]], int, str]] = [
    ("unknown profile", lambda d: ["--profile", "strcit"], 3, "did you mean 'strict'"),
    ("unknown method", lambda d: ["--method", "twon"], 3, "did you mean 'town'"),
    ("unknown renderer", lambda d: ["--renderer", "openvla"], 3, "did you mean 'openvla-oft'"),
    ("unknown gate", lambda d: ["--admission", "always"], 3, "did you mean 'always_on'"),
    ("no examples", lambda d: ["--examples", "0"], 3, "--examples must be at least 1"),
    ("missing memory", lambda d: ["--memory", str(d / "nope.json")], 2, "cannot read"),
    ("memory not JSON", lambda d: ["--memory", write(d / "m.json", "{oops")], 2, "not valid JSON"),
    ("memory of another format",
     lambda d: ["--memory", write(d / "m.json", '{"format": "x", "version": 1, "entries": []}')], 2, "entries"),
]  # fmt: skip


@pytest.mark.parametrize(("case", "argv", "code", "message"), BAD_INPUTS, ids=[c[0] for c in BAD_INPUTS])
def test_bad_input_exits_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str, argv: Callable[[Path], list[str]], code: int,
    message: str,
) -> None:  # fmt: skip
    assert main(["fuzz", *argv(tmp_path), "--out", str(tmp_path / "out")]) == code
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("town fuzz: ") and message in lines[0], captured.err
    assert not (tmp_path / "out").exists()


def test_a_non_integer_option_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        parse(["--examples", "many"])
    assert exit_info.value.code == 3
    assert "invalid int value: 'many'" in capsys.readouterr().err


CLEAN_RUN = """
import sys
from town_cli.main import main
sys.exit(main(["fuzz", "--examples", "20", "--seed", "1"]))
"""


@pytest.mark.slow
def test_the_command_reports_a_clean_run_and_writes_nothing(tmp_path: Path) -> None:
    """In a fresh process, from an empty folder: no fuzz-out/, no .hypothesis/ (database or constants cache)."""
    run = subprocess.run([sys.executable, "-c", CLEAN_RUN], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("town fuzz: 20 examples, no counterexample") and "examples/s" in run.stdout
    assert "method town, profile strict" in run.stdout
    assert list(tmp_path.iterdir()) == []
