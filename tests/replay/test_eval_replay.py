"""`town eval` and `town replay` on the real MuJoCo tabletop: determinism, verification, divergence."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from replay.evaluate import EvalConfig, plan, run_eval
from replay.replayer import replay_file
from schema.constants import TOPIC_EPISODE, TOPIC_RUN, TOPIC_STEP
from schema.io import read_trace
from tests.verifier.tamper import Json, _edit
from town_cli.main import main
from verifier.scan import check_file

# Small but real: two suites, three cells, two methods, one episode per cell -> 12 episodes.
CONFIG = EvalConfig(suites=("object", "spatial"), axes=("none", "language", "camera"), methods=("base", "town"),
                    episodes_per_cell=1, seed=7)  # fmt: skip


@pytest.fixture(scope="module")
def eval_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("eval")
    run_eval(CONFIG, out, jobs=1, progress=False)
    return out


def _comparable(path: Path) -> list[dict[str, Any]]:
    """Every record, with wall-clock fields (route timings, header creation time) blanked."""
    contents = read_trace(path)
    records: list[Any] = [contents.header, *contents.routes, *contents.steps, *contents.episodes]
    out = []
    for r in records:
        d = r.model_dump()
        d.pop("timings", None)
        d.pop("created_unix_ns", None)
        out.append(d)
    return out


@pytest.mark.slow
def test_eval_writes_paired_episodes_that_verify(eval_dir: Path) -> None:
    items = plan(CONFIG)
    for method in CONFIG.methods:
        path = eval_dir / f"eval-{method}-s0.mcap"
        report = check_file(path)
        assert report.error is None and report.exit_code == 0, {k: v.offenders for k, v in report.tallies.items()}
        contents = read_trace(path)
        assert [e.episode_id for e in contents.episodes] == [i.episode_id for i in items]
        assert len(contents.routes) == len(items) and all(e.steps > 0 for e in contents.episodes)
    base, town = (read_trace(eval_dir / f"eval-{m}-s0.mcap").episodes for m in CONFIG.methods)
    # Paired: every method starts every episode from the same initial state.
    assert [e.initial_state_sha256 for e in base] == [e.initial_state_sha256 for e in town]


@pytest.mark.slow
def test_same_seed_gives_identical_traces_except_timings(eval_dir: Path, tmp_path: Path) -> None:
    run_eval(CONFIG, tmp_path, jobs=1, progress=False)
    for method in CONFIG.methods:
        name = f"eval-{method}-s0.mcap"
        assert _comparable(tmp_path / name) == _comparable(eval_dir / name)


@pytest.mark.slow
def test_parallel_shards_neither_lose_nor_duplicate_episodes(eval_dir: Path, tmp_path: Path) -> None:
    result = run_eval(CONFIG, tmp_path, jobs=2, progress=False)
    for method in CONFIG.methods:
        shards = [read_trace(p) for p in result.traces if f"-{method}-" in p.name]
        assert len(shards) == 2
        ids = [e.episode_id for s in shards for e in s.episodes]
        routes = [r.route_id for s in shards for r in s.routes]
        assert sorted(ids) == sorted(i.episode_id for i in plan(CONFIG)) and len(set(routes)) == len(routes)
        single = {e.episode_id: e for e in read_trace(eval_dir / f"eval-{method}-s0.mcap").episodes}
        for shard in shards:
            for e in shard.episodes:
                assert (e.success, e.steps, e.initial_state_sha256) == (
                    single[e.episode_id].success, single[e.episode_id].steps, single[e.episode_id].initial_state_sha256)


@pytest.mark.slow
def test_replay_of_an_honest_trace_is_identical(eval_dir: Path) -> None:
    results = list(replay_file(eval_dir / "eval-town-s0.mcap"))
    assert len(results) == len(plan(CONFIG))
    assert [r.status for r in results] == ["identical"] * len(results), [r.describe() for r in results]


def _step_of(path: Path, t: int) -> tuple[str, int]:
    """(episode id, t) of a step at index t of the longest episode, so that t exists."""
    episodes = read_trace(path).episodes
    longest = max(episodes, key=lambda e: e.steps)
    return longest.episode_id, min(t, longest.steps - 1)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("field", "quantity"),
    [("action", "action"), ("state_sha256", "state"), ("prompt_sha256", "prompt"), ("proprio", "proprio")],
)
def test_one_altered_step_is_caught_at_that_step(eval_dir: Path, tmp_path: Path, field: str, quantity: str) -> None:
    src = eval_dir / "eval-base-s0.mcap"
    episode_id, t = _step_of(src, 17)

    def change(d: Json, pick: int) -> None:
        if field in ("action", "proprio"):
            d[field] = [d[field][0] + 1e-3, *d[field][1:]]
        else:
            d[field] = ("0" if d[field][0] != "0" else "1") + d[field][1:]

    dst = _edit(src, tmp_path / "t.mcap", 0, TOPIC_STEP, "step",
                lambda d: d["episode_id"] == episode_id and d["t"] == t, change, "I2").path  # fmt: skip
    (result,) = replay_file(dst, episode_ids=[episode_id])
    assert result.status == "diverged" and result.divergence is not None
    assert (result.divergence.t, result.divergence.quantity) == (t, quantity), result.describe()
    if quantity in ("action", "proprio"):
        assert result.divergence.magnitude == pytest.approx(1e-3, rel=1e-6)
    assert main(["replay", str(dst), "--episode", episode_id]) == 1


@pytest.mark.slow
def test_another_mujoco_version_is_refused(eval_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    def change(d: Json, pick: int) -> None:
        d["mujoco_version"] = "3.3.7"

    dst = _edit(eval_dir / "eval-town-s0.mcap", tmp_path / "old.mcap", 0, TOPIC_RUN, "header", lambda d: True,
                change, "S1").path  # fmt: skip
    assert main(["replay", str(dst)]) == 2
    assert "recorded with MuJoCo 3.3.7" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.parametrize(
    ("field", "value", "message"),
    # An edited model hash is a divergence of the scene (tests/replay/test_redteam_round3_sim.py).
    [("backend", "isaac-sim", "unknown backend 'isaac-sim'"), ("task", "no_such_task", "unknown task 'no_such_task'")],
    ids=["backend", "task"],
)
def test_unreplayable_episodes_exit_2(eval_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                      field: str, value: str, message: str) -> None:  # fmt: skip
    def change(d: Json, pick: int) -> None:
        d[field] = value

    dst = _edit(eval_dir / "eval-town-s0.mcap", tmp_path / "t.mcap", 0, TOPIC_EPISODE, "episode", lambda d: True,
                change, "I2").path  # fmt: skip
    assert main(["replay", str(dst)]) == 2
    assert message in capsys.readouterr().out


@pytest.mark.slow
def test_replay_usage_errors(eval_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", str(eval_dir / "nothing.mcap")]) == 3
    assert main(["replay", str(eval_dir / "eval-town-s0.mcap"), "--episode", "no/such/episode"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("town replay: usage error:") for line in err)


@pytest.mark.parametrize(
    ("argv", "message"),
    [(["--suites", "kitchen"], "unknown suite 'kitchen'"), (["--axes", "fog"], "unknown axis 'fog'"),
     (["--methods", "towm"], "unknown method 'towm'"), (["--episodes-per-cell", "0"], "between 1 and 10000"),
     (["--jobs", "0"], "--jobs must be between 1 and 64")],
    ids=["suite", "axis", "method", "episodes", "jobs"],
)
def test_eval_usage_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str) -> None:
    assert main(["eval", "--out", str(tmp_path / "e"), *argv]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("town eval: usage error:") and message in err[-1]
    assert not (tmp_path / "e").exists()


@pytest.mark.slow
def test_eval_refuses_to_overwrite_without_force(eval_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = {p.name: p.stat().st_mtime_ns for p in eval_dir.glob("*.mcap")}
    assert main(["eval", "--out", str(eval_dir), "--suites", "object", "--axes", "none"]) == 3
    assert "pass --force" in capsys.readouterr().err
    assert {p.name: p.stat().st_mtime_ns for p in eval_dir.glob("*.mcap")} == before


@pytest.mark.slow
def test_main_job_runs_verifies_replays_and_reports(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`town demo` on the embedded defaults, as the README's first command runs it."""
    assert main(["demo", "--out-dir", str(tmp_path / "traces"), "--jobs", "2"]) == 0
    out = capsys.readouterr().out
    for stage in ("1/5 routing audit", "2/5 paired evaluation", "3/5 verification", "4/5 replay", "5/5 report"):
        assert stage in out
    assert "diverged" not in out and "cannot replay" not in out
    episodes = [e for p in sorted((tmp_path / "traces/eval").glob("*.mcap")) for e in read_trace(p).episodes]
    assert len(episodes) == 4 * 8 * 3 * 4  # suites x cells x methods x policies (the reference and the learned panel)
    assert (tmp_path / "traces/report/report.html").stat().st_size > 0


