"""The `town` command line.

Exit codes (every subcommand): 0 success, 2 bad data (an input line, a memory file, a trace),
3 bad usage (an unknown name, a missing option, an output that exists). Errors print one line.
"""

from __future__ import annotations

import argparse
import os
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

from schema.cli_support import EXIT_OK, Parser, run_guarded
from schema.errors import UsageError
from town_core.config import TownConfig


def _interface_options(p: argparse.ArgumentParser) -> None:
    from town_core.config import METHODS, PROFILES
    from town_core.render import RENDERERS

    p.add_argument("--method", default="town", help=f"one of {', '.join(METHODS)} (default: town)")
    p.add_argument("--profile", default="strict", help=f"one of {', '.join(PROFILES)} (default: strict)")
    p.add_argument("--renderer", default="openvla-oft", help=f"one of {', '.join(RENDERERS)} (default: openvla-oft)")
    p.add_argument("--admission", default="always_on", help="always_on (default) or task_prior")
    p.add_argument("--manifest", default=None, help="task_prior manifest: built-in name or path (default: five-suite)")
    p.add_argument("--memory", default=None, help="memory JSON file (default: the embedded 48-entry LIBERO memory)")
    p.add_argument("--encoder", default="minilm", help="minilm (default) or open_clip:<ARCH>")
    p.add_argument("--checkpoint", default=None, help="local checkpoint for an open_clip encoder")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="town", description="Auditable prompt authority for frozen VLA policies (TOWN-VLA).")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)

    route = sub.add_parser("route", help="route instructions into an MCAP trace")
    route.add_argument("input", help="JSONL (instruction, optional id and label) or text, one instruction a line")
    route.add_argument("--out", required=True, help="trace file to write (.mcap)")
    route.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    _interface_options(route)

    verify = sub.add_parser("verify", help="check every property on traces (also installed as town-verify)")
    from verifier.cli import add_arguments

    add_arguments(verify)

    stats = sub.add_parser("stats", help="Wilson intervals, Fisher and McNemar tests from published counts")
    from verifier.stats_cli import add_arguments as add_stats_arguments

    add_stats_arguments(stats)

    from verifier.db_cli import add_db_arguments, add_sql_arguments

    add_db_arguments(sub.add_parser("db", help="build the DuckDB audit database from traces, or export it as Parquet"))
    add_sql_arguments(sub.add_parser("sql", help="SQL over traces or an audit database; no query: list the tables"))

    trace = sub.add_parser("trace", help="trace file tools")
    trace_sub = trace.add_subparsers(dest="trace_command", required=True, parser_class=Parser)
    recover = trace_sub.add_parser("recover", help="rewrite a truncated trace into a complete one")
    recover.add_argument("file", help="the damaged trace (only read)")
    recover.add_argument("--out", help="where to write the recovered trace (default: FILE.recovered.mcap)")
    recover.add_argument("--force", action="store_true", help="overwrite --out if it exists")

    report = sub.add_parser("report", help="Markdown + HTML audit report with the paper's tables, tests and plots")
    report.add_argument("paths", nargs="+", help="trace files or folders, or one .duckdb audit database")
    report.add_argument("--out", required=True, help="folder for report.md, report.html and the PNG plots")

    # The CLI is the composition root: `replay` depends on `town_core`, not the other way round,
    # so its commands are imported here, lazily, like the verifier's.
    from replay.cli import add_eval_arguments, add_import_arguments, add_replay_arguments

    add_eval_arguments(sub.add_parser("eval", help="paired simulated evaluation on the embedded MuJoCo tabletop"))
    add_import_arguments(sub.add_parser("import", help="import logged episodes (LeRobot datasets) into a trace"))
    add_replay_arguments(sub.add_parser("replay", help="re-execute recorded episodes and report where they diverge"))

    from town_core.fuzz import add_fuzz_arguments

    add_fuzz_arguments(sub.add_parser("fuzz", help="property-based fuzzing of the interface as configured"))

    demo = sub.add_parser(
        "demo", help="the main job: LIBERO routing audit, paired MuJoCo evaluation, verify, replay, report"
    )
    demo.add_argument("--out-dir", default="traces", help="folder for traces and report (default: traces/)")
    demo.add_argument("--jobs", type=int, default=None, help="evaluation workers (default: up to 2)")
    demo.add_argument("--episodes-per-cell", type=int, default=1, help="episodes per cell (default: 1)")
    return parser


