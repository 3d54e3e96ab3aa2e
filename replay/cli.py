"""`town eval` and `town replay`: argument parsing and output (the work is in `evaluate`, `replayer`).

Exit codes of `town replay`: 0 every episode replayed identically (a logged real-robot episode:
tracked within the physical tolerance), 1 an episode diverged, 2 an episode cannot be replayed
here (unknown backend, another MuJoCo version, model or policy hash) or a trace is damaged, 3 bad
usage. A damaged trace is reported after the episodes before the
damage have been replayed.
"""

from __future__ import annotations

import argparse
import json
import math
import re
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
    p.add_argument("--images", action="store_true",
                   help="also write Foxglove channels: camera frames (PNG), end-effector pose, route log")  # fmt: skip
    p.add_argument("--image-every", type=int, default=None, metavar="K",
                   help="--images: a camera frame every K steps (default: 1)")  # fmt: skip
    from replay.policy.registry import POLICY_NAMES

    p.add_argument("--policy", default=None, metavar="NAME|MODULE:ATTR",
                   help=f"the frozen policy to evaluate: {', '.join(POLICY_NAMES)}, or your own as MODULE:ATTR "
                        "(default: reference, the scripted fixture)")  # fmt: skip
    p.add_argument("--policies", default=None, metavar="A,B,...",
                   help="several policies in one paired evaluation, e.g. "
                        f"{','.join(POLICY_NAMES[1:])}: one trace per policy per method per worker")  # fmt: skip
    p.add_argument("--jobs", type=int, default=1, help="worker processes, one trace per method each (default: 1)")
    p.add_argument("--engine", default="local", choices=("local", "ray"),
                   help="local processes (default) or Ray tasks, one per shard (--jobs shards); needs the ray extra")
    p.add_argument("--address", default=None, metavar="auto|HOST:PORT",
                   help="--engine ray: join this Ray cluster (default: start a local instance)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="--engine ray without --address: CPUs of the local instance (default: all)")
    p.add_argument("--out", required=True, help="folder for the traces and summary.json")
    p.add_argument("--force", action="store_true",
                   help="replace an evaluation already in --out, once the new one has finished")  # fmt: skip
    # Signing needs the verifier, which replay does not import: `town eval` runs through
    # `town_cli.evaluate`, which signs the traces once this command has written them.
    p.add_argument("--sign", metavar="KEYFILE", default=None,
                   help="after the run, verify and sign each trace with this private key (TRACE.sig.json)")  # fmt: skip


def _images(args: argparse.Namespace) -> int:
    """`EvalConfig.images` from --images and --image-every (0: no Foxglove channels)."""
    every = getattr(args, "image_every", None)
    if not getattr(args, "images", False):
        if every is not None:
            raise UsageError("--image-every needs --images")
        return 0
    if every is None:
        return 1
    if every < 1:
        raise UsageError(f"--image-every must be between 1 and 10000, got {every}")
    return int(every)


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
        policies=_names(args.policies) if args.policies is not None else (),
        images=_images(args),
        **({"capsule": args.capsule} if getattr(args, "capsule", None) else {}),
    )


def run_eval_command(args: argparse.Namespace) -> int:
    """`town eval`: run (traces and summary.json, see `replay.evaluate.run_eval`), print the summary table."""
    from replay.evaluate import check_eval_output, format_summary, plan, run_eval
    from replay.policy.registry import build_policy

    if args.policies is not None and not _names(args.policies):
        raise UsageError("--policies names no policy")
    config = eval_config(args)
    for spec in config.panel:
        # A bad spec or checkpoint is an error here, not in a worker (built again there; cached here for --jobs 1).
        build_policy(spec, renderer=config.renderer, image_size=config.image_size)
    if not 1 <= args.jobs <= 64:
        raise UsageError(f"--jobs must be between 1 and 64, got {args.jobs}")
    out = Path(args.out)
    resume = (config, args.jobs) if getattr(args, "engine", "local") == "ray" else None
    check_eval_output(out, force=args.force, inputs=(config.memory,), resume=resume)  # before any output
    engine = getattr(args, "engine", "local")
    if engine not in ("local", "ray"):
        raise UsageError(f"--engine must be local or ray, got {engine!r}")
    _check_ray_options(engine, getattr(args, "address", None), getattr(args, "workers", None))
    if engine == "ray":
        from replay.ray_engine import require_ray

        require_ray()  # a missing extra is a usage error before anything is written
    if config.memory is not None:  # a bad memory file is one error line, before the plan line
        from town_core.memory import load_memory

        load_memory(config.memory)
    episodes = len(plan(config)) * len(config.methods) * len(config.panel)
    policies = f"{len(config.panel)} policies x " if config.several else ""
    print(f"eval {config.run_id}: {episodes} episodes ({policies}{len(config.methods)} methods, paired) -> {out}/",
          file=sys.stderr)  # fmt: skip
    result = run_eval(config, out, jobs=args.jobs, force=args.force, engine=engine,  # writes summary.json too
                      address=getattr(args, "address", None), workers=getattr(args, "workers", None))
    print(format_summary(result, config))
    print(f"traces: {', '.join(str(p) for p in result.traces)}")
    return EXIT_OK


_RAY_ADDRESS = re.compile(r"(ray://)?[A-Za-z0-9_.\-]+:[0-9]{1,5}|\[[0-9A-Fa-f:.]+\]:[0-9]{1,5}")