@pytest.mark.slow
def test_a_users_policy_is_evaluated_and_replayed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = "tests.replay.logged_policies:HoldStillPolicy"
    out = tmp_path / "own"
    argv = ["eval", "--suites", "object", "--axes", "none", "--methods", "base,town", "--policy", spec,
            "--out", str(out)]
    assert main(argv) == 0
    trace = out / "eval-town-s0.mcap"
    header = read_trace(trace).header
    assert header.policy is not None and header.policy.policy_id == "hold-still"
    assert check_file(trace).exit_code == 0
    capsys.readouterr()
    assert main(["replay", str(trace), "--policy", spec]) == 0
    assert main(["replay", str(trace)]) == 2
    assert "supply it with --policy" in capsys.readouterr().out
    assert main(["replay", str(trace), "--policy", "tests.replay.logged_policies:OffsetPolicy"]) == 2
    assert main(["eval", "--out", str(tmp_path / "x"), "--policy", "tests.replay.nothing:P"]) == 3


def test_a_malformed_memory_fails_before_anything_is_written(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    memory = tmp_path / "memory.json"
    memory.write_text('{"entries": [', encoding="utf-8")
    out = tmp_path / "eval"
    assert main(["eval", "--memory", str(memory), "--suites", "object", "--axes", "none", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("town eval: error: ") and "memory.json" in err[-1]
    assert not out.exists()
