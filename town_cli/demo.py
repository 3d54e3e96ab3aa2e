"""The main job on the embedded defaults (`town demo`).

1. routing audit: the 130 original LIBERO instructions routed by each method; per trace, the
   routes per state and how many authorized capsules name the task's bddl goal object and target;
2. a small paired evaluation on the MuJoCo tabletop: every suite × every cell (unperturbed and
   the seven LIBERO-Plus axes), one episode per cell, methods base, raw_append and town, for the
   panel of policies (`DEMO_POLICIES`: the reference fixture and the three learned policies);
3. `town verify` over every trace;
4. `town replay` of a sample of the evaluation's episodes (the first of each trace);
5. `town report` over everything: traces/report/report.md and .html with the plots.
Returns the worst exit code of verification and replay.

Evidence: every output path is checked before the first stage runs; without `--force` a demo
refuses to start when any of them exists, and with it each is replaced only once its new version
is complete. The demo never deletes a file it did not write in this run.
"""

from __future__ import annotations

import argparse
import os
from collections import Counter
from pathlib import Path

from schema.errors import UsageError
from schema.io import iter_trace
from schema.outputs import OutputError, check_file_output, check_folder_output
from schema.records import Route
from town_core.config import TownConfig
from town_core.inputs import RouteInput
from town_core.interface import TownInterface
from town_core.libero import capsule_matches_goal, libero_tasks
from town_core.routing import route_all

# (method, profile) pairs of the routing audit.
# The comparison methods ignore the profile (they have no checker), so they run once each.
DEMO_RUNS = (("town", "strict"), ("town", "paper"), ("raw_append", "paper"), ("base", "paper"))
# The policies the demo's evaluation runs: the scripted fixture and the learned panel (replay.policy.registry).
DEMO_POLICIES = ("reference", "learned-words", "learned-minilm", "learned-wordpiece")


def demo_outputs(out_dir: Path) -> tuple[list[Path], Path, Path]:
    """Where the demo writes: the routing-audit traces, the evaluation folder, the report folder."""
    return [out_dir / "libero" / _trace_name(m, p) for m, p in DEMO_RUNS], out_dir / "eval", out_dir / "report"


def check_demo_outputs(out_dir: Path, *, force: bool) -> None:
    """Raise a usage error, before anything runs, for an odd `out_dir` or (without `force`) an existing output."""
    from replay.evaluate import check_eval_output

    check_folder_output(out_dir, force=True)
    traces, evaluation, report = demo_outputs(out_dir)
    if traces[0].parent.exists():
        for trace in traces:
            check_file_output(trace, force=force)
    if out_dir.is_dir():
        check_eval_output(evaluation, force=force)
        check_folder_output(report, force=force)


def run_main_job(out_dir: Path, *, jobs: int | None = None, episodes_per_cell: int = 1, seed: int = 0,
                 force: bool = False, policies: tuple[str, ...] = DEMO_POLICIES) -> int:  # fmt: skip
    """Run the five stages into `out_dir`; returns 0 when everything verifies and replays identically.

    Without `force`, refuses (before the first stage) to run when one of its outputs exists."""
    from replay.evaluate import DEFAULT_METHODS, EvalConfig, format_summary, run_eval
    from replay.policy.registry import build_policy
    from replay.replayer import replay_file
    from replay.sim.axes import CELL_AXES
    from replay.sim.tasks import SUITES
    from verifier.audit_report import write_report

    if jobs is None:
        jobs = min(2, os.cpu_count() or 1)
    if not 1 <= jobs <= 64:
        raise UsageError(f"--jobs must be between 1 and 64, got {jobs}")
    if not policies:
        raise UsageError("--policies names no policy")
    # Every option is checked before stage 1 writes anything: the configuration (suites, cells, episodes,
    # policies) by building it, each policy by building it once, as `town eval` does.
    config = EvalConfig(suites=SUITES, axes=CELL_AXES, episodes_per_cell=episodes_per_cell,
                        methods=DEFAULT_METHODS, seed=seed, policies=policies)  # fmt: skip
    for spec in config.panel:
        build_policy(spec, renderer=config.renderer, image_size=config.image_size)
    check_demo_outputs(out_dir, force=force)
    for folder in (out_dir, out_dir / "libero"):
        try:
            folder.mkdir(exist_ok=True)
        except OSError as err:
            raise OutputError(folder, f"cannot create: {err.strerror or err}") from err
    print("== 1/5 routing audit: the original LIBERO instructions")
    routing = run_routing_audit(out_dir / "libero", force=force)
    print(f"== 2/5 paired evaluation: {len(SUITES)} suites x {len(CELL_AXES)} cells x {episodes_per_cell} "
          f"episode(s) x {len(DEFAULT_METHODS)} methods x {len(config.panel)} policies ({', '.join(config.panel)}), "
          f"{jobs} worker(s)")  # fmt: skip
    result = run_eval(config, out_dir / "eval", jobs=jobs, force=force)
    print(format_summary(result, config))
    print("\n== 3/5 verification")
    verified = verify_traces([*routing, *result.traces])
    print("\n== 4/5 replay of a sample (the first episode of each evaluation trace)")
    replayed = 0
    for trace in result.traces:
        for r in replay_file(trace):
            print(f"  {trace.name}  {r.episode_id}  {r.describe()}  ({r.seconds:.2f} s)")
            replayed = max(replayed, {"identical": 0, "tracked": 0, "diverged": 1, "unreplayable": 2}[r.status])
            break
    print("\n== 5/5 report")
    written = write_report([str(out_dir / "libero"), str(out_dir / "eval")], out_dir / "report", force=force)
    print(f"wrote {len(written)} files to {out_dir / 'report'}: {', '.join(p.name for p in written)}")
    return max(verified, replayed)


