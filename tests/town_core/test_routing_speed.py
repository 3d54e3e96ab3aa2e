"""Issue 13: batched encoding changes no route; `--threads` reaches torch; margins; R1's float tolerance."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from schema.reader import read_trace
from schema.records import Margins, Route
from tests.helpers import ROOT, make_memory
from town_core.config import TownConfig
from town_core.encoders import CachedEncoder, MiniLMEncoder
from town_core.inputs import RouteInput
from town_core.interface import TownInterface
from town_core.libero import libero_tasks
from town_core.margins import adjacent_gap, boundary_gap
from town_core.memory import Memory
from town_core.routing import route_all
from verifier.recompute import FLOAT_TOLERANCE, R1Warning, RecomputeInputs, Recomputer, diff_routes, margin_warnings

# Rewrites of varied token lengths, so that batches mix lengths (and repeat an instruction).
REWRITES = [
    "Could you put the black bowl on the plate?",
    "put the black bowl that's on the cookie box onto the plate, now, and don't touch the other items",
    "Place the alphabet soup into the basket.",
    "turn on the stove",
    "turn on the stove",
    "open the top drawer and put the bowl inside",
]


def _instructions() -> list[str]:
    return [task.instruction for task in libero_tasks()] + REWRITES


def _comparable(route: Route) -> dict[str, Any]:
    return route.model_dump(mode="json", exclude={"timings", "seq"})


@pytest.mark.slow
def test_route_all_with_batched_prefetch_equals_resolving_one_by_one(
    minilm: MiniLMEncoder, default_memory: Memory, tmp_path: Path
) -> None:
    texts = _instructions()
    inputs = [RouteInput(line=i + 1, instruction=t, input_id=f"i{i}", label=None) for i, t in enumerate(texts)]
    batched = TownInterface(TownConfig(), memory=default_memory, encoder=CachedEncoder(minilm), run_id="same")
    route_all(batched, inputs, tmp_path / "batched.mcap", source="<test>")
    assert isinstance(batched.encoder, CachedEncoder)
    # Every distinct instruction was encoded before resolving: resolving hit the cache only.
    assert batched.encoder.misses == len(set(texts) | {e.description for e in default_memory.entries})
    one_by_one = TownInterface(TownConfig(), memory=default_memory, encoder=CachedEncoder(minilm), run_id="same")
    expected = [one_by_one.resolve(t, input_id=f"i{i}").route for i, t in enumerate(texts)]
    written = read_trace(tmp_path / "batched.mcap").routes
    assert [_comparable(r) for r in written] == [_comparable(r) for r in expected]


def test_minilm_float32_batch_and_single_are_bit_identical(minilm: MiniLMEncoder) -> None:
    texts = _instructions()[:40] + REWRITES
    assert minilm.precision == "float32"
    batch = minilm.encode(texts)
    singles = np.stack([minilm.encode([text])[0] for text in texts])
    assert batch.tobytes() == singles.tobytes()
    # A repeat inside one call ("turn on the stove") gets the same row.
    assert texts[-3] == texts[-2] and batch[-3].tobytes() == batch[-2].tobytes()


@pytest.mark.slow
def test_minilm_float64_batch_and_single_are_bit_identical_and_close_to_float32(minilm: MiniLMEncoder) -> None:
    f64 = MiniLMEncoder(precision="float64")
    texts = _instructions()[:24] + REWRITES
    batch = f64.encode(texts)
    singles = np.stack([f64.encode([text])[0] for text in texts])
    assert batch.tobytes() == singles.tobytes()
    assert f64.info.encoder_id == "minilm:all-MiniLM-L6-v2"
    assert float(np.abs(batch - minilm.encode(texts)).max()) < FLOAT_TOLERANCE / 2


def _threads_after_route(tmp_path: Path, *extra: str) -> int:
    (tmp_path / "in.txt").write_text("put the black bowl on the plate\nturn on the stove\n", encoding="utf-8")
    code = (
        "import sys, torch; from town_cli.main import main; "
        f"rc = main(['route', {str(tmp_path / 'in.txt')!r}, '--out', {str(tmp_path / 'out.mcap')!r}, "
        f"*{list(extra)!r}]); print('THREADS', torch.get_num_threads()); sys.exit(rc)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    (line,) = [row for row in done.stdout.splitlines() if row.startswith("THREADS ")]
    return int(line.split()[1])


@pytest.mark.slow
def test_town_route_threads_option_sets_torch_threads(tmp_path: Path) -> None:
    assert _threads_after_route(tmp_path, "--threads", "3") == 3


@pytest.mark.slow
def test_town_route_defaults_to_one_torch_thread(tmp_path: Path) -> None:
    assert _threads_after_route(tmp_path) == 1


def test_town_route_refuses_zero_threads(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from town_cli.main import main

    with pytest.raises(SystemExit) as exited:
        main(["route", str(tmp_path / "in.txt"), "--out", str(tmp_path / "o.mcap"), "--threads", "0"])
    assert exited.value.code != 0
    assert "expected an integer >= 1" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# Margins and R1's tolerance
# ---------------------------------------------------------------------------------------------


def test_margin_gaps_skip_pairs_with_the_same_key() -> None:
    assert adjacent_gap([(0.9, "a"), (0.9, "a"), (0.7, "b")]) == pytest.approx(0.2)
    assert adjacent_gap([(0.9, "a"), (0.9, "a")]) is None
    assert boundary_gap([(0.9, "a"), (0.6, "b")], [(0.6, "b"), (0.5, "c")]) == pytest.approx(0.1)
    assert boundary_gap([(0.6, "b")], []) is None


def test_routes_record_margins_that_match_their_candidates(make_town: Any) -> None:
    town = make_town()
    route = town.resolve("put the black bowl on the plate").route
    assert route.margins is not None
    sims = [c.similarity for c in route.candidates]
    assert route.margins.clip_order == pytest.approx(min(a - b for a, b in zip(sims, sims[1:], strict=False)))
    by_id = {c.entry_id: c.score for c in route.candidates}
    scores = [by_id[e] for e in route.order]
    assert route.margins.score_order == pytest.approx(min(a - b for a, b in zip(scores, scores[1:], strict=False)))
    assert route.margins.retrieval is not None and route.margins.retrieval > 0
    assert make_town(method="base").resolve("put the black bowl on the plate").route.margins is None


def _route(make_town: Any) -> Route:
    route: Route = make_town().resolve("put the black bowl on the plate").route
    return route


def test_r1_accepts_a_similarity_within_tolerance_and_refuses_one_beyond(make_town: Any) -> None:
    logged = _route(make_town).model_dump(mode="json")
    nudged = json.loads(json.dumps(logged))
    nudged["candidates"][1]["similarity"] += FLOAT_TOLERANCE / 2
    nudged["candidates"][1]["score"] += FLOAT_TOLERANCE / 2
    assert diff_routes(nudged, logged) == []
    nudged["candidates"][1]["similarity"] += FLOAT_TOLERANCE
    assert [r.split(":")[0] for r in diff_routes(nudged, logged)] == ["candidates.1.similarity"]


def test_r1_refuses_a_changed_decision_whatever_the_floats(make_town: Any) -> None:
    logged = _route(make_town).model_dump(mode="json")
    swapped = json.loads(json.dumps(logged))
    swapped["order"] = [swapped["order"][1], swapped["order"][0], *swapped["order"][2:]]
    assert any(r.startswith("order.0:") for r in diff_routes(swapped, logged))


def test_r1_warns_about_a_margin_inside_the_tolerance(make_town: Any) -> None:
    route = _route(make_town)
    assert margin_warnings(route, 1.0) == []
    fragile = route.model_copy(update={"margins": Margins(retrieval=0.5, clip_order=FLOAT_TOLERANCE, score_order=0.3)})
    (warning,) = margin_warnings(fragile, 1.0)
    assert isinstance(warning, R1Warning) and warning.warning
    assert warning.startswith(f"margins.clip_order {FLOAT_TOLERANCE:.3g} is within {2 * FLOAT_TOLERANCE:.3g}")


# Two descriptions that differ only in case: the tokenizer lowercases, so their vectors are equal and
# the routes' clip-order margin is exactly 0, though the texts (hence the keys) differ.
FRAGILE_MEMORY = (
    ("bowl-a", "put the black bowl on the plate", "black bowl", "on", "plate"),
    ("bowl-b", "Put the black bowl on the plate", "black bowl", "on", "plate"),
    ("soup", "put the alphabet soup in the basket", "alphabet soup", "in", "basket"),
    ("stove", "turn on the stove", "", "", ""),
    ("drawer", "open the top drawer of the cabinet", "", "", ""),
    ("mug", "put the white mug on the left plate", "white mug", "on", "left plate"),
    ("wine", "put the wine bottle on top of the cabinet", "wine bottle", "on", "cabinet"),
)


@pytest.mark.slow
def test_verifier_flags_a_route_inside_the_tolerance_as_an_r1_warning(
    cached_minilm: CachedEncoder, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import town_core.encoders as encoders
    from verifier.scan import check_file

    memory = make_memory(*FRAGILE_MEMORY)
    memory_file = tmp_path / "memory.json"
    rows = [{"id": i, "description": d, "context": {"object": o, "relation": r, "target": t},
             "raw_plan": f"Step 1: grasp the {o}. Step 2: place it {r} the {t}.", "hint": f"{o} -> {t}"}
            for i, d, o, r, t in FRAGILE_MEMORY]  # fmt: skip
    memory_file.write_text(json.dumps({"format": "town-memory", "version": 1, "entries": rows}), encoding="utf-8")
    town = TownInterface(TownConfig(memory=str(memory_file)), encoder=cached_minilm, run_id="fragile")
    assert town.memory.sha256 == memory.sha256
    inputs = [
        RouteInput(1, "put the black bowl on the plate", None, None),
        RouteInput(2, "turn on the stove", None, None),
    ]
    route_all(town, inputs, tmp_path / "fragile.mcap", source="<test>")
    monkeypatch.setattr(encoders, "build_encoder", lambda spec="minilm", checkpoint=None: cached_minilm)
    report = check_file(tmp_path / "fragile.mcap", Recomputer(RecomputeInputs(memory=str(memory_file))))
    r1 = report.tally("R1")
    assert (r1.checked, r1.violations) == (2, 0)
    assert r1.warnings >= 1
    assert any("margins.clip_order 0 is within" in o.reason and o.warning for o in r1.offenders)
    assert report.tally("C2").violations == 0
