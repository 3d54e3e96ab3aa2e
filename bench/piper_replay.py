"""The PiPER model's replay cost: `simulate`, forward kinematics and `replay_logged` on one episode.

    .venv/bin/python bench/piper_replay.py [--frames 600] [--episodes 100] [--repeat 5] [--out PATH]

One scripted minimum-jerk PiPER motion of `--frames` frames at 30 Hz (`replay.lerobot.synthetic`,
states simulated on the default model and logged as float32, so that the replay agrees to ~1e-7).
Timed, `--repeat` times each (median and min reported; the JSON report goes to `--out`, default
bench/out/piper_replay.json):

- `simulate` of the commands alone: the bare physics cost (round(1 / (fps * timestep)) substeps a frame);
- `forward_kinematics` of the logged states;
- `replay_logged`: simulate from the first logged state, compare every state, check limits and spikes;
- `--episodes` consecutive `replay_logged` calls: seconds per episode when a whole dataset is replayed.

The replay of simulated data must report no divergence: the script exits 1 if it does.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from common import machine_facts


def timed(call: Callable[[], object], repeat: int) -> dict[str, float]:
    """Median and min wall seconds of `repeat` calls."""
    seconds = []
    for _ in range(repeat):
        begin = time.perf_counter()
        call()
        seconds.append(time.perf_counter() - begin)
    return {"median_s": statistics.median(seconds), "min_s": min(seconds)}


def main(argv: list[str] | None = None) -> int:
    from replay.lerobot import synthetic
    from replay.piper import forward_kinematics, load_piper_model, replay_logged, simulate

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600, help="frames of the episode (600: 20 s at 30 Hz)")
    ap.add_argument("--episodes", type=int, default=100, help="consecutive replays for the per-episode figure")
    ap.add_argument("--repeat", type=int, default=5, help="timed calls of each single measurement")
    ap.add_argument("--out", type=Path, default=Path("bench/out/piper_replay.json"))
    args = ap.parse_args(argv)
    if min(args.frames, args.episodes, args.repeat) < 1:
        ap.error("--frames, --episodes and --repeat must be >= 1")

    machine = machine_facts(("mujoco", "numpy", "piper-control"))
    piper = load_piper_model()
    episode = synthetic.episodes(1, args.frames, seed=1, states="simulate")[0]
    actions, states, fps = episode.actions, episode.states, float(synthetic.FPS)
    report = replay_logged(piper, actions, states, fps)
    agrees = report.first_divergent_step is None

    figures: dict[str, Any] = {
        "frames": args.frames,
        "fps": fps,
        "substeps_per_frame": round(1 / (fps * piper.model.opt.timestep)),
        "simulate": timed(lambda: simulate(piper, actions, fps, initial_state=states[0]), args.repeat),
        "forward_kinematics": timed(lambda: forward_kinematics(piper, states), args.repeat),
        "replay_logged": timed(lambda: replay_logged(piper, actions, states, fps), args.repeat),
        "replay_agrees": agrees,
        "replay_joint_error_max": max(report.joint_error_max),
    }
    begin = time.perf_counter()
    for _ in range(args.episodes):
        replay_logged(piper, actions, states, fps)
    many = time.perf_counter() - begin
    figures["episodes"] = {"count": args.episodes, "seconds": many, "per_episode_s": many / args.episodes}
    machine["loadavg_at_end"] = list(os.getloadavg())
    figures["machine"] = machine

    ms = {name: figures[name]["median_s"] * 1e3 for name in ("simulate", "forward_kinematics", "replay_logged")}
    print(f"PiPER, {args.frames} frames at {fps:g} Hz ({figures['substeps_per_frame']} substeps), median of"
          f" {args.repeat}: simulate {ms['simulate']:.1f} ms, forward kinematics {ms['forward_kinematics']:.1f} ms,"
          f" replay_logged {ms['replay_logged']:.1f} ms; {args.episodes} episodes {many:.2f} s"
          f" ({many / args.episodes * 1e3:.1f} ms each); replay agrees: {agrees}")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")
    return 0 if agrees else 1


if __name__ == "__main__":
    sys.exit(main())