def _trace_name(method: str, profile: str) -> str:
    return f"libero_{method}_{profile}.mcap" if method == "town" else f"libero_{method}.mcap"


def run_routing_audit(out_dir: Path, *, force: bool = False) -> list[Path]:
    """Route the embedded LIBERO tasks with every DEMO_RUNS configuration; returns the traces.

    A trace that exists is replaced (once complete) only with `force`."""
    tasks = libero_tasks()
    goals = {f"{t.suite}/{t.task}": t.goal for t in tasks}
    inputs = [RouteInput(i + 1, t.instruction, f"{t.suite}/{t.task}", None) for i, t in enumerate(tasks)]
    encoder = None
    written = []
    print(f"{'method':<11} {'profile':<7} {'bypass':>6} {'rejected':>8} {'authorized':>10} {'goal-match':>10}  trace")
    for method, profile in DEMO_RUNS:
        interface = TownInterface(TownConfig(method=method, profile=profile), encoder=encoder)
        encoder = encoder if encoder is not None else interface.encoder
        out = out_dir / _trace_name(method, profile)
        counts = route_all(interface, inputs, out, source="<builtin>/libero_tasks.jsonl", force=force)
        matched = _goal_matches(out, goals)
        share = f"{matched}/{counts['authorized']}" if method != "raw_append" else "n/a"
        shown = profile if method == "town" else "-"
        print(
            f"{method:<11} {shown:<7} {counts['bypass']:>6} {counts['rejected']:>8} {counts['authorized']:>10} "
            f"{share:>10}  {out}"
        )
        written.append(out)
    print("goal-match: authorized capsules that name the task's bddl goal object and target\n")
    return written


def verify_traces(traces: list[Path]) -> int:
    """`town verify` over the demo's traces; prints the table, returns the verifier's exit code."""
    from verifier.cli import check_paths
    from verifier.results import overall_exit, render_table

    reports = list(check_paths(traces, jobs=1))
    print(render_table(reports))
    return overall_exit(reports)


def _goal_matches(trace: Path, goals: dict[str, list[list[str]]]) -> int:
    matched: Counter[bool] = Counter()
    for record in iter_trace(trace):
        if isinstance(record, Route) and record.capsule is not None and record.input_id is not None:
            matched[capsule_matches_goal(record.capsule.object, record.capsule.target, goals[record.input_id])] += 1
    return matched[True]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `town demo`."""
    p.add_argument("--out-dir", default="traces", help="folder for traces and report (default: traces/)")
    p.add_argument("--jobs", type=int, default=None, help="evaluation workers (default: up to 2)")
    p.add_argument("--episodes-per-cell", type=int, default=1, help="episodes per cell (default: 1)")
    p.add_argument("--policies", default=",".join(DEMO_POLICIES),
                   help=f"comma-separated policies to evaluate (default: {','.join(DEMO_POLICIES)})")  # fmt: skip
    p.add_argument("--force", action="store_true",
                   help="replace an earlier demo's outputs, each once its new version is complete")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    """`town demo`: the five stages; the worst exit code of verification and replay."""
    policies = tuple(p.strip() for p in args.policies.split(",") if p.strip())
    return run_main_job(Path(args.out_dir), jobs=args.jobs, episodes_per_cell=args.episodes_per_cell,
                        force=args.force, policies=policies)  # fmt: skip
