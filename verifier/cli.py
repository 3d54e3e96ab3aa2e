"""`town verify PATH...` (also installed as `town-verify`): check every property on every trace.

Exit codes: 0 every property holds (warnings allowed), 1 a property is violated, 2 a trace is
unreadable or malformed (what was read before the damage is still checked and reported),
3 bad usage. The table goes to stdout; `--json FILE` and `--junit FILE` write reports.
With `--trusted-key PUBFILE`, A1 checks each trace's signature `TRACE.sig.json` (`verifier.signatures`).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Iterator, Sequence
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING

from schema.cli_support import Parser, run_guarded, stdout_closed
from schema.container import DEFAULT_LIMITS, Limits
from schema.errors import UsageError
from schema.outputs import check_file_output, distinct_outputs
from schema.paths import trace_files
from verifier.results import FileReport, overall_exit, render_table, tile_routes, write_json, write_junit
from verifier.scan import check_file

if TYPE_CHECKING:
    from schema.signing import TrustedKeys

# One file's work: path, recompute, memory, checkpoint, manifest.
_Work = tuple[str, bool, str | None, str | None, str | None, Limits]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of `town verify` (shared with `town-verify`)."""
    p.add_argument("paths", nargs="+", help="trace files, or folders searched recursively for *.mcap")
    p.add_argument("--json", metavar="FILE", help="write a machine-readable report ('-' for stdout)")
    p.add_argument("--junit", metavar="FILE", help="write JUnit XML for CI systems")
    p.add_argument("--force", action="store_true", help="overwrite --json and --junit files that exist")
    p.add_argument("--jobs", type=int, default=1, help="check files in N parallel processes (default 1)")
    p.add_argument("--recompute", action="store_true", help="R1: rebuild the interface and re-run every route")
    p.add_argument("--memory", help="with --recompute: the memory file the trace was made with")
    p.add_argument("--checkpoint", help="with --recompute: the open_clip checkpoint the trace was made with")
    p.add_argument("--manifest", help="with --recompute: the task_prior manifest file the trace was made with")
    for name, default in (("max-chunk-bytes", DEFAULT_LIMITS.max_chunk_bytes),
                          ("max-message-bytes", DEFAULT_LIMITS.max_message_bytes),
                          ("max-total-bytes", DEFAULT_LIMITS.max_total_bytes)):  # fmt: skip
        p.add_argument(f"--{name}", type=int, default=default, metavar="N",
                       help=f"refuse (exit 2) a file past this bound (default {default})")  # fmt: skip
    p.add_argument("--trusted-key", action="append", metavar="PUBFILE",
                   help="A1: a public key (PEM) whose signature TRACE.sig.json is trusted; repeatable")  # fmt: skip
    p.add_argument("--require-signature", action="store_true",
                   help="with --trusted-key: a trace without TRACE.sig.json violates A1")  # fmt: skip


def _check_one(args: _Work) -> FileReport:
    # A worker's TownError (a recompute input mismatch, ...) pickles: the pool re-raises it in the
    # parent with its own class and fields.
    path, recompute, memory, checkpoint, manifest, limits = args
    if not recompute:
        return check_file(path, limits=limits)
    from verifier.recompute import RecomputeInputs, Recomputer

    return check_file(path, Recomputer(RecomputeInputs(memory, checkpoint, manifest)), limits=limits)


def _check_task(task: tuple[_Work, TrustedKeys | None, bool]) -> FileReport:
    # The catalogue, then (with trusted keys) A1, in the same process: the file is hashed around its check.
    work, trusted, require_signature = task
    if trusted is None:
        return _check_one(work)
    from verifier.signatures import check_signed

    return check_signed(work[0], trusted, require_signature, lambda: _check_one(work))


