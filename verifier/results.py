"""Verification results: per file and property, and their table, JSON and JUnit renderings.

A `FileReport` never raises; `exit_code` maps it to the CLI's codes: 2 when the file is
unreadable or malformed (what was read before the damage is still reported), 1 when a property
is violated, 0 otherwise (warnings do not fail a file).
"""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from schema.hashing import sha256_file
from schema.outputs import StagedFile, write_text

EXIT_OK, EXIT_VIOLATION, EXIT_MALFORMED = 0, 1, 2
# Offending records kept per property and file; counts are always complete.
MAX_OFFENDERS = 100
PROPERTY_IDS = ("S1", "S2", "H1", "I1", "I2", "I3", "C1", "C2", "C3", "W1", "R1", "A1")
# Why a property checked only on demand has no tally: said in the table and the JSON, never left out silently.
NOT_CHECKED = {"A1": "not checked (no --trusted-key)"}


@dataclass(frozen=True)
class Offence:
    """One route (or episode) that breaks a property, with a one-line reason."""

    route_id: str | None
    reason: str
    warning: bool = False


@dataclass
class Tally:
    """What one property found in one file."""

    checked: int = 0
    violations: int = 0
    warnings: int = 0
    offenders: list[Offence] = field(default_factory=list)


@dataclass
class FileReport:
    """Everything the verifier found in one file."""

    path: str
    routes: int = 0
    steps: int = 0
    episodes: int = 0
    profile: str | None = None
    method: str | None = None
    # The first reason the file is unreadable or malformed (exit 2), if any.
    error: str | None = None
    tallies: dict[str, Tally] = field(default_factory=dict)
    # (run id, route prefix, first, last route number) of a numbered file (not `routes_copied`): `tile_routes`.
    route_span: tuple[str, str, int, int] | None = None
    # A1 with trusted keys, the file's signature verified: (run id, shard, every shard of the run it names or
    # None), for `verifier.signatures.check_run_shards` across files.
    signed_run: tuple[str, int, tuple[int, ...] | None] | None = None

    def tally(self, property_id: str) -> Tally:
        """The tally of one property (created empty on first use)."""
        return self.tallies.setdefault(property_id, Tally())

    def checked(self, property_id: str) -> None:
        """Count one route (or episode) checked for a property."""
        self.tally(property_id).checked += 1

    def add(self, property_id: str, route_id: str | None, reason: str, *, warning: bool = False,
            malformed: bool = False) -> None:  # fmt: skip
        """Record an offence; `malformed` also marks the file unreadable or malformed."""
        t = self.tally(property_id)
        if warning:
            t.warnings += 1
        else:
            t.violations += 1
        if len(t.offenders) < MAX_OFFENDERS:
            t.offenders.append(Offence(route_id, " ".join(reason.split()), warning))
        if malformed:
            self.fail(reason)

    def fail(self, reason: str) -> None:
        """Mark the file unreadable or malformed (the first reason is kept, prefixed by the path)."""
        if self.error is None:
            reason = " ".join(reason.split())
            self.error = reason if reason.startswith(f"{self.path}:") else f"{self.path}: {reason}"

    @property
    def exit_code(self) -> int:
        """2 malformed, 1 violated, 0 holds."""
        if self.error is not None:
            return EXIT_MALFORMED
        return EXIT_VIOLATION if any(t.violations for t in self.tallies.values()) else EXIT_OK


def tile_routes(reports: Sequence[FileReport]) -> None:
    """S1 across files: the files of one run and route prefix, checked together, number their routes without a gap
    or an overlap from the lowest first route (a file with its leading routes removed and `first_route` moved
    past them is noticed when the file before it is checked too). Each finding goes to the later file. Files with
    the same span are copies of one file only when their bytes are (same SHA-256): compared once; a file with the
    same span and other bytes holds the same routes as another (an edited copy, or two runs of one plan)."""
    runs: dict[tuple[str, str], list[tuple[int, int, FileReport]]] = {}
    for report in reports:
        if report.route_span is not None:
            run_id, prefix, first, last = report.route_span
            runs.setdefault((run_id, prefix), []).append((first, last, report))
    for (run_id, prefix), found in runs.items():
        files: dict[tuple[int, int], tuple[int, int, FileReport]] = {}
        for first, last, report in found:
            copied = files.get((first, last))
            if copied is None:
                files[(first, last)] = (first, last, report)
            elif not _same_bytes(copied[2].path, report.path):
                report.add("S1", f"{prefix}-{first:06d}", f"holds the same routes of run {run_id} "
                           f"({prefix}-{first:06d} to {prefix}-{last:06d}) as {copied[2].path}, with other bytes: "
                           f"an edited copy, or {_TWO_RUNS}")  # fmt: skip
        spans = sorted(files.values(), key=lambda f: f[:2])
        for (_, last, before), (first, _, report) in zip(spans, spans[1:], strict=False):
            if first == last + 1:
                continue
            gap = first > last + 1
            what = "routes removed between the files" if gap else f"the files overlap: an edited file, or {_TWO_RUNS}"
            report.add("S1", f"{prefix}-{first:06d}", f"route ids of {prefix} run to {prefix}-{last:06d} in "
                       f"{before.path}, and this file starts at {prefix}-{first:06d}: {what}")  # fmt: skip


