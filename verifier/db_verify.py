"""What the audit database keeps of `town verify`: each file is checked before it is loaded.

`verifier.db` runs `verifier.scan.check_file` on every trace before loading it (one streaming
pass). A file with a violation is refused (`RejectedTraceError`, exit 2: bad data for the
database) unless the build allows invalid traces; then it is loaded with `runs.verified = false`
and its findings in `verify_findings`, so that every view can say, and filter, what was not
verified. Warnings (paper's W1) do not make a file unverified. This module turns a `FileReport`
into those rows and the refusal's message.
"""

from __future__ import annotations

from typing import Any

from verifier.results import EXIT_VIOLATION, PROPERTY_IDS, FileReport

# What a refused file's message tells the caller to do about it.
_HOW_TO_LOAD = "the verifier rejects this trace (--allow-invalid loads it, flagged unverified)"


def verdict(report: FileReport) -> tuple[bool, int, int]:
    """(verified, violations, warnings): verified when the file is readable and no property is violated."""
    violations = sum(t.violations for t in report.tallies.values())
    warnings = sum(t.warnings for t in report.tallies.values())
    return report.exit_code == 0, violations, warnings


def refusal(report: FileReport) -> tuple[str, str] | None:
    """(where, problem) of the refusal of a file with a violation, naming its first property; None otherwise.

    The first property is the first in catalogue order (`PROPERTY_IDS`: S1, H1, I1, ...) with a violation.
    """
    if report.exit_code != EXIT_VIOLATION:
        return None
    _, violations, _ = verdict(report)
    for property_id in PROPERTY_IDS:
        tally = report.tallies.get(property_id)
        if tally is None or not tally.violations:
            continue
        first = next((o for o in tally.offenders if not o.warning), None)
        where = f"route {first.route_id}" if first is not None and first.route_id else "trace"
        reason = first.reason if first is not None else f"{tally.violations} violation(s)"
        return where, f"{property_id} violated: {reason} ({violations} violation(s) in all); {_HOW_TO_LOAD}"
    return None  # unreachable: exit code 1 means some tally has a violation


def malformed_refusal(report: FileReport) -> tuple[str, str] | None:
    """(where, problem) for a file the verifier finds malformed although the reader read it; None otherwise."""
    if report.error is None:
        return None
    prefix = f"{report.path}: "
    problem = report.error[len(prefix) :] if report.error.startswith(prefix) else report.error
    return "verification", f"malformed: {problem}; {_HOW_TO_LOAD}"


def finding_rows(sha: str, report: FileReport, loader: list[tuple[str, str | None, str]]) -> list[tuple[Any, ...]]:
    """`verify_findings` rows: the report's offenders in catalogue order, then the loader's findings
    (property, route id, reason)."""
    rows: list[tuple[Any, ...]] = []
    for property_id in PROPERTY_IDS:
        tally = report.tallies.get(property_id)
        for offence in tally.offenders if tally is not None else ():
            rows.append((sha, len(rows), property_id, offence.route_id, offence.warning, offence.reason))
    for property_id, route_id, reason in loader:
        rows.append((sha, len(rows), property_id, route_id, False, f"loader: {reason}"))
    return rows
