"""`town trace recover FILE`: rewrite a truncated trace into a complete one."""

from __future__ import annotations

import argparse
from pathlib import Path

from schema.cli_support import EXIT_OK, Parser
from schema.errors import UsageError


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `town trace`."""
    trace_sub = p.add_subparsers(dest="trace_command", required=True, parser_class=Parser)
    recover = trace_sub.add_parser("recover", help="rewrite a truncated trace into a complete one")
    recover.add_argument("file", help="the damaged trace (only read)")
    recover.add_argument("--out", help="where to write the recovered trace (default: FILE.recovered.mcap)")
    recover.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    recover.add_argument("--salvage", action="store_true",
                         help="also rewrite a trace damaged inside (not only cut at its end): keep the records "
                              "before the damage; the result is marked salvaged")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    """Recover the file; says what was kept and where the damage began."""
    from schema.recover import recover_trace

    src = Path(args.file)
    if src.is_dir():
        raise UsageError(f"{src}: is a folder, expected a trace file")
    if not src.is_file():
        raise UsageError(f"{src}: no such file")
    out = Path(args.out) if args.out else src.with_suffix(".recovered.mcap")
    result = recover_trace(src, out, force=args.force, salvage=args.salvage)
    kept = f"{result.routes} routes, {result.steps} steps, {result.episodes} episodes"
    if result.damage is None:
        print(f"{src} is complete ({kept}); nothing to recover")
    else:
        dropped = "dropped from (a seq gap)" if result.seq_gap else "dropped after"
        print(f"{result.mode} {kept} -> {result.out}\n  {dropped}: {result.damage}")
    return EXIT_OK
