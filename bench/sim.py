"""Simulation figures: the evaluation runner against bare mj_step on the same scenes, render cost, replay.

    python bench/sim.py [--episodes-per-cell N] [--suites S,..] [--axes A,..] [--methods M,..]
                        [--baseline-tree PATH] [--no-replay] [--out bench/out/sim]

Every rate is per CPU-second of the measuring process (user + system), so that other jobs on the
cores slow the wall clock but not the figure; each is compared with a baseline measured in the same
run, and the load average is printed beside it.

1. runner: `town eval` (one worker, in a subprocess) with the runner's work timed: building each
   environment (layout, MJCF, compilation), every `run_episode` (reset, steps, policy, perception,
   rendering, success checks, step records) and closing it. Routing (`recorder.start`) and the
   one-time set-up (imports, the text encoder) are not the runner's and are left out; the whole
   eval's CPU time is reported too. Physics steps are control steps x SUBSTEPS (settling is extra).
2. bare, same scenes: for each episode of the first method, its environment, reset, and its recorded
   actions applied as one `ctrl` write and one `mj_step(m, d, SUBSTEPS)` each: the same scenes and
   commands with no Python between substeps (the fingers are not rate-limited here). The runner's
   ratio is its physics steps/CPU-s over this one's. The bare figures are measured after each runner
   measurement (idle also before the first) and pooled; their spread shows how much the load moved.
3. bare, idle: `mj_step` on the first object-suite task's nominal model, the gripper holding still
   (the figure earlier versions of this script compared against).
4. `--baseline-tree PATH`: (1) again with PATH first on PYTHONPATH, e.g. the previous commit
   (`git archive HEAD | tar -x -C /tmp/base`), for a before/after in the same run.
5. render: the overhead camera's RGB and depth per frame; replay of every episode (wall and CPU);
   the success table.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from common import ROOT, machine_facts  # noqa: E402

DEFAULT_METHODS = "base,raw_append,town"


def _load() -> str:
    return "load {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def measure_runner(spec: dict[str, Any]) -> dict[str, Any]:
    """Run the eval of `spec` in this process, timing the runner's work (see the module docstring)."""
    import replay.runner
    import replay.sim.env
    from replay.evaluate import EvalConfig, run_eval

    env_cls = replay.sim.env.TabletopEnv
    totals = {"runner_cpu_s": 0.0, "env_build_cpu_s": 0.0, "control_steps": 0, "episodes": 0}
    run, init, close = replay.runner.run_episode, env_cls.__init__, env_cls.close

    def timed_run(env: Any, episode: Any, max_steps: int, **options: Any) -> Any:
        start = time.process_time()
        record = run(env, episode, max_steps, **options)
        totals["runner_cpu_s"] += time.process_time() - start
        totals["control_steps"] += record.steps
        totals["episodes"] += 1
        return record

    def timed_init(self: Any, *args: Any, **kwargs: Any) -> None:
        start = time.process_time()
        init(self, *args, **kwargs)
        spent = time.process_time() - start
        totals["runner_cpu_s"] += spent
        totals["env_build_cpu_s"] += spent

    def timed_close(self: Any) -> None:
        start = time.process_time()
        close(self)
        totals["runner_cpu_s"] += time.process_time() - start

    replay.runner.run_episode = timed_run  # type: ignore[assignment]
    env_cls.__init__ = timed_init  # type: ignore[method-assign]
    env_cls.close = timed_close  # type: ignore[method-assign]
    config = EvalConfig(suites=tuple(spec["suites"]), axes=tuple(spec["axes"]), methods=tuple(spec["methods"]),
                        episodes_per_cell=spec["episodes_per_cell"], seed=spec["seed"])  # fmt: skip
    load_before = os.getloadavg()
    cpu, wall = time.process_time(), time.perf_counter()
    result = run_eval(config, Path(spec["out"]), progress=False)
    totals["eval_cpu_s"] = time.process_time() - cpu
    totals["eval_wall_s"] = time.perf_counter() - wall
    totals["loadavg_before"], totals["loadavg_after"] = list(load_before), list(os.getloadavg())
    totals["traces"] = [str(p) for p in result.traces]
    totals["outcomes"] = [[m, s, a, k, n] for (m, s, a), (k, n) in sorted(result.outcomes.items())]
    totals["code"] = replay.runner.__file__
    return totals


def _runner_subprocess(spec: dict[str, Any], tree: str | None) -> dict[str, Any]:
    """`measure_runner(spec)` in a fresh interpreter, with `tree` (if any) first on the import path."""
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(Path(tree).resolve()), *filter(None, [env.get("PYTHONPATH")])])
    done = subprocess.run([sys.executable, __file__, "--measure-runner", json.dumps(spec)], env=env, cwd=ROOT,
                          capture_output=True, text=True, check=False)  # fmt: skip
    if done.returncode != 0:
        raise SystemExit(f"runner measurement failed ({tree or 'this tree'}):\n{done.stderr[-3000:]}")
    out: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return out