def _config(args: argparse.Namespace) -> TownConfig:
    return TownConfig(
        method=args.method,
        profile=args.profile,
        renderer=args.renderer,
        admission=args.admission,
        manifest=args.manifest,
        memory=args.memory,
        encoder=args.encoder,
        encoder_checkpoint=args.checkpoint,
    )


def cmd_route(args: argparse.Namespace) -> int:
    from town_core.inputs import read_inputs
    from town_core.interface import TownInterface
    from town_core.routing import route_all

    out = Path(args.out)
    if out.exists() and not args.force:
        raise UsageError(f"{out} exists; pass --force to overwrite it")
    config = _config(args)
    inputs = read_inputs(args.input)
    interface = TownInterface(config)
    counts = route_all(interface, inputs, out, source=args.input)
    _print_counts(f"{len(inputs)} routes -> {out}", counts)
    return EXIT_OK


def _print_counts(title: str, counts: Counter[str]) -> None:
    print(title)
    for state in ("bypass", "rejected", "authorized"):
        print(f"  {state:<10} {counts.get(state, 0):>7}")


def cmd_demo(args: argparse.Namespace) -> int:
    from replay.demo import run_main_job

    return run_main_job(Path(args.out_dir), jobs=args.jobs, episodes_per_cell=args.episodes_per_cell)


def cmd_verify(args: argparse.Namespace) -> int:
    # The verifier imports `schema` only (and `town_core` for --recompute); dispatching to it from
    # here keeps one `town` entry point without making it depend on the interface.
    from verifier.cli import run

    return run(args)


def cmd_stats(args: argparse.Namespace) -> int:
    from verifier.stats_cli import run

    return run(args)


def cmd_report(args: argparse.Namespace) -> int:
    from verifier.audit_report import write_report

    for raw in args.paths:
        if not Path(raw).exists():
            raise UsageError(f"{raw}: no such file or folder")
    written = write_report(args.paths, Path(args.out))
    print(f"wrote {len(written)} files to {args.out}: {', '.join(p.name for p in written)}")
    return EXIT_OK


def cmd_trace(args: argparse.Namespace) -> int:
    from schema.recover import recover_trace

    src = Path(args.file)
    if not src.is_file():
        raise UsageError(f"{src}: no such file")
    out = Path(args.out) if args.out else src.with_suffix(".recovered.mcap")
    result = recover_trace(src, out, force=args.force)
    kept = f"{result.routes} routes, {result.steps} steps, {result.episodes} episodes"
    if result.damage is None:
        print(f"{src} is complete ({kept}); nothing to recover")
    else:
        print(f"recovered {kept} -> {result.out}\n  dropped after: {result.damage}")
    return EXIT_OK


def cmd_db(args: argparse.Namespace) -> int:
    from verifier.db_cli import run_db

    return run_db(args)


def cmd_sql(args: argparse.Namespace) -> int:
    from verifier.db_cli import run_sql

    return run_sql(args)


def cmd_eval(args: argparse.Namespace) -> int:
    from replay.cli import run_eval_command

    return run_eval_command(args)


def cmd_fuzz(args: argparse.Namespace) -> int:
    from town_core.fuzz import run_fuzz_command

    return run_fuzz_command(args)


def cmd_import(args: argparse.Namespace) -> int:
    from replay.cli import run_import_command

    return run_import_command(args)


def cmd_replay(args: argparse.Namespace) -> int:
    from replay.cli import run_replay_command

    return run_replay_command(args)


COMMANDS = {
    "eval": cmd_eval,
    "replay": cmd_replay,
    "import": cmd_import,
    "fuzz": cmd_fuzz,
    "route": cmd_route,
    "verify": cmd_verify,
    "db": cmd_db,
    "sql": cmd_sql,
    "stats": cmd_stats,
    "report": cmd_report,
    "trace": cmd_trace,
    "demo": cmd_demo,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `town`; returns the exit code."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    # Headless rendering; set before mujoco is first imported.
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = build_parser().parse_args(argv)
    return run_guarded(COMMANDS[args.command], args, f"town {args.command}")


if __name__ == "__main__":
    raise SystemExit(main())
