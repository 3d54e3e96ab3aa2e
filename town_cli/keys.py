"""`town keygen` and `town sign`: Ed25519 keys, and DSSE signatures over verified traces.

`town keygen --out KEYFILE` writes a private key (PKCS8 PEM, mode 0600 from its creation on) and
its public key beside it (`KEYFILE.pub`). `town sign TRACE... --key KEYFILE` verifies each trace
(`verifier.scan.check_file`) and writes `TRACE.sig.json` beside it (`schema.signing`), refusing a
malformed trace always and a trace with violations unless `--allow-violations`. `sign_traces` is
also what `town route --sign` and `town eval --sign` call. Signatures are checked by
`town verify --trusted-key KEYFILE.pub` (property A1).
"""

from __future__ import annotations

import argparse
import os
import secrets
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from schema.cli_support import EXIT_OK
from schema.errors import DataError
from schema.outputs import PARTIAL_SUFFIX, OutputError, check_file_output, distinct_outputs, publish, write_text

if TYPE_CHECKING:
    from schema.records import RunHeader
    from schema.signing import SigningKey, Statement, VerifyResult


class UnsignableTraceError(DataError):
    """A trace `town sign` refuses: malformed, with violations (without --allow-violations), or changed
    while it was being verified."""

    def __init__(self, path: str, problem: str) -> None:
        self.path, self.problem = path, " ".join(problem.split())
        super().__init__(f"{path}: {self.problem}; not signed")


# ---------------------------------------------------------------------------------------------
# town keygen
# ---------------------------------------------------------------------------------------------


def add_keygen_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `town keygen`."""
    p.add_argument("--out", required=True, metavar="KEYFILE",
                   help="private key file to write (mode 0600); the public key goes to KEYFILE.pub")  # fmt: skip
    p.add_argument("--force", action="store_true", help="replace KEYFILE and KEYFILE.pub if they exist")


def _write_private(dest: Path, pem: bytes, *, force: bool) -> None:
    # Created 0600 by the open itself (O_EXCL, a fresh random name), never through a wider mode,
    # then moved into place: without `force` exclusively, with it over the old key.
    tmp = dest.with_name(f".{dest.name}.{secrets.token_hex(8)}{PARTIAL_SUFFIX}")
    try:
        fd = os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
    except OSError as err:
        raise OutputError(dest, f"cannot write: {err.strerror or err}") from err
    try:
        with os.fdopen(fd, "wb") as handle:
            os.fchmod(handle.fileno(), 0o600)  # the umask can only narrow 0600; make it exactly owner read/write
            handle.write(pem)
        publish(tmp, dest, force=force)
    finally:
        tmp.unlink(missing_ok=True)


def run_keygen(args: argparse.Namespace) -> int:
    """Write a new Ed25519 key pair; prints both paths and the keyid."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from schema.signing import keyid_of, private_pem, public_key_path, public_pem

    private, public = Path(args.out), public_key_path(args.out)
    for dest in (private, public):
        check_file_output(dest, force=args.force)
    distinct_outputs(private, public)
    key = Ed25519PrivateKey.generate()
    _write_private(private, private_pem(key), force=args.force)
    write_text(public, public_pem(key.public_key()).decode("ascii"), force=args.force, inputs=(private,))
    print(f"private key -> {private} (mode 0600; keep it secret)")
    print(f"public key  -> {public} (pass it to town verify --trusted-key)")
    print(f"keyid {keyid_of(key.public_key())}")
    return EXIT_OK


# ---------------------------------------------------------------------------------------------
# Signing verified traces
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SignedTrace:
    """One trace `sign_traces` signed."""

    # The trace file.
    trace: Path
    # Its signature file, `TRACE.sig.json`.
    signature: Path
    # The key that signed it.
    keyid: str
    # The verify result the signature records: exit code 0 or 1.
    exit_code: int


def add_sign_option(p: argparse.ArgumentParser) -> None:
    """`--sign KEYFILE`, for commands that write traces (`town route`, `town eval`)."""
    p.add_argument("--sign", metavar="KEYFILE", default=None,
                   help="after writing, verify and sign each trace with this private key (TRACE.sig.json)")  # fmt: skip


@dataclass(frozen=True)
class _Checked:
    """A trace verified for signing: its bytes' SHA-256, its run header, the verify result to sign."""

    trace: Path
    digest: str
    header: RunHeader
    result: VerifyResult

    def statement(self, run_shards: Iterable[int]) -> Statement:
        """The statement over the trace, naming every shard of its run signed with it."""
        from schema.signing import statement_for

        return statement_for(self.trace, self.digest, self.header, self.result, run_shards)