def bare_same_scenes(trace: Path) -> dict[str, float]:
    """Bare mj_step over the episodes of `trace`: each its own environment and its recorded actions (see above)."""
    import mujoco

    from replay.sim.env import SUBSTEPS, TabletopEnv
    from replay.sim.scene import FINGER_TRAVEL, WORKSPACE_HIGH, WORKSPACE_LOW
    from replay.sim.tasks import task_by_name
    from schema.io import read_trace

    contents = read_trace(trace)
    actions: dict[str, list[tuple[float, ...]]] = {}
    for step in contents.steps:
        actions.setdefault(step.episode_id, []).append(tuple(step.action))
    steps, cpu = 0, 0.0
    for e in contents.episodes:
        assert e.task is not None and e.axis is not None and e.seed is not None
        env = TabletopEnv(task_by_name(e.task), e.axis, e.seed, image_size=int(e.backend_config.get("image_size", 128)))
        env.reset()
        m, d = env.model, env.data
        ctrls = []
        for a in actions.get(e.episode_id, []):
            xyz_yaw = [min(max(a[i], WORKSPACE_LOW[i]), WORKSPACE_HIGH[i]) for i in range(4)]
            finger = FINGER_TRAVEL * (1.0 - min(max(a[4], 0.0), 1.0))
            ctrls.append((*xyz_yaw, finger, finger))
        start = time.process_time()
        for c in ctrls:
            d.ctrl[:] = c
            mujoco.mj_step(m, d, SUBSTEPS)
        cpu += time.process_time() - start
        steps += len(ctrls) * SUBSTEPS
        env.close()
    return {"physics_steps": steps, "cpu_s": cpu, "steps_per_cpu_s": steps / cpu}


def bare_idle(seconds: float = 2.0) -> dict[str, float]:
    """mj_step/CPU-s on the first object-suite task's nominal model (the gripper holding still)."""
    import mujoco

    from replay.sim.env import TabletopEnv
    from replay.sim.tasks import tasks

    env = TabletopEnv(tasks("object")[0], "none", 0)
    env.reset()
    m, d = env.model, env.data
    n, start = 0, time.process_time()
    while time.process_time() - start < seconds:
        mujoco.mj_step(m, d, 1000)
        n += 1000
    cpu = time.process_time() - start
    env.close()
    return {"physics_steps": n, "cpu_s": cpu, "steps_per_cpu_s": n / cpu, "bodies": m.nbody}


