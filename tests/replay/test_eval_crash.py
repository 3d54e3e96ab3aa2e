"""`town eval --jobs 2` killed with SIGKILL: every decided route and finished episode survives, once.

The whole process group (the parent and both spawned workers) is killed at a moment drawn from a
seed, after the first episodes have been written. Then: `town verify` reads each shard and reports
the truncation (exit 2); `town trace recover` rewrites each shard into a complete file holding
every complete record; across shards and methods no route or episode appears twice, and each
shard lost at most the episode in flight.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from schema.errors import TraceError
from schema.io import iter_trace, read_trace
from schema.records import Episode
from town_cli.main import main

ARGV = ["eval", "--suites", "object,goal", "--axes", "none,camera,layout", "--episodes-per-cell", "2",
        "--methods", "base,town", "--jobs", "2"]  # fmt: skip


def _episodes_so_far(folder: Path) -> int:
    count = 0
    for path in folder.glob("eval-*.mcap"):
        try:
            for record in iter_trace(path):  # a file being written ends early: count what reads
                count += isinstance(record, Episode)
        except TraceError:
            pass
    return count


@pytest.mark.slow
@pytest.mark.parametrize("seed", [11, 23])
def test_sigkill_of_a_parallel_eval(tmp_path: Path, capsys: pytest.CaptureFixture[str], seed: int) -> None:
    out = tmp_path / "eval"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
    proc = subprocess.Popen([sys.executable, "-m", "town_cli.main", *ARGV, "--out", str(out)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
    wanted = random.Random(seed).randint(2, 8)  # kill after this many finished episodes (of 24)
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None and _episodes_so_far(out) < wanted:
            time.sleep(0.05)
        time.sleep(random.Random(seed + 1).uniform(0.0, 0.5))  # anywhere inside the next episode
        assert proc.poll() is None, f"town eval ended (code {proc.returncode}) before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()

    shards = sorted(out.glob("eval-*.mcap"))
    assert len(shards) == 4  # 2 methods x 2 workers
    capsys.readouterr()
    assert main(["verify", *map(str, shards)]) == 2
    report = capsys.readouterr().out
    assert "ends early" in report or "cut" in report or "trace_end" in report, report

    route_ids: list[str] = []
    episode_keys: list[tuple[str, str]] = []
    for shard in shards:
        recovered = tmp_path / f"{shard.stem}.recovered.mcap"
        assert main(["trace", "recover", str(shard), "--out", str(recovered)]) == 0
        contents = read_trace(recovered)
        routes = [r.route_id for r in contents.routes]
        finished = [e.episode_id for e in contents.episodes]
        # Every finished episode kept its route; at most the one in flight has a route but no record.
        assert len(routes) - len(finished) in (0, 1)
        steps_of = {e.episode_id: e.steps for e in contents.episodes}
        counted: dict[str, int] = {}
        for s in contents.steps:
            counted[s.episode_id] = counted.get(s.episode_id, 0) + 1
        assert all(counted.get(e, 0) == n for e, n in steps_of.items())
        route_ids += routes
        episode_keys += [(contents.header.method, e) for e in finished]
        # The recovered file verifies, except when the episode in flight had flushed steps but no
        # episode record (I2 names it); a route decided just before the kill, with no steps yet, is fine.
        capsys.readouterr()
        code = main(["verify", str(recovered)])
        assert code == (1 if set(counted) - set(steps_of) else 0)
    assert len(route_ids) == len(set(route_ids))
    assert len(episode_keys) == len(set(episode_keys))
    assert len(episode_keys) >= wanted
