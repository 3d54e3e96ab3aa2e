"""Action chunks in steps (schema 1.4): the record, its message, and what the verifier makes of a bad shape."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from pydantic import ValidationError

from schema.constants import TOPIC_STEP
from schema.hashing import sha256_text
from schema.io import iter_trace, read_trace
from schema.records import Step
from tests.verifier.tamper import Json, _edit
from town_core.interface import TownInterface
from town_core.recording import EpisodeRecorder
from verifier.scan import check_file

H = sha256_text("h")


def _step(**fields: Any) -> Step:
    return Step(**{"episode_id": "e", "route_id": "r", "t": 0, "prompt_sha256": H, "state_sha256": H,
                   "generator": "g", "generator_sha256": H, **fields})  # fmt: skip


def test_a_one_dimensional_step_is_written_as_before_schema_1_4() -> None:
    step = _step(action=(0.5, -1.0))
    assert "action_shape" not in json.loads(step.model_dump_json())
    assert step.chunk_shape == (2,)
    chunk = _step(action=tuple(float(i) for i in range(6)), action_shape=(2, 3))
    assert json.loads(chunk.model_dump_json())["action_shape"] == [2, 3] and chunk.chunk_shape == (2, 3)
    assert Step.model_validate_json(chunk.model_dump_json(), strict=True) == chunk


@pytest.mark.parametrize(("shape", "problem"), [
    ((2, 2), "action_shape [2, 2] holds 4 values, action has 6"),
    ((), "a chunk has at least one dimension"),
    ((6, -1), "greater than or equal to 1"),
    ((6, 0), "greater than or equal to 1"),
], ids=["product-differs", "no-dimensions", "negative", "zero"])  # fmt: skip
def test_a_shape_that_does_not_fit_is_refused(shape: tuple[int, ...], problem: str) -> None:
    with pytest.raises(ValidationError, match=problem.replace("[", r"\[").replace("]", r"\]")):
        _step(action=tuple(float(i) for i in range(6)), action_shape=shape)


class ChunkPolicy:
    policy_id = "chunk-policy"
    parameter_sha256 = sha256_text("chunk-policy")

    def infer(self, observation: Any, prompt: str) -> list[list[float]]:
        return [[float(observation["t"]) + i + j / 10 for j in range(3)] for i in range(4)]

    def reset(self) -> None:
        pass


@pytest.fixture
def chunk_trace(make_town: Callable[..., TownInterface], tmp_path: Path) -> Path:
    path = tmp_path / "chunks.mcap"
    with EpisodeRecorder(make_town(), ChunkPolicy(), path, backend="user-loop") as recorder:
        episode = recorder.start("put the bowl on the plate", episode_id="ep")
        for t in range(3):
            assert episode.act({"t": t}, state_sha256=sha256_text(str(t)))[:4] == (t, t + 0.1, t + 0.2, t + 1.0)
        episode.finish(success=True)
    return path


def test_a_recorder_writes_a_chunk_with_its_shape_and_the_trace_verifies(chunk_trace: Path) -> None:
    steps = read_trace(chunk_trace).steps
    assert [(s.action_shape, len(s.action)) for s in steps] == [((4, 3), 12)] * 3
    report = check_file(chunk_trace)
    assert report.error is None and report.exit_code == 0, report.tallies


def test_a_step_whose_shape_and_action_disagree_is_malformed(chunk_trace: Path, tmp_path: Path) -> None:
    def change(d: Json, pick: int) -> None:
        d["action_shape"] = [3, 3]

    bad = _edit(chunk_trace, tmp_path / "bad.mcap", 0, TOPIC_STEP, "step", lambda d: d["t"] == 1, change, "S1").path
    report = check_file(bad)
    reasons = [o.reason for o in report.tallies["S1"].offenders]
    assert reasons[0] == ("record 3 (/town/step): field '<record>': Value error, action_shape [3, 3] holds 9 values, "
                          "action has 12")  # fmt: skip
    assert report.exit_code == 2  # a record that does not validate is malformed: the file is refused
    # The raw message is still there for anyone to read.
    raw = [m.data for m in iter_trace(bad, validate=False) if m.topic == TOPIC_STEP]
    assert raw[1]["action_shape"] == [3, 3]