def _pooled(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """All steps over all CPU seconds of several bare runs, with each run's own rate."""
    steps, cpu = sum(r["physics_steps"] for r in runs), sum(r["cpu_s"] for r in runs)
    return {"steps_per_cpu_s": steps / cpu, "runs": [r["steps_per_cpu_s"] for r in runs], "physics_steps": steps,
            "cpu_s": cpu}  # fmt: skip


def render_ms(frames: int = 100) -> dict[str, float]:
    """CPU milliseconds per 128x128 overhead frame (RGB + depth), as the policy's observation renders it."""
    from replay.sim.env import TabletopEnv
    from replay.sim.tasks import tasks

    env = TabletopEnv(tasks("spatial")[0], "none", 0)
    obs = env.reset()
    _ = obs["image"]  # renderer start-up, measured apart
    times = []
    for _ in range(frames):
        obs = env.step(obs["proprio"].tolist())
        start = time.process_time()
        _ = obs["image"], obs["depth"]
        times.append((time.process_time() - start) * 1e3)
    env.close()
    times.sort()
    return {"median_ms": times[len(times) // 2], "p90_ms": times[int(0.9 * len(times))]}


def _runner_line(name: str, r: dict[str, Any], bare: float, idle: float) -> str:
    from replay.sim.env import SUBSTEPS

    rate = r["control_steps"] * SUBSTEPS / r["runner_cpu_s"]
    r["physics_steps_per_cpu_s"] = rate
    r["over_bare_same_scenes"], r["over_bare_idle"] = rate / bare, rate / idle
    return (f"{name}: {r['episodes']} episodes, {r['control_steps']:,} control steps, runner {r['runner_cpu_s']:.1f} "
            f"CPU-s (environments {r['env_build_cpu_s']:.1f}) = {rate:,.0f} physics steps/CPU-s = "
            f"{rate / bare:.3f} x bare (same scenes), {rate / idle:.3f} x bare (idle); whole eval "
            f"{r['eval_cpu_s']:.1f} CPU-s, {r['eval_wall_s']:.1f} s wall; load {r['loadavg_before'][0]:.2f} -> "
            f"{r['loadavg_after'][0]:.2f}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes-per-cell", type=int, default=1)
    ap.add_argument("--suites", default="spatial,object,goal,long")
    ap.add_argument("--axes", default="none,camera,robot,language,light,background,noise,layout")
    ap.add_argument("--methods", default=DEFAULT_METHODS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--baseline-tree", default=None, help="a source tree to measure the runner of too (before/after)")
    ap.add_argument("--no-replay", action="store_true", help="skip replaying the evaluation")
    ap.add_argument("--out", default="bench/out/sim")
    ap.add_argument("--measure-runner", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.measure_runner is not None:  # the subprocess of _runner_subprocess
        print(json.dumps(measure_runner(json.loads(args.measure_runner))))
        return

    from replay.evaluate import EvalConfig, EvalResult, format_summary
    from replay.replayer import replay_file

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    facts = machine_facts(["mujoco", "numpy"])
    print(f"machine: {facts['cpu_count']} CPUs, {_load()}")
    for name in ("eval", "eval-baseline"):  # this run's traces only
        shutil.rmtree(out / name, ignore_errors=True)
    spec = {"suites": args.suites.split(","), "axes": args.axes.split(","), "methods": args.methods.split(","),
            "episodes_per_cell": args.episodes_per_cell, "seed": args.seed}  # fmt: skip
    runs: dict[str, dict[str, Any]] = {}
    # Bare figures bracket the runner measurements, so that a change of load shows as their spread.
    idles = [bare_idle()]
    runs["runner"] = _runner_subprocess({**spec, "out": str(out / "eval")}, None)
    print(f"runner measured ({_load()})")
    first = next(p for p in runs["runner"]["traces"] if f"-{spec['methods'][0]}-" in Path(p).name)
    sames = [bare_same_scenes(Path(first))]
    idles.append(bare_idle())
    if args.baseline_tree:
        runs["baseline"] = _runner_subprocess({**spec, "out": str(out / "eval-baseline")}, args.baseline_tree)
        print(f"baseline runner measured ({_load()})")
        sames.append(bare_same_scenes(Path(first)))
        idles.append(bare_idle())
    bare, idle = _pooled(sames), _pooled(idles)
    print(f"bare mj_step, same scenes: {bare['steps_per_cpu_s']:,.0f} physics steps/CPU-s "
          f"(runs {', '.join(f'{r:,.0f}' for r in bare['runs'])}; {sames[0]['physics_steps']:,} steps each); "
          f"idle: {idle['steps_per_cpu_s']:,.0f} (runs {', '.join(f'{r:,.0f}' for r in idle['runs'])}); "
          f"{_load()}")  # fmt: skip
    for name, r in runs.items():
        print(_runner_line(name if name == "runner" else f"baseline ({args.baseline_tree})", r,
                           bare["steps_per_cpu_s"], idle["steps_per_cpu_s"]))  # fmt: skip
    if "baseline" in runs:
        before, after = runs["baseline"], runs["runner"]
        per_before, per_after = (r["runner_cpu_s"] / r["episodes"] for r in (before, after))
        print(
            f"after / before: runner physics steps/CPU-s x"
            f"{after['physics_steps_per_cpu_s'] / before['physics_steps_per_cpu_s']:.2f}, runner CPU-s per "
            f"episode {per_before:.3f} -> {per_after:.3f}"
        )
    render = render_ms()
    print(f"render 128x128 RGB+depth: median {render['median_ms']:.2f} ms, p90 {render['p90_ms']:.2f} CPU-ms")

    config = EvalConfig(suites=tuple(spec["suites"]), axes=tuple(spec["axes"]), methods=tuple(spec["methods"]),
                        episodes_per_cell=args.episodes_per_cell, seed=args.seed)  # fmt: skip
    result = EvalResult(traces=[Path(p) for p in runs["runner"]["traces"]])
    for m, s, a, k, n in runs["runner"]["outcomes"]:
        result.outcomes[(m, s, a)] = [k, n]
    print(format_summary(result, config))
    replay_figures: dict[str, Any] = {}
    if not args.no_replay:
        cpu, wall = time.process_time(), time.perf_counter()
        statuses: dict[str, int] = {}
        for trace in result.traces:
            for r in replay_file(trace):
                statuses[r.status] = statuses.get(r.status, 0) + 1
        replay_figures = {"cpu_s": time.process_time() - cpu, "wall_s": time.perf_counter() - wall,
                          "statuses": statuses}  # fmt: skip
        print(
            f"replay: {sum(statuses.values())} episodes {statuses} in {replay_figures['cpu_s']:.1f} CPU-s "
            f"({replay_figures['wall_s']:.1f} s wall); replay/eval CPU = "
            f"{replay_figures['cpu_s'] / runs['runner']['eval_cpu_s']:.2f}; {_load()}"
        )
    figures = {"machine": facts, "spec": spec, "bare_same_scenes": bare, "bare_idle": idle, "runs": runs,
               "render_ms": render, "replay": replay_figures, "loadavg_at_end": list(os.getloadavg())}  # fmt: skip
    (out / "figures.json").write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {out / 'figures.json'}")


if __name__ == "__main__":
    main()
