"""`town eval` and `town replay`: argument parsing and output (the work is in `evaluate`, `replayer`).

Exit codes of `town replay`: 0 every episode replayed identically, 1 an episode diverged, 2 an
episode cannot be replayed here (unknown backend, another MuJoCo version, model or policy hash)
or a trace is damaged, 3 bad usage. A damaged trace is reported after the episodes before the
damage have been replayed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from schema.cli_support import EXIT_DATA, EXIT_OK, EXIT_USAGE, EXIT_VIOLATION
from schema.errors import TraceError, UsageError
from schema.outputs import OutputError, check_file_output, check_folder_output, write_text
from town_core.options import add_profile_arguments


def _names(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


def add_eval_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `town eval`."""
    from replay.evaluate import DEFAULT_METHODS
    from replay.sim.axes import CELL_AXES
    from replay.sim.tasks import SUITES

    p.add_argument("--suites", default=",".join(SUITES), help=f"comma-separated (default: {','.join(SUITES)})")
    p.add_argument("--axes", default=",".join(CELL_AXES),
                   help=f"comma-separated cells, 'none' = unperturbed (default: {','.join(CELL_AXES)})")  # fmt: skip
    p.add_argument("--episodes-per-cell", type=int, default=1, help="episodes per (suite, axis) cell (default: 1)")
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                   help=f"comma-separated methods (default: {','.join(DEFAULT_METHODS)})")  # fmt: skip
    add_profile_arguments(p)
    p.add_argument("--seed", type=int, default=0, help="run seed; every episode's seed derives from it (default: 0)")
    p.add_argument("--policy", default=None, metavar="MODULE:ATTR",
                   help="the frozen policy to evaluate (default: the reference policy)")  # fmt: skip
    p.add_argument("--jobs", type=int, default=1, help="worker processes, one trace per method each (default: 1)")
    p.add_argument("--out", required=True, help="folder for the traces and summary.json")
    p.add_argument("--force", action="store_true",
                   help="replace an evaluation already in --out, once the new one has finished")  # fmt: skip
    # Signing needs the verifier, which replay does not import: `town eval` runs through
    # `town_cli.evaluate`, which signs the traces once this command has written them.
    p.add_argument("--sign", metavar="KEYFILE", default=None,
                   help="after the run, verify and sign each trace with this private key (TRACE.sig.json)")  # fmt: skip