def check_paths(files: Sequence[Path], jobs: int, *, recompute: bool = False, memory: str | None = None,
                checkpoint: str | None = None, manifest: str | None = None, trusted: TrustedKeys | None = None,
                require_signature: bool = False, limits: Limits = DEFAULT_LIMITS) -> Iterator[FileReport]:  # fmt: skip
    """Reports in file order; with jobs > 1, files are checked in parallel worker processes.
    With `trusted` keys, A1 is checked too (`verifier.signatures`); `limits` bound each file's cost."""
    work = [((str(f), recompute, memory, checkpoint, manifest, limits), trusted, require_signature) for f in files]
    if jobs <= 1 or len(work) == 1:
        yield from map(_check_task, work)
        return
    with get_context(_start_method(recompute)).Pool(min(jobs, len(work))) as pool:
        yield from pool.imap(_check_task, work)


def _start_method(recompute: bool) -> str:
    """How worker processes start. A spawned worker re-imports the verifier (0.3-1.3 s measured here), longer
    than checking a 25,000-route file now takes, so `fork` where the platform has it: the verifier's process
    has started no threads by then. R1 rebuilds the interface (torch, its thread pools) in each worker, and
    forking a process that may hold such threads can deadlock: `--recompute` keeps `spawn`."""
    import multiprocessing

    return "fork" if not recompute and "fork" in multiprocessing.get_all_start_methods() else "spawn"


def _limits(args: argparse.Namespace) -> Limits:
    values = {"max_chunk_bytes": args.max_chunk_bytes, "max_message_bytes": args.max_message_bytes,
              "max_total_bytes": args.max_total_bytes}  # fmt: skip
    for name, value in values.items():
        if value < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be at least 1, got {value}")
    return Limits(**values)


def run(args: argparse.Namespace) -> int:
    """Run a parsed `verify` command; returns the exit code."""
    if args.jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {args.jobs}")
    if not args.recompute and (args.memory or args.checkpoint or args.manifest):
        raise UsageError("--memory, --checkpoint and --manifest only apply with --recompute")
    if args.require_signature and not args.trusted_key:
        raise UsageError("--require-signature needs --trusted-key: the keys a signature must come from")
    files = trace_files(args.paths)
    # Before the (possibly long) check: an existing report, a report over a trace, odd paths.
    inputs = [*args.paths, *files, args.memory, args.checkpoint, args.manifest]
    trusted = None
    if args.trusted_key:
        from schema.signing import load_trusted_keys, signature_path

        trusted = load_trusted_keys(args.trusted_key)
        inputs += [*args.trusted_key, *(signature_path(f) for f in files)]
    json_out = None if args.json in (None, "-") else args.json
    for out in (json_out, args.junit):
        if out is not None:
            check_file_output(out, force=args.force, inputs=inputs)
    distinct_outputs(json_out, args.junit)
    reports = list(check_paths(files, args.jobs, recompute=args.recompute, memory=args.memory,
                               checkpoint=args.checkpoint, manifest=args.manifest, trusted=trusted,
                               require_signature=args.require_signature, limits=_limits(args)))  # fmt: skip
    tile_routes(reports)  # S1 over the files of one run: their route ids tile
    if trusted is not None:
        from verifier.signatures import check_run_shards

        check_run_shards(reports)  # A1 over the files of one signed run: every shard it names is here
    print(render_table(reports))
    if args.json == "-":
        import json

        from verifier.results import to_json

        print(json.dumps(to_json(reports), indent=1))
    elif args.json:
        write_json(reports, args.json, force=args.force, inputs=inputs)
    if args.junit:
        write_junit(reports, args.junit, force=args.force, inputs=inputs)
    return overall_exit(reports)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `town-verify`."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    parser = Parser(prog="town-verify", description=__doc__.splitlines()[0])
    add_arguments(parser)
    try:
        args = parser.parse_args(argv)
    except BrokenPipeError:  # `town-verify --help | head`
        return stdout_closed()
    return run_guarded(run, args, "town-verify")


if __name__ == "__main__":
    raise SystemExit(main())
