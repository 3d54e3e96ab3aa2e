"""A user's loop that raises inside `with EpisodeRecorder(...)` leaves a truncated trace, never a complete one.

Checked with the real writer and the real verifier: the crashed run verifies with exit 2 (as the
same crash under `TraceWriter` does), the user's exception propagates unchanged, and a loop that
ends normally verifies with exit 0.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import pytest

from schema.constants import KIND_END, KIND_EPISODE, KIND_ROUTE, KIND_STEP
from schema.errors import NonFiniteActionError, TraceTruncatedError
from schema.hashing import sha256_text
from schema.io import iter_trace, read_trace
from schema.records import Step
from town_cli.main import main
from town_core.interface import TownInterface
from town_core.recording import EpisodeRecorder
from verifier.scan import check_file

TASKS = ("put the bowl on the plate", "open the drawer")
# The verifier's words for a trace without TraceEnd and MCAP footer (what `abort` leaves).
TRUNCATED = "without the MCAP footer; the writer was killed or the file was cut"


class StepPolicy:
    """A frozen policy whose action is the observation's x, then `bad` from step `bad_at` on."""

    policy_id = "step-policy"
    parameter_sha256 = sha256_text("step-policy v1")

    def __init__(self, bad_at: int | None = None, bad: float = float("nan")) -> None:
        self.bad_at, self.bad, self.calls = bad_at, bad, 0

    def infer(self, observation: Mapping[str, Any], prompt: str) -> Sequence[float]:
        self.calls += 1
        x = float(observation["x"])
        return (x, self.bad if self.bad_at is not None and self.calls > self.bad_at else x)

    def reset(self) -> None:
        pass


class UserCrash(RuntimeError):
    """Stands for any exception of the user's own loop (the simulator, their code)."""


def _loop(recorder: EpisodeRecorder, crash_in_episode: int | None) -> None:
    for e, text in enumerate(TASKS):
        episode = recorder.start(text, episode_id=f"ep-{e}", seed=e)
        for t in range(3):
            episode.act({"x": t}, state_sha256=sha256_text(f"{e}/{t}"))
            if e == crash_in_episode and t == 1:
                raise UserCrash(f"the simulator crashed in episode {e}")
        episode.finish(success=True)


def _verify(path: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    capsys.readouterr()
    code = main(["verify", str(path)])
    return code, capsys.readouterr().out


def test_a_loop_that_ends_normally_verifies(make_town: Callable[..., TownInterface], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    path = tmp_path / "ok.mcap"
    with EpisodeRecorder(make_town(), StepPolicy(), path, backend="user-loop") as recorder:
        _loop(recorder, crash_in_episode=None)
    assert recorder.writer.closed
    code, out = _verify(path, capsys)
    assert code == 0, out
    assert read_trace(path).end.episodes == len(TASKS)  # complete: TraceEnd and footer read back


@pytest.mark.parametrize("crash_in_episode", [0, 1], ids=["first episode", "after a finished episode"])
def test_a_loop_that_raises_leaves_a_truncated_trace(make_town: Callable[..., TownInterface], tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str],
                                                     crash_in_episode: int) -> None:  # fmt: skip
    path = tmp_path / "crashed.mcap"
    recorder = EpisodeRecorder(make_town(), StepPolicy(), path, backend="user-loop")
    with pytest.raises(UserCrash, match=f"episode {crash_in_episode}"), recorder:
        _loop(recorder, crash_in_episode)
    assert recorder.writer.closed
    code, out = _verify(path, capsys)
    assert code == 2, out
    assert TRUNCATED in out
    report = check_file(path)
    assert report.exit_code == 2 and report.error is not None and TRUNCATED in report.error
    # Every record written before the crash was flushed and reads back, then the truncation.
    kinds: list[str] = []
    with pytest.raises(TraceTruncatedError):
        for record in iter_trace(path):
            kinds.append(record.kind)
    assert kinds.count(KIND_ROUTE) == crash_in_episode + 1
    assert kinds.count(KIND_EPISODE) == crash_in_episode
    assert kinds.count(KIND_STEP) == 3 * crash_in_episode + 2
    assert KIND_END not in kinds


def test_the_recorder_aborts_as_the_trace_writer_does(make_town: Callable[..., TownInterface], tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    """The same crash, once under the recorder and once under its writer alone: the same verdict."""
    town = make_town()
    under_recorder, under_writer = tmp_path / "recorder.mcap", tmp_path / "writer.mcap"
    with pytest.raises(UserCrash), EpisodeRecorder(town, StepPolicy(), under_recorder, backend="user-loop"):
        raise UserCrash("before any episode")
    recorder = EpisodeRecorder(town, StepPolicy(), under_writer, backend="user-loop")
    with pytest.raises(UserCrash), recorder.writer:
        raise UserCrash("before any episode")
    assert _verify(under_recorder, capsys)[0] == _verify(under_writer, capsys)[0] == 2


def test_a_non_finite_action_aborts_the_trace(make_town: Callable[..., TownInterface], tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    path = tmp_path / "nan.mcap"
    recorder = EpisodeRecorder(make_town(), StepPolicy(bad_at=2), path, backend="user-loop")
    with pytest.raises(NonFiniteActionError, match=r"episode ep-0: step t=2: field 'action\[1\]'"), recorder:
        _loop(recorder, crash_in_episode=None)
    code, out = _verify(path, capsys)
    assert code == 2 and TRUNCATED in out
    assert all(s.t < 2 for s in _readable_steps(path))  # the bad action was never written


def test_abort_then_close_is_a_no_op(make_town: Callable[..., TownInterface], tmp_path: Path) -> None:
    path = tmp_path / "aborted.mcap"
    recorder = EpisodeRecorder(make_town(), StepPolicy(), path, backend="user-loop")
    recorder.start(TASKS[0], episode_id="ep-0")
    recorder.abort()
    recorder.close()
    with pytest.raises(TraceTruncatedError):
        read_trace(path)


def _readable_steps(path: Path) -> list[Step]:
    steps: list[Step] = []
    try:
        for record in iter_trace(path):
            if isinstance(record, Step):
                steps.append(record)
    except TraceTruncatedError:
        pass
    return steps
