"""The recording API for users' own loops: traces that verify and load like the simulator's."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import duckdb
import pytest

from schema.errors import DataError, NonFiniteActionError, PromptLockError, UsageError
from schema.hashing import sha256_text
from schema.io import read_trace
from town_cli.main import main
from town_core.interface import TownInterface
from town_core.policy import PromptLockedPolicy
from town_core.recording import EpisodeRecorder
from verifier.db import build
from verifier.scan import check_file


class CountingPolicy:
    """A frozen policy whose action is a fixed function of the observation and the prompt's length."""

    policy_id = "counting-policy"
    parameter_sha256 = sha256_text("counting-policy v1")

    def __init__(self) -> None:
        self.resets = 0

    def infer(self, observation: Mapping[str, Any], prompt: str) -> Sequence[float]:
        return (float(observation["x"]), float(len(prompt)))

    def reset(self) -> None:
        self.resets += 1


def _run(recorder: EpisodeRecorder, tasks: list[str]) -> None:
    for e, text in enumerate(tasks):
        episode = recorder.start(text, episode_id=f"ep-{e}", suite="user", task=f"task-{e}", seed=e)
        for t in range(3 + e):
            episode.act({"x": t}, state_sha256=sha256_text(f"{e}/{t}"), proprio=(float(t),))
        episode.finish(success=e % 2 == 0, initial_state_sha256=sha256_text(f"init {e}"))


def test_a_user_loop_verifies_and_loads(make_town: Callable[..., TownInterface], tmp_path: Path) -> None:
    policy = CountingPolicy()
    path = tmp_path / "user.mcap"
    tasks = ["put the bowl on the plate", "pick up the ketchup and place it in the basket", "open the drawer"]
    with EpisodeRecorder(make_town(), policy, path, backend="user-loop") as recorder:
        _run(recorder, tasks)
    assert policy.resets == len(tasks)
    report = check_file(path)
    assert report.error is None and report.exit_code == 0, report.tallies
    assert report.tallies["I2"].checked == len(tasks)
    contents = read_trace(path)
    assert contents.header.policy is not None and contents.header.policy.policy_id == policy.policy_id
    assert [s.t for s in contents.steps if s.episode_id == "ep-1"] == [0, 1, 2, 3]
    routes = {r.route_id: r for r in contents.routes}
    for step in contents.steps:
        assert step.prompt_sha256 == routes[step.route_id].resolved_prompt_sha256
        assert step.action[1] == len(routes[step.route_id].resolved_prompt)
    db = tmp_path / "audit.duckdb"
    build([str(path)], db, progress=False)
    con = duckdb.connect(str(db), read_only=True)
    rows = con.execute("SELECT episode_id, steps, success FROM episodes ORDER BY episode_id").fetchall()
    assert rows == [("ep-0", 3, True), ("ep-1", 4, False), ("ep-2", 5, True)]


def test_recorder_refuses_overlapping_episodes(make_town: Callable[..., TownInterface], tmp_path: Path) -> None:
    with EpisodeRecorder(make_town(), CountingPolicy(), tmp_path / "t.mcap", backend="user-loop") as recorder:
        episode = recorder.start("put the bowl on the plate", episode_id="a")
        with pytest.raises(UsageError, match="still open"):
            recorder.start("put the bowl on the plate", episode_id="b")
        episode.finish(success=True)
        with pytest.raises(UsageError, match="finished"):
            episode.act({"x": 0}, state_sha256=sha256_text("s"))
        with pytest.raises(UsageError, match="already finished"):
            episode.finish(success=True)


def test_prompt_lock() -> None:
    policy = CountingPolicy()
    locked = PromptLockedPolicy(policy)
    with pytest.raises(PromptLockError, match="no episode"):
        locked.act({"x": 0})
    locked.start_episode("p")
    assert locked.prompt_sha256 == sha256_text("p")
    assert tuple(locked.act({"x": 2}, "p")) == (2.0, 1.0)
    with pytest.raises(PromptLockError, match="prompt changed within an episode at step 1"):
        locked.act({"x": 0}, "another prompt")
    with pytest.raises(PromptLockError, match="already running"):
        locked.start_episode("q")
    assert locked.end_episode() == 1
    with pytest.raises(PromptLockError, match="no episode is running"):
        locked.end_episode()


class BadActionPolicy(CountingPolicy):
    """CountingPolicy, but the action's field 1 is `bad` from step 2 on."""

    def __init__(self, bad: float) -> None:
        super().__init__()
        self.bad, self.calls = bad, 0

    def infer(self, observation: Mapping[str, Any], prompt: str) -> Sequence[float]:
        self.calls += 1
        x, n = super().infer(observation, prompt)
        return (x, self.bad if self.calls > 2 else n)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")], ids=["nan", "inf", "-inf"])
def test_a_non_finite_action_is_bad_data(make_town: Callable[..., TownInterface], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str], bad: float) -> None:  # fmt: skip
    """The policy's NaN or infinity is bad data from the policy (exit 2), not the caller's misuse (3)."""
    recorder = EpisodeRecorder(make_town(), BadActionPolicy(bad), tmp_path / "t.mcap", backend="user-loop")
    episode = recorder.start("put the bowl on the plate", episode_id="ep-7")
    for t in range(2):
        episode.act({"x": t}, state_sha256=sha256_text(str(t)))
    with pytest.raises(NonFiniteActionError) as caught:
        episode.act({"x": 2}, state_sha256=sha256_text("2"))
    recorder.close()
    err = caught.value
    assert isinstance(err, DataError) and not isinstance(err, UsageError)
    assert (err.episode_id, err.t, err.index, str(err.value)) == ("ep-7", 2, 1, str(bad))
    assert str(err) == f"episode ep-7: step t=2: field 'action[1]': expected a finite number, the policy returned {bad}"
    assert episode.steps == 2 and recorder.writer.steps_written == 2  # the bad action is never written
    capsys.readouterr()
    # A finished run with the bad episode left open: the verifier names it (I2), the trace is whole.
    assert main(["verify", str(tmp_path / "t.mcap")]) == 1
    assert "episode ep-7 has 2 steps but no episode record" in capsys.readouterr().out
