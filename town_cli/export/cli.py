"""`town export otel TRACE... (--out FILE.jsonl | --endpoint URL)`: routes as OpenTelemetry spans.

Every trace is verified first, as `town db build` and `town report` do: one the verifier rejects
stops the export (exit 2) unless `--allow-invalid`, which exports it with
`town.trace.verified = false` on its resource and status ERROR on the routes it found violating.
Nothing is written or sent before every trace has been verified and read once.

Exit codes: 0 exported; 2 a trace is unreadable, damaged or rejected by the verifier; 3 bad usage
(a missing file, an output that exists, an odd URL, the `otel` extra missing for `--endpoint`);
4 the endpoint could not be reached or refused the spans. docs/otel.md is the reference.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path
from urllib.parse import urlsplit

from schema.cli_support import EXIT_OK, Parser
from schema.errors import DataError, UsageError
from town_cli.export.model import SpanBatch

EXIT_ENDPOINT = 4
DEFAULT_TIMEOUT = 10.0


class RefusedTraceError(DataError):
    """A trace the verifier rejects, refused unless `--allow-invalid` (exit 2)."""

    def __init__(self, path: str, where: str, problem: str) -> None:
        self.path, self.where, self.problem = path, where, problem
        super().__init__(f"{path}: {where}: {problem}; nothing was exported")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `town export`."""
    sub = p.add_subparsers(dest="export_command", required=True, parser_class=Parser)
    otel = sub.add_parser("otel", help="routes as OpenTelemetry spans: OTLP JSON lines or OTLP/HTTP",
                          description="One span per route (OpenInference kind GUARDRAIL), a child span per "
                                      "check, episodes as parent spans; see docs/otel.md.")  # fmt: skip
    otel.add_argument("traces", nargs="+", metavar="TRACE", help="trace files or folders (searched for *.mcap)")
    where = otel.add_mutually_exclusive_group(required=True)
    where.add_argument("--out", metavar="FILE.jsonl",
                       help="write OTLP JSON: one ExportTraceServiceRequest per line")  # fmt: skip
    where.add_argument("--endpoint", metavar="URL",
                       help="send OTLP/HTTP protobuf to this full URL, e.g. http://localhost:4318/v1/traces "
                            "(needs the otel extra)")  # fmt: skip
    otel.add_argument("--force", action="store_true", help="replace --out if it exists")
    otel.add_argument("--content", action="store_true",
                      help="include instruction, prompt and memory text (left out by default)")  # fmt: skip
    otel.add_argument("--no-steps", action="store_true", help="leave out the step events of episode spans")
    otel.add_argument("--allow-invalid", action="store_true",
                      help="export traces the verifier rejects, flagged (default: refuse, exit 2)")  # fmt: skip
    otel.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT,
                      help=f"seconds the exporter may spend on one request, retries included "
                           f"(--endpoint; default {DEFAULT_TIMEOUT:g})")  # fmt: skip


def _check_endpoint(url: str, timeout: float) -> None:
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise UsageError(f"--endpoint: expected an http:// or https:// URL, got {url!r}")
    try:
        port = parts.port  # ValueError for a port that is not a number from 0 to 65535
    except ValueError:
        port = -1
    if not parts.hostname or port == -1 or port == 0:
        raise UsageError(f"--endpoint: expected http://HOST[:PORT]/PATH with a port from 1 to 65535, got {url!r}")
    if not timeout > 0:
        raise UsageError(f"--timeout must be a positive number of seconds, got {timeout}")


def _verified(path: Path, allow_invalid: bool) -> tuple[bool, dict[str, list[str]]]:
    """(verified, route id -> properties it violates) for one trace; raises `RefusedTraceError`."""
    from verifier.db_verify import malformed_refusal, refusal, verdict
    from verifier.results import PROPERTY_IDS
    from verifier.scan import check_file

    report = check_file(path)
    if not allow_invalid:
        refused = refusal(report) or malformed_refusal(report)
        if refused is not None:
            raise RefusedTraceError(str(path), *refused)
    violations: dict[str, list[str]] = {}
    for property_id in PROPERTY_IDS:
        tally = report.tallies.get(property_id)
        for offence in tally.offenders if tally is not None else ():
            if offence.warning or not offence.route_id:
                continue
            found = violations.setdefault(offence.route_id, [])
            if property_id not in found:
                found.append(property_id)
    return verdict(report)[0], violations


def _batches(files: Sequence[Path], allow_invalid: bool, content: bool, steps: bool) -> Iterator[SpanBatch]:
    """Verify and read every file once (raising before anything is exported), then yield the batches."""
    from town_cli.export.attributes import resource_attributes
    from town_cli.export.spans import ExportOptions, plan_trace, trace_batches

    checked = [(path, *_verified(path, allow_invalid)) for path in files]
    plans = [plan_trace(path) for path in files]
    options = ExportOptions(content=content, steps=steps)

    def stream() -> Iterator[SpanBatch]:
        for (path, verified, violations), plan in zip(checked, plans, strict=True):
            resource = resource_attributes(plan.header, path, verified)
            yield from trace_batches(plan, resource, violations, options)

    return stream()


def _counted(batches: Iterator[SpanBatch], counts: Counter[str]) -> Iterator[SpanBatch]:
    for batch in batches:
        counts.update(span.name for span in batch.spans)
        yield batch


def _summary(counts: Counter[str], files: int) -> str:
    parts = (f"{counts['town.route']} routes", f"{counts['town.check']} checks", f"{counts['town.episode']} episodes")
    return f"{sum(counts.values())} spans ({', '.join(parts)}) from {files} trace(s)"


def run(args: argparse.Namespace) -> int:
    """`town export otel`: 0 exported, 2 bad trace, 3 bad usage, 4 the endpoint failed."""
    from schema.outputs import StagedFile, check_file_output
    from schema.paths import trace_files

    if args.endpoint is not None:
        _check_endpoint(args.endpoint, args.timeout)
        from town_cli.export.otlp_http import require_sdk

        require_sdk()  # before the traces are read: a missing extra is found at once
    files = trace_files(args.traces)
    if args.out is not None:
        check_file_output(args.out, force=args.force, inputs=files)
    counts: Counter[str] = Counter()
    batches = _counted(_batches(files, args.allow_invalid, args.content, not args.no_steps), counts)
    if args.out is not None:
        from town_cli.export.otlp_json import request_line

        with StagedFile(args.out, force=args.force, inputs=files) as staged, \
                open(staged.path, "w", encoding="utf-8") as out:  # fmt: skip
            for batch in batches:
                out.write(request_line(batch))
        print(f"wrote {_summary(counts, len(files))} to {args.out}")
        return EXIT_OK
    from town_cli.export.otlp_http import EndpointError, send

    try:
        send(batches, args.endpoint, args.timeout)
    except EndpointError as err:
        print(f"town export: endpoint error: {err}", file=sys.stderr)
        return EXIT_ENDPOINT
    print(f"sent {_summary(counts, len(files))} to {args.endpoint}")
    return EXIT_OK
