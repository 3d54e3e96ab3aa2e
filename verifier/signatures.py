"""A1: the trace is signed by a trusted key over exactly its bytes (`town verify --trusted-key`).

A file-level property, checked after the catalogue: `TRACE.sig.json` beside the trace must be a
DSSE envelope (`schema.signing`) that a trusted key signed, whose statement names this file and
the SHA-256 of all its bytes, and whose signed verify result is the one `town verify` gives
today. Every failure is one A1 violation (exit 1) naming the signature file; a missing signature
file is one only with `--require-signature`. The file is hashed before and after the catalogue
runs, so that a file replaced while it was being checked is not vouched for by the signature of
the bytes found afterwards. Across the files checked together (`check_run_shards`), every shard a
verified statement names for its run must be there with a verified signature of its own; a
statement signed before it named them is verified as before, with a warning.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from importlib.metadata import PackageNotFoundError, version

from schema.constants import DISTRIBUTION
from schema.hashing import sha256_file
from schema.signing import SignatureError, TrustedKeys, VerifyResult, signature_path, verify_signature_file
from verifier.results import EXIT_MALFORMED, EXIT_VIOLATION, FileReport

A1 = "A1"
# Properties a run checks only when asked (R1: --recompute; A1 itself): not part of a signed result.
ON_DEMAND = frozenset({"R1", A1})


def verifier_version() -> str:
    """The installed `town-vla` version (what produced a signed verify result)."""
    try:
        return version(DISTRIBUTION)
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown"


def _today(report: FileReport) -> tuple[int, dict[str, int]]:
    violations = {pid: t.violations for pid, t in report.tallies.items() if pid not in ON_DEMAND}
    if report.error is not None:
        return EXIT_MALFORMED, violations
    return (EXIT_VIOLATION if any(violations.values()) else 0), violations


def signed_result(report: FileReport, *, allow_violations: bool) -> VerifyResult:
    """The verify result a signature over this file records (the caller refuses malformed files)."""
    code, violations = _today(report)
    if code not in (0, EXIT_VIOLATION):
        raise ValueError(f"{report.path}: a malformed trace has no verify result to sign")
    return VerifyResult(exit_code=0 if code == 0 else 1, violations=violations, allow_violations=allow_violations,
                        verifier_version=verifier_version())  # fmt: skip


def _counts(violations: Mapping[str, int]) -> str:
    found = [f"{pid} {n}" for pid, n in sorted(violations.items()) if n]
    return ", ".join(found) if found else "no violations"


def disagreement(signed: VerifyResult, report: FileReport) -> str | None:
    """Why the signed verify result is not today's, or None when they agree (a property missing
    on one side counts as 0: a verifier that gained a property still agrees where it finds nothing)."""
    code, today = _today(report)
    pids = sorted(set(signed.violations) | set(today))
    differ = [pid for pid in pids if signed.violations.get(pid, 0) != today.get(pid, 0)]
    if code == signed.exit_code and not differ:
        return None
    return (f"the signed verify result (exit {signed.exit_code}, {_counts(signed.violations)}; town-vla "
            f"{signed.verifier_version}) is not today's (exit {code}, {_counts(today)})")  # fmt: skip


def check_signature(report: FileReport, trusted: TrustedKeys, digest: str | None, *, require: bool) -> None:
    """Add the A1 tally to `report`: one check, and a violation per reason the signature fails."""
    report.checked(A1)
    sig = signature_path(report.path)
    if not os.path.lexists(sig):
        if require:
            report.add(A1, None, f"{sig}: no signature file beside the trace (--require-signature)")
        return
    if digest is None:
        report.add(A1, None, f"{report.path}: cannot read the trace to hash it")
        return
    try:
        verified = verify_signature_file(sig, report.path, trusted, digest)
    except SignatureError as err:
        report.add(A1, None, str(err))
        return
    predicate = verified.statement.predicate
    report.signed_run = (predicate.run.run_id, predicate.run.shard, predicate.run_shards)
    reason = disagreement(predicate.verification, report)
    if reason is not None:
        report.add(A1, None, f"{sig}: {reason}")
    if predicate.run_shards is None:  # an older statement: verified as before, and said so
        report.add(A1, None, f"{sig}: signed before town recorded a run's shards: a missing shard of run "
                             f"{predicate.run.run_id} cannot be noticed (sign the run's traces again with town sign "
                             "--force)", warning=True)  # fmt: skip


def _digest(path: str) -> str | None:
    try:
        return sha256_file(path)
    except OSError:  # unreadable: the catalogue reports how
        return None


def check_signed(path: str, trusted: TrustedKeys, require: bool, check: Callable[[], FileReport]) -> FileReport:
    """`check()` (the catalogue on `path`), then A1; the file is hashed before and after `check`."""
    before = _digest(path)
    report = check()
    after = _digest(path)
    if before != after:
        report.checked(A1)
        report.add(A1, None, f"{path}: the file changed while it was being verified; verify it again")
        return report
    check_signature(report, trusted, before, require=require)
    return report


def check_run_shards(reports: Sequence[FileReport]) -> None:
    """A1 across files: every shard a verified signature names for its run (`Predicate.run_shards`) must be
    among the files checked, with a verified signature of its own. A missing one is a violation of the
    first file whose signature names it (so a signed run cannot lose a whole shard, trace and signature)."""
    present: dict[str, set[int]] = {}
    # run id -> shard -> the first file whose signature names it (and that file's own shard and list).
    wanted: dict[str, dict[int, tuple[FileReport, int, tuple[int, ...]]]] = {}
    for report in reports:
        if report.signed_run is None:
            continue
        run_id, shard, shards = report.signed_run
        present.setdefault(run_id, set()).add(shard)
        for k in shards or ():
            wanted.setdefault(run_id, {}).setdefault(k, (report, shard, shards or ()))
    for run_id, named in wanted.items():
        for k, (report, shard, shards) in sorted(named.items()):
            if k not in present[run_id]:
                listed = ", ".join(map(str, shards))
                report.add(A1, None, f"{signature_path(report.path)}: signs shard {shard} of run {run_id}, whose "
                                     f"shards are {listed}; shard {k} is not among the files checked (none with a "
                                     "verified signature of it): a shard of a signed run is missing")  # fmt: skip


__all__ = ["A1", "ON_DEMAND", "check_run_shards", "check_signature", "check_signed", "disagreement", "signed_result",
           "verifier_version"]  # fmt: skip