def _checked(trace: Path, *, allow_violations: bool) -> _Checked:
    """`trace` verified, with its run header (UnsignableTraceError)."""
    from schema.hashing import sha256_file
    from schema.io import iter_trace
    from schema.records import RunHeader
    from verifier.scan import check_file
    from verifier.signatures import signed_result

    name = str(trace)
    digest = sha256_file(trace)
    report = check_file(trace)
    if report.error is not None:
        raise UnsignableTraceError(name, f"malformed: {report.error.removeprefix(f'{name}: ')}")
    violations = sum(t.violations for t in report.tallies.values())
    if violations and not allow_violations:
        first = next(f"{pid} {t.offenders[0].route_id or '-'}: {t.offenders[0].reason}"
                     for pid, t in report.tallies.items() if t.violations and t.offenders)  # fmt: skip
        raise UnsignableTraceError(name, f"{violations} violation(s), first {first}; --allow-violations signs it "
                                         "anyway, and the signature says so")  # fmt: skip
    # check_file found a readable header at record 0; read it without the reader's stricter checks.
    first_raw = next(iter(iter_trace(trace, validate=False)))
    header = RunHeader.model_validate_json(first_raw.payload, strict=True)
    if sha256_file(trace) != digest:
        raise UnsignableTraceError(name, "the file changed while it was being verified")
    return _Checked(trace, digest, header, signed_result(report, allow_violations=allow_violations))


def run_shards(checked: Sequence[_Checked]) -> dict[str, list[int]]:
    """Per run id, the shards of that run among the traces signed together (what each statement names)."""
    shards: dict[str, set[int]] = {}
    for c in checked:
        shards.setdefault(c.header.run_id, set()).add(c.header.shard)
    return {run_id: sorted(found) for run_id, found in shards.items()}


def check_signature_outputs(traces: Sequence[Path], key: SigningKey, *, force: bool) -> list[Path]:
    """The signature files of `traces`, checked as outputs (before a long run, and again before signing)."""
    from schema.signing import signature_path

    sigs = [signature_path(t) for t in traces]
    for sig in sigs:
        check_file_output(sig, force=force, inputs=(*traces, key.path))
    distinct_outputs(*sigs)
    return sigs


def sign_traces(traces: Sequence[Path], key: SigningKey, *, force: bool,
                allow_violations: bool = False) -> list[SignedTrace]:  # fmt: skip
    """Verify every trace, then write `TRACE.sig.json` beside each (atomically, `schema.outputs`).

    Each statement names the shards of its run among `traces` (`Predicate.run_shards`): sign every
    shard of a run together (`town eval --sign` does), and `town verify --trusted-key` then wants
    each of them among the files it checks. Nothing is written unless every trace can be signed: a
    malformed trace, one with violations (without `allow_violations`) or one that changes while it
    is verified raises UnsignableTraceError (exit 2) first.
    """
    from schema.signing import envelope_text, sign_statement

    sigs = check_signature_outputs(traces, key, force=force)
    checked = [_checked(t, allow_violations=allow_violations) for t in traces]
    shards = run_shards(checked)
    statements = [c.statement(shards[c.header.run_id]) for c in checked]
    signed = []
    for trace, sig, statement in zip(traces, sigs, statements, strict=True):
        write_text(sig, envelope_text(sign_statement(statement, key)), force=force, inputs=(*traces, key.path))
        signed.append(SignedTrace(trace, sig, key.keyid, statement.predicate.verification.exit_code))
    return signed


def print_signed(signed: Sequence[SignedTrace]) -> None:
    """One line per signature written."""
    for s in signed:
        note = "" if s.exit_code == 0 else " (signed with violations: --allow-violations)"
        print(f"signed {s.trace} -> {s.signature} (keyid {s.keyid[:16]}){note}")


# ---------------------------------------------------------------------------------------------
# town sign
# ---------------------------------------------------------------------------------------------


def add_sign_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `town sign`."""
    p.add_argument("traces", nargs="+", metavar="TRACE", help="trace files, or folders searched recursively for *.mcap")
    p.add_argument("--key", required=True, metavar="KEYFILE", help="the private key (PEM) to sign with")
    p.add_argument("--force", action="store_true", help="replace TRACE.sig.json files that exist")
    p.add_argument("--allow-violations", action="store_true",
                   help="sign traces with violations too (the signature says so); never malformed ones")  # fmt: skip


def run_sign(args: argparse.Namespace) -> int:
    """Verify and sign every trace named; prints one line per signature."""
    from schema.paths import trace_files
    from schema.signing import load_signing_key

    key = load_signing_key(args.key)  # a missing or wrong key before any trace is read
    traces = trace_files(args.traces)
    print_signed(sign_traces(traces, key, force=args.force, allow_violations=args.allow_violations))
    return EXIT_OK