# What a collision of two honest runs' route ids means (run ids derive from the plan, not the job count).
_TWO_RUNS = "two runs of one plan checked together (run ids derive from the plan, not from --jobs)? verify them apart"


def _same_bytes(a: str, b: str) -> bool:
    """Whether two files hold the same bytes (SHA-256); an unreadable file is no copy."""
    try:
        return a == b or sha256_file(a) == sha256_file(b)
    except OSError:
        return False


def overall_exit(reports: Sequence[FileReport]) -> int:
    """The worst exit code over files (2 over 1 over 0)."""
    return max((r.exit_code for r in reports), default=EXIT_OK)


def _merged(reports: Sequence[FileReport]) -> dict[str, Tally]:
    merged: dict[str, Tally] = {}
    for report in reports:
        for pid, t in report.tallies.items():
            m = merged.setdefault(pid, Tally())
            m.checked += t.checked
            m.violations += t.violations
            m.warnings += t.warnings
            m.offenders += [o for o in t.offenders if len(m.offenders) < MAX_OFFENDERS]
    return merged


def render_table(reports: Sequence[FileReport], first: int = 3) -> str:
    """The human-readable table: property, checked (records for S1, episodes for I2, routes otherwise),
    violations, warnings, first offenders."""
    merged = _merged(reports)
    routes = sum(r.routes for r in reports)
    lines = [f"{len(reports)} file(s), {routes} routes, {sum(r.episodes for r in reports)} episodes",
             f"{'property':<9}{'checked':>9}{'violations':>12}{'warnings':>10}  first offending routes"]  # fmt: skip
    for pid in PROPERTY_IDS:
        t = merged.get(pid)
        if t is None and pid in ("R1", "I2"):
            continue
        if t is None and pid in NOT_CHECKED:
            lines.append(f"{pid:<9}{NOT_CHECKED[pid]:>9}")
            continue
        t = t or Tally()
        checked = t.checked
        ids = ", ".join(dict.fromkeys(o.route_id or "-" for o in t.offenders[:first]))
        lines.append(f"{pid:<9}{checked:>9}{t.violations:>12}{t.warnings:>10}  {ids}")
    for report in reports:
        if report.error:
            lines.append(f"unreadable or malformed: {report.error}")
    for pid in PROPERTY_IDS:
        t = merged.get(pid)
        if t and t.offenders:
            o = t.offenders[0]
            kind = "warning" if o.warning else "violation"
            lines.append(f"{pid} {kind}: {o.route_id or '-'}: {o.reason}")
    return "\n".join(lines)


def to_json(reports: Sequence[FileReport]) -> dict[str, Any]:
    """The machine-readable report (`--json`)."""
    return {
        "exit_code": overall_exit(reports),
        "not_checked": {pid: why for pid, why in NOT_CHECKED.items() if not any(pid in r.tallies for r in reports)},
        "files": [
            {
                "path": r.path,
                "exit_code": r.exit_code,
                "error": r.error,
                "profile": r.profile,
                "method": r.method,
                "routes": r.routes,
                "steps": r.steps,
                "episodes": r.episodes,
                "properties": {
                    pid: {
                        "checked": t.checked,
                        "violations": t.violations,
                        "warnings": t.warnings,
                        "offenders": [{"route_id": o.route_id, "reason": o.reason, "warning": o.warning}
                                      for o in t.offenders],  # fmt: skip
                    }
                    for pid, t in sorted(r.tallies.items(), key=lambda kv: PROPERTY_IDS.index(kv[0]))
                },
            }
            for r in reports
        ],
    }


def write_json(reports: Sequence[FileReport], path: str, *, force: bool = False,
               inputs: Iterable[str | os.PathLike[str] | None] = ()) -> None:  # fmt: skip
    """Write `to_json` to a file, by `schema.outputs` (moved into place when complete; an existing
    file only with `force`; never one of `inputs`)."""
    text = json.dumps(to_json(reports), indent=1, ensure_ascii=False) + "\n"
    write_text(path, text, force=force, inputs=inputs)


def write_junit(reports: Sequence[FileReport], path: str, *, force: bool = False,
                inputs: Iterable[str | os.PathLike[str] | None] = ()) -> None:  # fmt: skip
    """JUnit XML: one test suite per file, one test case per property, a failure per violation
    (written as `write_json` writes)."""
    suites = ET.Element("testsuites", name="town-verify")
    for r in reports:
        suite = ET.SubElement(suites, "testsuite", name=r.path)
        failures = errors = 0
        if r.error:
            errors += 1
            case = ET.SubElement(suite, "testcase", classname=r.path, name="readable")
            ET.SubElement(case, "error", message=r.error)
        for pid in PROPERTY_IDS:
            t = r.tallies.get(pid)
            if t is None:
                continue
            case = ET.SubElement(suite, "testcase", classname=r.path, name=pid)
            if t.violations:
                failures += 1
                text = "\n".join(f"{o.route_id or '-'}: {o.reason}" for o in t.offenders if not o.warning)
                ET.SubElement(case, "failure", message=f"{t.violations} violation(s) of {pid}").text = text
        suite.set("tests", str(len(suite)))
        suite.set("failures", str(failures))
        suite.set("errors", str(errors))
    with StagedFile(path, force=force, inputs=inputs) as staged:
        ET.ElementTree(suites).write(staged.path, encoding="utf-8", xml_declaration=True)
