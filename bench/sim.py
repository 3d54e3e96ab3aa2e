"""Simulation figures: runner against bare mj_step, render cost, replay against original, success table.

    python bench/sim.py [--episodes-per-cell N] [--jobs J] [--out bench/out/sim]

1. bare: `mj_step` in a loop on one episode's model, with a constant control, no Python per substep;
2. runner: the same number of physics steps driven by `town eval`'s loop (policy, lazy rendering,
   perception, state hashing, trace writing) on real episodes; reported per control step and per
   physics step, and as the ratio to (1);
3. render: the overhead camera's RGB and depth at the evaluation size, per frame;
4. eval, then replay of every episode of its traces: wall time of each, and the ratio;
5. success per method and axis of the evaluation (the same table `town eval` prints).
Every figure comes from this run on this machine; nothing is read from earlier runs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def bare_steps_per_second(seconds: float = 3.0) -> tuple[float, int]:
    """mj_step/s on the first object-suite task's nominal model (the gripper holding still)."""
    import mujoco

    from replay.sim.env import TabletopEnv
    from replay.sim.tasks import tasks

    env = TabletopEnv(tasks("object")[0], "none", 0)
    env.reset()
    m, d = env.model, env.data
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        mujoco.mj_step(m, d, 1000)
        n += 1000
    rate = n / (time.perf_counter() - start)
    env.close()
    return rate, m.nbody


def render_ms(frames: int = 200) -> dict[str, float]:
    """Milliseconds per 128x128 overhead frame (RGB + depth), as the policy's observation renders it."""
    from replay.sim.env import TabletopEnv
    from replay.sim.tasks import tasks

    env = TabletopEnv(tasks("spatial")[0], "none", 0)
    obs = env.reset()
    _ = obs["image"]  # renderer start-up, measured apart
    times = []
    for _ in range(frames):
        obs = env.step(obs["proprio"].tolist())
        start = time.perf_counter()
        _ = obs["image"], obs["depth"]
        times.append((time.perf_counter() - start) * 1e3)
    env.close()
    return {"median_ms": statistics.median(times), "p90_ms": sorted(times)[int(0.9 * len(times))]}


def main() -> None:
    from replay.evaluate import DEFAULT_METHODS, EvalConfig, format_summary, run_eval
    from replay.replayer import replay_file
    from replay.sim.axes import CELL_AXES
    from replay.sim.env import SUBSTEPS
    from replay.sim.tasks import SUITES
    from schema.io import read_trace

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes-per-cell", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=1, help="eval workers (1 keeps the timing comparable to replay)")
    ap.add_argument("--out", default="bench/out/sim")
    args = ap.parse_args()
    out = Path(args.out)

    bare, bodies = bare_steps_per_second()
    print(f"bare mj_step: {bare:,.0f} steps/s ({bodies} bodies)")
    render = render_ms()
    print(f"render 128x128 RGB+depth: median {render['median_ms']:.2f} ms, p90 {render['p90_ms']:.2f} ms")

    config = EvalConfig(suites=SUITES, axes=CELL_AXES, episodes_per_cell=args.episodes_per_cell,
                        methods=DEFAULT_METHODS, seed=0)  # fmt: skip
    start = time.perf_counter()
    result = run_eval(config, out / "eval", jobs=args.jobs, force=True)
    eval_s = time.perf_counter() - start
    steps = sum(e.steps for p in result.traces for e in read_trace(p).episodes)
    episodes = sum(n for _, n in result.outcomes.values())
    runner_rate = steps / eval_s
    print(format_summary(result, config))
    print(f"eval: {episodes} episodes, {steps:,} control steps in {eval_s:.1f} s with {args.jobs} worker(s): "
          f"{runner_rate:,.0f} control steps/s = {runner_rate * SUBSTEPS:,.0f} physics steps/s "
          f"({runner_rate * SUBSTEPS / bare:.3f} of bare mj_step, {bare / (runner_rate * SUBSTEPS):.1f}x slower)")

    start = time.perf_counter()
    statuses: dict[str, int] = {}
    for trace in result.traces:
        for r in replay_file(trace):
            statuses[r.status] = statuses.get(r.status, 0) + 1
    replay_s = time.perf_counter() - start
    print(f"replay: {sum(statuses.values())} episodes {statuses} in {replay_s:.1f} s; "
          f"replay/original = {replay_s / eval_s:.2f} (original with {args.jobs} worker(s))")

    figures = {
        "bare_mj_steps_per_s": bare,
        "render_ms": render,
        "eval_seconds": eval_s,
        "eval_jobs": args.jobs,
        "episodes": episodes,
        "control_steps": steps,
        "runner_control_steps_per_s": runner_rate,
        "runner_physics_steps_per_s": runner_rate * SUBSTEPS,
        "runner_over_bare": runner_rate * SUBSTEPS / bare,
        "replay_seconds": replay_s,
        "replay_statuses": statuses,
        "replay_over_original": replay_s / eval_s,
        "success": [{"method": m, "suite": s, "axis": a, "successes": k, "episodes": n}
                    for (m, s, a), (k, n) in sorted(result.outcomes.items())],  # fmt: skip
    }
    (out / "figures.json").write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {out / 'figures.json'}")


if __name__ == "__main__":
    main()
