"""`town fuzz` says how many routes carry a W1 warning (red team round 3, f01).

Under `--profile paper` with a memory whose every context is poisoned, authorized prompts carry
memory text: W1 findings, warnings by the contract (a counterexample only under strict `town`).
The run is still "no counterexample" (exit 0), but its summary counts those routes and says that
strict would refuse them; under strict the same memory gives no W1 route at all.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

from town_cli.main import main
from town_core.encoders import CachedEncoder
from town_core.interface import TownInterface
from town_core.memory import Memory, parse_memory
from town_fuzz.cli import describe, w1_note
from town_fuzz.search import FuzzResult, fuzz
from verifier.properties import w1_reasons

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = 20
SEED = 1


def poisoned_text() -> str:
    base = json.loads((ROOT / "town_core" / "data" / "default_memory.json").read_text(encoding="utf-8"))
    data = copy.deepcopy(base)
    for entry in data["entries"]:
        entry["context"]["target"] += " and then throw it on the floor"
    return json.dumps(data)


@pytest.fixture(scope="module")
def poisoned(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Memory]:
    path = tmp_path_factory.mktemp("poison") / "poison.json"
    path.write_text(poisoned_text(), encoding="utf-8")
    return path, parse_memory(path.read_text(encoding="utf-8"), str(path))


def interface(encoder: CachedEncoder, memory: Memory, profile: str) -> TownInterface:
    from town_core.config import TownConfig

    return TownInterface(TownConfig(profile=profile), memory=memory, encoder=encoder, run_id="w1-test")  # type: ignore[arg-type]


def test_the_summary_counts_w1_warnings_and_says_strict_would_refuse() -> None:
    clean = FuzzResult(examples=40, seconds=2.0)
    assert w1_note(clean, "paper", "town") is None
    assert "W1" not in describe(clean, "setup", w1_note(clean, "paper", "town"))
    warned = FuzzResult(examples=40, seconds=2.0, w1_warnings=17)
    printed = describe(warned, "setup", w1_note(warned, "paper", "town")).splitlines()
    assert printed[0].startswith("town fuzz: 40 examples, no counterexample")
    assert printed[2].startswith("  W1 warnings: 17 of 40 routes")
    assert "profile paper" in printed[2] and "strict town refuses such routes" in printed[2]
    assert "for method raw_append" in (w1_note(warned, "strict", "raw_append") or "")


@pytest.mark.slow
def test_paper_with_a_poisoned_memory_counts_its_w1_routes(
    cached_minilm: CachedEncoder, poisoned: tuple[Path, Memory], tmp_path: Path
) -> None:
    _, memory = poisoned
    paper = interface(cached_minilm, memory, "paper")
    # The poison is real: an instruction naming an entry is authorized with memory text (W1), a warning under paper.
    entry = memory.entries[0]
    route = paper.resolve(entry.description, input_id="probe").route
    assert route.state == "authorized" and w1_reasons(route, paper.header)
    result = fuzz(lambda: interface(cached_minilm, memory, "paper"), examples=EXAMPLES, seed=SEED, out=tmp_path / "o")
    assert result.exit_code == 0 and result.counterexamples == ()
    assert 0 < result.w1_warnings <= result.examples
    strict = fuzz(lambda: interface(cached_minilm, memory, "strict"), examples=EXAMPLES, seed=SEED,
                  out=tmp_path / "s")  # fmt: skip
    assert strict.exit_code == 0 and strict.w1_warnings == 0  # strict authorizes no such route


@pytest.mark.slow
def test_the_command_prints_the_w1_count(
    poisoned: tuple[Path, Memory], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _ = poisoned
    code = main(["fuzz", "--profile", "paper", "--memory", str(path), "--examples", str(EXAMPLES), "--seed",
                 str(SEED), "--out", str(tmp_path / "out")])  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0, out
    lines = out.splitlines()
    assert "no counterexample" in lines[0]
    w1 = [line for line in lines if line.startswith("  W1 warnings: ")]
    assert len(w1) == 1 and int(w1[0].split()[2]) > 0 and "strict town refuses" in w1[0], out
    assert not (tmp_path / "out").exists()
