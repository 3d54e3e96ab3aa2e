"""`town verify PATH...` (also installed as `town-verify`): check every property on every trace.

Exit codes: 0 every property holds (warnings allowed), 1 a property is violated, 2 a trace is
unreadable or malformed (what was read before the damage is still checked and reported),
3 bad usage. The table goes to stdout; `--json FILE` and `--junit FILE` write reports.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

from schema.cli_support import Parser, run_guarded
from schema.errors import DataError, TownError, UsageError
from schema.paths import trace_files
from verifier.results import FileReport, overall_exit, render_table, write_json, write_junit
from verifier.scan import check_file


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of `town verify` (shared with `town-verify`)."""
    p.add_argument("paths", nargs="+", help="trace files, or folders searched recursively for *.mcap")
    p.add_argument("--json", metavar="FILE", help="write a machine-readable report ('-' for stdout)")
    p.add_argument("--junit", metavar="FILE", help="write JUnit XML for CI systems")
    p.add_argument("--jobs", type=int, default=1, help="check files in N parallel processes (default 1)")
    p.add_argument("--recompute", action="store_true", help="R1: rebuild the interface and re-run every route")
    p.add_argument("--memory", help="with --recompute: the memory file the trace was made with")
    p.add_argument("--checkpoint", help="with --recompute: the open_clip checkpoint the trace was made with")
    p.add_argument("--manifest", help="with --recompute: the task_prior manifest file the trace was made with")


@dataclass(frozen=True)
class _Failure:
    """A worker's error, sent back as plain data (the error classes do not pickle)."""

    usage: bool
    message: str


def _check_one(args: tuple[str, bool, str | None, str | None, str | None]) -> FileReport | _Failure:
    path, recompute, memory, checkpoint, manifest = args
    try:
        if not recompute:
            return check_file(path)
        from verifier.recompute import RecomputeInputs, Recomputer

        return check_file(path, Recomputer(RecomputeInputs(memory, checkpoint, manifest)))
    except TownError as err:
        return _Failure(isinstance(err, UsageError), str(err))


def _raise_failure(result: FileReport | _Failure) -> FileReport:
    if isinstance(result, _Failure):
        raise UsageError(result.message) if result.usage else DataError(result.message)
    return result


def check_paths(files: Sequence[Path], jobs: int, *, recompute: bool = False, memory: str | None = None,
                checkpoint: str | None = None, manifest: str | None = None) -> Iterator[FileReport]:  # fmt: skip
    """Reports in file order; with jobs > 1, files are checked in parallel worker processes."""
    work = [(str(f), recompute, memory, checkpoint, manifest) for f in files]
    if jobs <= 1 or len(work) == 1:
        yield from map(_raise_failure, map(_check_one, work))
        return
    with get_context("spawn").Pool(min(jobs, len(work))) as pool:
        yield from map(_raise_failure, pool.imap(_check_one, work))


def run(args: argparse.Namespace) -> int:
    """Run a parsed `verify` command; returns the exit code."""
    if args.jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {args.jobs}")
    if not args.recompute and (args.memory or args.checkpoint or args.manifest):
        raise UsageError("--memory, --checkpoint and --manifest only apply with --recompute")
    files = trace_files(args.paths)
    reports = list(check_paths(files, args.jobs, recompute=args.recompute, memory=args.memory,
                               checkpoint=args.checkpoint, manifest=args.manifest))  # fmt: skip
    print(render_table(reports))
    if args.json == "-":
        import json

        from verifier.results import to_json

        print(json.dumps(to_json(reports), indent=1))
    elif args.json:
        write_json(reports, args.json)
    if args.junit:
        write_junit(reports, args.junit)
    return overall_exit(reports)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `town-verify`."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    parser = Parser(prog="town-verify", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run_guarded(run, parser.parse_args(argv), "town-verify")


if __name__ == "__main__":
    raise SystemExit(main())