def _check_ray_options(engine: str, address: str | None, workers: int | None) -> None:
    """--address and --workers belong to --engine ray; an address is `auto` or HOST:PORT, workers at least 1."""
    if engine != "ray":
        for name, value in (("--address", address), ("--workers", workers)):
            if value is not None:
                raise UsageError(f"{name} needs --engine ray")
        return
    if address is not None:
        port = address.rsplit(":", 1)[-1]
        if address != "auto" and not (_RAY_ADDRESS.fullmatch(address) and 1 <= int(port) <= 65535):
            raise UsageError(f"--address {address!r}: expected auto, HOST:PORT or ray://HOST:PORT")
        if workers is not None:
            raise UsageError("--workers sizes a local Ray instance; with --address the cluster has its own")
        from replay.ray_engine import probe_address

        probe_address(address)  # ray.init would retry an address nothing answers at without end
    if workers is not None and not 1 <= workers <= 4096:
        raise UsageError(f"--workers must be between 1 and 4096, got {workers}")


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
    lr.add_argument("--foxglove", action="store_true",
                    help="also write Foxglove channels: the end-effector pose and path (forward kinematics of each "
                         "logged PiPER state; beside it, the pose of its commands replayed on the model) and a log "
                         "line per route")  # fmt: skip
    lr.add_argument("--model", default=None,
                    help="--foxglove: MJCF of the arm (default: piper-control's PiPER, as town replay)")  # fmt: skip
    lr.add_argument("--force", action="store_true", help="overwrite --out if it exists")


def run_import_command(args: argparse.Namespace) -> int:
    """`town import lerobot`: one line of counts, and one per prompt-hash mismatch."""
    from replay.lerobot.importer import import_lerobot
    from town_core.config import TownConfig

    config = TownConfig(method=args.method or "town", profile=args.profile, renderer=args.renderer, memory=args.memory,
                        **({"capsule": args.capsule} if getattr(args, "capsule", None) else {}))  # fmt: skip
    root = Path(args.dataset)
    if not root.is_dir():
        raise UsageError(f"{root}: no such dataset folder")
    routes = Path(args.routes) if args.routes else None
    model = Path(args.model) if args.model is not None else None
    if model is not None and args.foxglove and not model.is_file():
        raise UsageError(f"--model {model}: no such file")
    result = import_lerobot(root, Path(args.out), routes=routes, config=None if routes else config,
                            policy_id=args.policy, policy_sha256=args.policy_sha256, force=args.force,
                            method=args.method, foxglove=args.foxglove, model=model)  # fmt: skip
    skipped = f", {result.skipped} of other methods skipped" if result.skipped else ""
    language = f", {result.language_routes} routes of language annotations" if result.language_routes else ""
    unrouted = f" ({result.language_unrouted} without a route in --routes)" if result.language_unrouted else ""
    print(f"imported {result.episodes} episodes, {result.steps} steps -> {result.out} "
          f"({result.matched} routes matched, {result.re_resolved} re-resolved{skipped}{language}{unrouted})")
    for line in result.prompt_mismatches:
        print(f"  prompt hash differs from its route: {line}")
    if result.not_piper is not None:  # the trace is whole; only `town replay` needs the PiPER
        print(f"  not replayable on the PiPER model (town replay calls these episodes unreplayable; verify and "
              f"report take them): {result.not_piper}")  # fmt: skip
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
    p.add_argument("--joint-tolerance", type=float, default=None,
                   help="logged episodes: largest joint difference (rad; m for the gripper) a tracked step may "
                        "have (default: the physical tolerance, 2 mrad per joint, 1 mm gripper and end effector)")
    p.add_argument("--plots", default=None, help="logged episodes: folder for end-effector path plots")
    p.add_argument("--policy", default=None, metavar="NAME|MODULE:ATTR",
                   help="a deterministic policy re-inferring each action from its observation (logged episodes; "
                        "simulated ones rebuild the header's registered policy by default)")  # fmt: skip
    p.add_argument("--action-tolerance", type=float, default=1e-6,
                   help="with --policy: largest action difference counted identical (default 1e-6)")


def run_replay_command(args: argparse.Namespace) -> int:
    """`town replay`: one line per episode, then the exit code of the worst outcome."""
    from replay.logged import LoggedOptions
    from replay.policy.registry import build_policy
    from replay.replayer import STATUSES, replay_file
    from schema.paths import trace_files

    files = trace_files(args.traces)
    if args.joint_tolerance is not None and not 0 <= args.joint_tolerance < math.inf:  # NaN and inf too
        raise UsageError(f"--joint-tolerance must be a finite non-negative number, got {args.joint_tolerance}")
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
    if not 0 <= args.action_tolerance < math.inf:
        raise UsageError(f"--action-tolerance must be a finite non-negative number, got {args.action_tolerance}")
    policy = build_policy(args.policy) if args.policy else None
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
    counts = {s: sum(r.status == s for r in results) for s in STATUSES}
    tail = f"; {len(damaged)} damaged file(s)" if damaged else ""
    tracked = f"{counts['tracked']} tracked within tolerance, " if counts["tracked"] else ""
    print(f"{len(results)} episodes: {counts['identical']} identical, {tracked}{counts['diverged']} diverged, "
          f"{counts['unreplayable']} unreplayable{tail}")  # fmt: skip
    if args.json:
        rows = [{"file": r.file, "episode_id": r.episode_id, "status": r.status, "steps": r.steps,
                 "seconds": r.seconds, "reason": r.reason, "details": list(r.details),
                 "tolerance": r.tolerance or None,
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