def eval_config(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    """The EvalConfig the parsed options name."""
    from replay.evaluate import EvalConfig

    return EvalConfig(
        suites=_names(args.suites),
        axes=_names(args.axes),
        episodes_per_cell=args.episodes_per_cell,
        methods=_names(args.methods),
        profile=args.profile,
        renderer=args.renderer,
        memory=args.memory,
        seed=args.seed,
        policy=args.policy,
    )


def run_eval_command(args: argparse.Namespace) -> int:
    """`town eval`: run (traces and summary.json, see `replay.evaluate.run_eval`), print the summary table."""
    from replay.evaluate import check_eval_output, format_summary, plan, run_eval

    config = eval_config(args)
    if config.policy is not None:
        from town_core.policy import load_policy

        load_policy(config.policy)  # a bad spec is a usage error here, not in a worker
    if not 1 <= args.jobs <= 64:
        raise UsageError(f"--jobs must be between 1 and 64, got {args.jobs}")
    out = Path(args.out)
    check_eval_output(out, force=args.force, inputs=(config.memory,))  # before the first line of output
    episodes = len(plan(config)) * len(config.methods)
    print(f"eval {config.run_id}: {episodes} episodes ({len(config.methods)} methods, paired) -> {out}/",
          file=sys.stderr)  # fmt: skip
    result = run_eval(config, out, jobs=args.jobs, force=args.force)  # writes summary.json too
    print(format_summary(result, config))
    print(f"traces: {', '.join(str(p) for p in result.traces)}")
    return EXIT_OK


def add_import_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `town import lerobot`."""
    sub = p.add_subparsers(dest="import_format", required=True, parser_class=type(p))
    lr = sub.add_parser("lerobot", help="a LeRobot dataset (v2.1 or v3.0) on disk -> a town trace")
    lr.add_argument("dataset", help="the dataset's root folder (holding meta/info.json)")
    lr.add_argument("--out", required=True, help="trace file to write (.mcap)")
    lr.add_argument("--routes", default=None, help="route trace of the deployed gate (episodes match by input_id)")
    lr.add_argument("--policy", default=None, help="policy id of the logged episodes (without --routes)")
    lr.add_argument("--policy-sha256", default=None, help="its parameter SHA-256 (without --routes)")
    lr.add_argument("--method", default=None,
                    help="import only episodes whose logged method is this (and re-resolve with it)")  # fmt: skip
    # For re-resolved routes (without --routes); logged openpi prompts are pi05's.
    add_profile_arguments(lr, renderer="pi05")
    lr.add_argument("--force", action="store_true", help="overwrite --out if it exists")


def run_import_command(args: argparse.Namespace) -> int:
    """`town import lerobot`: one line of counts, and one per prompt-hash mismatch."""
    from replay.lerobot.importer import import_lerobot
    from town_core.config import TownConfig

    config = TownConfig(method=args.method or "town", profile=args.profile, renderer=args.renderer, memory=args.memory)
    root = Path(args.dataset)
    if not root.is_dir():
        raise UsageError(f"{root}: no such dataset folder")
    routes = Path(args.routes) if args.routes else None
    result = import_lerobot(root, Path(args.out), routes=routes, config=None if routes else config,
                            policy_id=args.policy, policy_sha256=args.policy_sha256, force=args.force,
                            method=args.method)  # fmt: skip
    skipped = f", {result.skipped} of other methods skipped" if result.skipped else ""
    print(f"imported {result.episodes} episodes, {result.steps} steps -> {result.out} "
          f"({result.matched} routes matched, {result.re_resolved} re-resolved{skipped})")  # fmt: skip
    for line in result.prompt_mismatches:
        print(f"  prompt hash differs from its route: {line}")
    return EXIT_OK


def add_replay_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `town replay`."""
    p.add_argument("traces", nargs="+", help="trace files or folders")
    p.add_argument("--episode", action="append", default=None, metavar="ID",
                   help="replay only this episode id (repeatable)")  # fmt: skip
    p.add_argument("--json", default=None, help="also write the results as JSON to this file")
    p.add_argument("--force", action="store_true",
                   help="overwrite --json if it exists; write into a non-empty --plots folder")  # fmt: skip
    p.add_argument("--model", default=None, help="logged episodes: MJCF of the arm (default: piper-control's PiPER)")
    p.add_argument("--joint-tolerance", type=float, default=1e-4,
                   help="logged episodes: largest joint difference counted identical (default: 1e-4)")  # fmt: skip
    p.add_argument("--plots", default=None, help="logged episodes: folder for end-effector path plots")
    p.add_argument("--policy", default=None, metavar="MODULE:ATTR",
                   help="logged episodes: a deterministic policy re-inferring each action from its observation")
    p.add_argument("--action-tolerance", type=float, default=1e-6,
                   help="with --policy: largest action difference counted identical (default 1e-6)")


def run_replay_command(args: argparse.Namespace) -> int:
    """`town replay`: one line per episode, then the exit code of the worst outcome."""
    from replay.logged import LoggedOptions
    from replay.replayer import replay_file
    from schema.paths import trace_files
    from town_core.policy import load_policy

    files = trace_files(args.traces)
    if not args.joint_tolerance >= 0:
        raise UsageError(f"--joint-tolerance must be a non-negative number, got {args.joint_tolerance}")
    if args.model is not None and not Path(args.model).is_file():
        raise UsageError(f"--model {args.model}: no such file")
    # The outputs are checked before anything is replayed: an existing one, an input, odd paths.
    inputs = [*args.traces, *files, args.model]
    if args.json is not None:
        check_file_output(args.json, force=args.force, inputs=inputs)
    if args.plots is not None:
        plots = check_folder_output(args.plots, force=args.force, inputs=inputs)
        try:
            plots.mkdir(exist_ok=True)
        except OSError as err:
            raise OutputError(plots, f"cannot create: {err.strerror or err}") from err
    if not args.action_tolerance >= 0:
        raise UsageError(f"--action-tolerance must be a non-negative number, got {args.action_tolerance}")
    policy = load_policy(args.policy) if args.policy else None
    options = LoggedOptions(model_path=args.model, joint_tolerance=args.joint_tolerance, plot_dir=args.plots,
                            policy=policy, action_tolerance=args.action_tolerance)  # fmt: skip
    results, damaged = [], []
    for path in files:
        try:
            for r in replay_file(path, episode_ids=args.episode, logged=options):
                results.append(r)
                print(f"{r.file}  {r.episode_id}  {r.describe()}  ({r.seconds:.2f} s)")
                for line in r.details:
                    print(f"    {line}")
        except TraceError as err:
            damaged.append(f"{path}: {err}")
            print(f"{path}: cannot read further: {err}", file=sys.stderr)
    if args.episode and not results and not damaged:
        raise UsageError(f"no episode {', '.join(args.episode)} in {', '.join(map(str, files))}")
    counts = {s: sum(r.status == s for r in results) for s in ("identical", "diverged", "unreplayable")}
    tail = f"; {len(damaged)} damaged file(s)" if damaged else ""
    print(f"{len(results)} episodes: {counts['identical']} identical, {counts['diverged']} diverged, "
          f"{counts['unreplayable']} unreplayable{tail}")  # fmt: skip
    if args.json:
        rows = [{"file": r.file, "episode_id": r.episode_id, "status": r.status, "steps": r.steps,
                 "seconds": r.seconds, "reason": r.reason, "details": list(r.details),
                 "divergence": None if r.divergence is None else vars(r.divergence)} for r in results]  # fmt: skip
        blob = json.dumps({"episodes": rows, "damaged": damaged}, indent=2)
        write_text(args.json, blob + "\n", force=args.force, inputs=inputs)
    if damaged or counts["unreplayable"]:
        return EXIT_DATA
    return EXIT_VIOLATION if counts["diverged"] else EXIT_OK


__all__ = [
    "EXIT_USAGE",
    "add_eval_arguments",
    "add_import_arguments",
    "add_replay_arguments",
    "run_eval_command",
    "run_import_command",
    "run_replay_command",
]
