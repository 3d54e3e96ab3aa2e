"""Signed traces: a DSSE envelope carrying an in-toto Statement over a trace file's exact bytes.

Hashes and CRCs inside a trace stop accidents, not a forger who recomputes them. A signature
binds a trace file's SHA-256 to a key the verifier trusts. The format (constants below):

- `TRACE.sig.json` beside `TRACE` holds a DSSE envelope (https://github.com/secure-systems-lab/dsse):
  `{"payloadType": PAYLOAD_TYPE, "payload": base64(statement), "signatures": [{"keyid", "sig"}]}`,
  each `sig` an Ed25519 signature over DSSE's pre-authentication encoding `pae(type, payload)`.
- The payload is an in-toto Statement v1 (canonical JSON): one subject, the trace's file name and
  the SHA-256 of its whole file; predicate type `PREDICATE_TYPE`, whose predicate names the run
  (the header's identity) and the verify result at signing time (exit code, violations per property).
- keyid: hex SHA-256 of the raw 32-byte public key. Keys are PEM: PKCS8 private keys (unencrypted),
  SubjectPublicKeyInfo public keys (`KEYFILE.pub`).

Checking a signature file (`verify_signature_file`) is a linear list of named steps, each raising
its own `SignatureError`: read the envelope, check its shape, find a trusted key's signature over
the PAE, only then parse the statement, and check that its subject is exactly this file. Comparing
the signed verify result with today's is the verifier's (`verifier.signatures`).
"""

from __future__ import annotations

import base64
import binascii
import errno
import hashlib
import json
import os
import stat
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Final, Literal

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from schema.errors import DataError, UsageError
from schema.hashing import canonical_json, sha256_file
from schema.jsonsafe import nesting_problem
from schema.outputs import OutputError
from schema.records import RunHeader, Sha256

PAYLOAD_TYPE = "application/vnd.in-toto+json"
STATEMENT_TYPE: Final = "https://in-toto.io/Statement/v1"
PREDICATE_TYPE: Final = "https://town-vla.dev/trace-verification/v1"
# `TRACE.sig.json` beside `TRACE`; `KEYFILE.pub` beside `KEYFILE`.
SIGNATURE_SUFFIX = ".sig.json"
PUBLIC_KEY_SUFFIX = ".pub"
# A signature file is a few hundred bytes; anything past this is not one.
MAX_ENVELOPE_BYTES = 1 << 20
# Key files are a few hundred bytes too.
MAX_KEY_BYTES = 1 << 16


# ---------------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------------


class KeyFileError(DataError):
    """A key file that is not an Ed25519 key of the kind expected (CLI exit code 2)."""

    def __init__(self, path: str, problem: str) -> None:
        self.path, self.problem = path, problem
        super().__init__(f"{path}: {problem}")


class KeyFileMissingError(UsageError):
    """A key file named on the command line does not exist (CLI exit code 3)."""

    def __init__(self, path: str) -> None:
        self.path = path
        super().__init__(f"{path}: no such key file")


class SignatureError(DataError):
    """A signature file that does not prove its trace was signed, as it is, by a trusted key."""

    def __init__(self, path: str, problem: str) -> None:
        self.path, self.problem = path, " ".join(problem.split())
        super().__init__(f"{path}: {self.problem}")


class SignatureFormatError(SignatureError):
    """The signature file is not a DSSE envelope carrying a town Statement."""


class UntrustedKeyError(SignatureError):
    """No signature in the envelope names a trusted key."""

    def __init__(self, path: str, keyids: list[str]) -> None:
        self.keyids = keyids
        named = ", ".join(k[:16] for k in keyids) or "none"
        super().__init__(path, f"signed by no trusted key (keyids {named}; pass its public key with --trusted-key)")


class BadSignatureError(SignatureError):
    """A trusted key's signature does not verify over the envelope's payload."""

    def __init__(self, path: str, keyid: str) -> None:
        self.keyid = keyid
        problem = f"the signature of trusted key {keyid[:16]} does not verify: payload or signature edited"
        super().__init__(path, problem)


class SubjectMismatchError(SignatureError):
    """The signed statement names other bytes (another digest) or another file name."""


# ---------------------------------------------------------------------------------------------
# The statement
# ---------------------------------------------------------------------------------------------


class _Strict(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class Digest(_Strict):
    """A subject's digests; town signs and checks SHA-256."""

    sha256: Sha256


class Subject(_Strict):
    """What is signed: one trace file, by name and by the SHA-256 of its whole file."""

    name: str
    digest: Digest


class RunIdentity(_Strict):
    """The run header's identity, so that a reader of the signature knows what was signed."""

    run_id: str
    shard: int
    schema_version: str
    software_version: str
    method: str
    profile: str
    renderer: str
    policy_id: str | None
    policy_sha256: str | None
    memory_sha256: str | None
    encoder_id: str | None
    encoder_sha256: str | None
    manifest_sha256: str | None

    @classmethod
    def of(cls, header: RunHeader) -> RunIdentity:
        """The identity fields of a run header."""
        policy, memory, encoder = header.policy, header.memory, header.encoder
        return cls(run_id=header.run_id, shard=header.shard, schema_version=header.schema_version,
                   software_version=header.software_version, method=header.method, profile=header.profile,
                   renderer=header.renderer, policy_id=policy.policy_id if policy else None,
                   policy_sha256=policy.parameter_sha256 if policy else None,
                   memory_sha256=memory.sha256 if memory else None,
                   encoder_id=encoder.encoder_id if encoder else None,
                   encoder_sha256=encoder.weights_sha256 if encoder else None,
                   manifest_sha256=header.admission.manifest_sha256)  # fmt: skip


class VerifyResult(_Strict):
    """What `town verify` said about the file when it was signed (properties checked on demand aside)."""

    # 0: every property holds; 1: a property is violated (signed only with --allow-violations).
    exit_code: Literal[0, 1]
    # Violations per property id, every property checked (zeros included).
    violations: dict[str, int]
    # True when the signer signed a trace with violations on purpose (`town sign --allow-violations`).
    allow_violations: bool
    # The `town-vla` version whose verifier produced the result.
    verifier_version: str


class Predicate(_Strict):
    """The predicate of `PREDICATE_TYPE`."""

    run: RunIdentity
    verification: VerifyResult
    # Every shard index of the run (`run.run_id`) signed with this one, ascending, `run.shard` among them;
    # their number is the run's shard count. With trusted keys the verifier wants each of them among the
    # files it checks (A1). None in a statement signed before town recorded it (verified as before, noted).
    run_shards: tuple[int, ...] | None = None

    @model_validator(mode="after")
    def _shards_name_this_one(self) -> Predicate:
        shards = self.run_shards
        if shards is None:
            return self
        if not shards or any(k < 0 for k in shards) or list(shards) != sorted(set(shards)):
            raise ValueError(f"run_shards {list(shards)}: expected distinct shard indices (>= 0), ascending")
        if self.run.shard not in shards:
            raise ValueError(f"run_shards {list(shards)} leave out this trace's own shard {self.run.shard}")
        return self


class Statement(_Strict):
    """An in-toto Statement v1 over one trace file."""

    statement_type: Literal["https://in-toto.io/Statement/v1"] = Field(STATEMENT_TYPE, alias="_type")
    subject: tuple[Subject]
    predicate_type: Literal["https://town-vla.dev/trace-verification/v1"] = Field(PREDICATE_TYPE,
                                                                                 alias="predicateType")  # fmt: skip
    predicate: Predicate

    def payload(self) -> bytes:
        """The canonical JSON bytes that are signed."""
        return canonical_json(self.model_dump(mode="json", by_alias=True))


def statement_for(trace: str | os.PathLike[str], digest: str, header: RunHeader, result: VerifyResult,
                  run_shards: Iterable[int] | None = None) -> Statement:  # fmt: skip
    """The statement over the trace file `trace` whose whole-file SHA-256 is `digest`; `run_shards`: every
    shard of its run signed with it (None: not recorded, as in statements signed before the field)."""
    subject = Subject(name=Path(trace).name, digest=Digest(sha256=digest))
    shards = None if run_shards is None else tuple(sorted(set(run_shards)))
    predicate = Predicate(run=RunIdentity.of(header), verification=result, run_shards=shards)
    return Statement(subject=(subject,), predicate=predicate)


def signature_path(trace: str | os.PathLike[str]) -> Path:
    """Where the signature of `trace` lives: `TRACE.sig.json` beside it."""
    return Path(os.fspath(trace) + SIGNATURE_SUFFIX)


def drop_signature(trace: str | os.PathLike[str]) -> None:
    """Remove the signature file of `trace`, if there is one: called by every writer that replaces a trace,
    just before the new bytes are renamed over the old ones (a signature must never sit beside bytes it
    does not sign). A folder at that name is left for the verifier to report; one that cannot be removed
    is an `OutputError`, raised before the trace is replaced."""
    sig = signature_path(trace)
    if not os.path.lexists(sig) or sig.is_dir():
        return
    try:
        sig.unlink()
    except FileNotFoundError:
        return
    except OSError as err:
        problem = f"cannot remove the signature of the trace being replaced: {err.strerror or err}"
        raise OutputError(sig, problem) from err


# ---------------------------------------------------------------------------------------------
# Keys
# ---------------------------------------------------------------------------------------------


def public_key_path(key: str | os.PathLike[str]) -> Path:
    """Where `town keygen` puts the public key of the private key file `key`: `KEYFILE.pub`."""
    return Path(os.fspath(key) + PUBLIC_KEY_SUFFIX)


def raw_public(public: Ed25519PublicKey) -> bytes:
    """The 32 raw bytes of a public key."""
    return public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def keyid_of(public: Ed25519PublicKey) -> str:
    """keyid: the hex SHA-256 of the raw public key bytes."""
    return hashlib.sha256(raw_public(public)).hexdigest()


def private_pem(key: Ed25519PrivateKey) -> bytes:
    """A private key as unencrypted PKCS8 PEM."""
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())  # fmt: skip


def public_pem(public: Ed25519PublicKey) -> bytes:
    """A public key as SubjectPublicKeyInfo PEM."""
    return public.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)


def open_regular(path: str | os.PathLike[str]) -> BinaryIO:
    """`path` opened for reading, refused before any read unless it is a regular file: a FIFO (whose open and
    read would block until a writer comes), a socket or a device is an OSError naming what it is."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        if stat.S_ISDIR(mode):
            raise IsADirectoryError(errno.EISDIR, "is a folder", os.fspath(path))
        raise OSError(errno.EINVAL, "not a regular file (a FIFO, socket or device)", os.fspath(path))
    return os.fdopen(fd, "rb")


def _read_key(path: str) -> bytes:
    try:
        with open_regular(path) as handle:
            data = handle.read(MAX_KEY_BYTES + 1)
    except FileNotFoundError:
        raise KeyFileMissingError(path) from None
    except IsADirectoryError:
        raise KeyFileError(path, "is a folder, expected a PEM key file") from None
    except OSError as err:
        raise KeyFileError(path, f"cannot read: {err.strerror or err}") from err
    if len(data) > MAX_KEY_BYTES:
        raise KeyFileError(path, f"is over {MAX_KEY_BYTES} bytes; not a PEM key file")
    return data


@dataclass(frozen=True)
class SigningKey:
    """A loaded private key and where it came from."""

    # The key file, for messages.
    path: str
    # The Ed25519 private key.
    key: Ed25519PrivateKey

    @property
    def keyid(self) -> str:
        """keyid of its public key."""
        return keyid_of(self.key.public_key())


def load_signing_key(path: str | os.PathLike[str]) -> SigningKey:
    """The Ed25519 private key in PEM file `path` (KeyFileMissingError, KeyFileError)."""
    name = os.fspath(path)
    data = _read_key(name)
    if b"PUBLIC KEY-----" in data and b"PRIVATE KEY-----" not in data:
        raise KeyFileError(name, "is a public key; signing needs the private key file (without .pub)")
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except TypeError:
        raise KeyFileError(name, "is an encrypted private key; town reads unencrypted PKCS8 PEM keys") from None
    except ValueError as err:
        raise KeyFileError(name, f"not a PEM private key: {_first_line(err)}") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise KeyFileError(name, f"is a {type(key).__name__.removeprefix('_')}, expected an Ed25519 private key")
    return SigningKey(name, key)


def load_public_key(path: str | os.PathLike[str]) -> Ed25519PublicKey:
    """The Ed25519 public key in PEM file `path` (KeyFileMissingError, KeyFileError)."""
    name = os.fspath(path)
    data = _read_key(name)
    if b"PRIVATE KEY-----" in data:
        raise KeyFileError(name, "is a private key; trust its public key instead (KEYFILE.pub)")
    try:
        key = serialization.load_pem_public_key(data)
    except ValueError as err:
        raise KeyFileError(name, f"not a PEM public key: {_first_line(err)}") from None
    if not isinstance(key, Ed25519PublicKey):
        raise KeyFileError(name, f"is a {type(key).__name__.removeprefix('_')}, expected an Ed25519 public key")
    return key


@dataclass(frozen=True)
class TrustedKeys:
    """The public keys a verifier trusts, by keyid, as raw bytes (so that the set pickles to workers)."""

    # keyid -> the 32 raw public key bytes.
    keys: Mapping[str, bytes]

    def public(self, keyid: str) -> Ed25519PublicKey | None:
        """The trusted key with this keyid, or None."""
        raw = self.keys.get(keyid)
        return None if raw is None else Ed25519PublicKey.from_public_bytes(raw)


def load_trusted_keys(paths: Iterable[str | os.PathLike[str]]) -> TrustedKeys:
    """Every public key file in `paths`, as a `TrustedKeys`."""
    keys = {}
    for path in paths:
        public = load_public_key(path)
        keys[keyid_of(public)] = raw_public(public)
    return TrustedKeys(keys)


def _first_line(err: Exception) -> str:
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__


# ---------------------------------------------------------------------------------------------
# The envelope: signing
# ---------------------------------------------------------------------------------------------


def pae(payload_type: str, payload: bytes) -> bytes:
    """DSSE v1 pre-authentication encoding: "DSSEv1" SP LEN(type) SP type SP LEN(body) SP body."""
    kind = payload_type.encode("utf-8")
    return b"DSSEv1 %d %b %d %b" % (len(kind), kind, len(payload), payload)


def sign_statement(statement: Statement, key: SigningKey) -> dict[str, Any]:
    """The DSSE envelope of `statement`, signed by `key`."""
    payload = statement.payload()
    sig = key.key.sign(pae(PAYLOAD_TYPE, payload))
    return {"payloadType": PAYLOAD_TYPE, "payload": base64.b64encode(payload).decode("ascii"),
            "signatures": [{"keyid": key.keyid, "sig": base64.b64encode(sig).decode("ascii")}]}  # fmt: skip


def envelope_text(envelope: Mapping[str, Any]) -> str:
    """The signature file's text."""
    return json.dumps(envelope, indent=1, sort_keys=True) + "\n"


# ---------------------------------------------------------------------------------------------
# The envelope: verifying, step by step
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Envelope:
    """A DSSE envelope, decoded but not yet trusted."""

    payload_type: str
    payload: bytes
    # (keyid, signature bytes), in file order.
    signatures: tuple[tuple[str, bytes], ...]


@dataclass(frozen=True)
class VerifiedSignature:
    """A signature file that proves who signed which bytes, and what the signer's verifier said."""

    # The trusted key whose signature verified.
    keyid: str
    statement: Statement


def read_envelope(sig: str) -> Any:
    """Step 1: the signature file as JSON (SignatureFormatError: unreadable, too large, not JSON)."""
    try:
        with open_regular(sig) as handle:
            data = handle.read(MAX_ENVELOPE_BYTES + 1)
    except OSError as err:
        raise SignatureFormatError(sig, f"cannot read: {err.strerror or err}") from err
    if len(data) > MAX_ENVELOPE_BYTES:
        raise SignatureFormatError(sig, f"is over {MAX_ENVELOPE_BYTES} bytes; not a signature file")
    problem = nesting_problem(data)
    if problem is not None:
        raise SignatureFormatError(sig, problem)
    try:
        return json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise SignatureFormatError(sig, f"not JSON: {err}") from None


def _b64(sig: str, field: str, value: object) -> bytes:
    if not isinstance(value, str):
        raise SignatureFormatError(sig, f"field '{field}': expected a base64 string, found {type(value).__name__}")
    try:
        return base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError) as err:
        raise SignatureFormatError(sig, f"field '{field}': not base64: {err}") from None


def parse_envelope(sig: str, data: Any) -> Envelope:
    """Step 2: the DSSE envelope's shape: exactly its three fields, our payload type, base64 everywhere."""
    if not isinstance(data, dict):
        raise SignatureFormatError(sig, f"expected a DSSE envelope (a JSON object), found {type(data).__name__}")
    fields = {"payloadType", "payload", "signatures"}
    if set(data) != fields:
        missing, extra = sorted(fields - set(data)), sorted(set(data) - fields)
        raise SignatureFormatError(sig, f"expected the DSSE fields payloadType, payload, signatures "
                                        f"(missing {missing or 'none'}, unknown {extra or 'none'})")  # fmt: skip
    if data["payloadType"] != PAYLOAD_TYPE:
        found = data["payloadType"]
        raise SignatureFormatError(sig, f"field 'payloadType': expected {PAYLOAD_TYPE!r}, found {found!r}")
    payload = _b64(sig, "payload", data["payload"])
    entries = data["signatures"]
    if not isinstance(entries, list) or not entries:
        raise SignatureFormatError(sig, "field 'signatures': expected a non-empty list")
    signatures = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict) or not isinstance(entry.get("keyid"), str) or "sig" not in entry:
            raise SignatureFormatError(sig, f"field 'signatures[{i}]': expected an object with 'keyid' and 'sig'")
        signatures.append((entry["keyid"], _b64(sig, f"signatures[{i}].sig", entry["sig"])))
    return Envelope(data["payloadType"], payload, tuple(signatures))


def check_signatures(sig: str, envelope: Envelope, trusted: TrustedKeys) -> str:
    """Step 3: a trusted key's Ed25519 signature over the PAE; returns its keyid.

    UntrustedKeyError when no signature names a trusted key; BadSignatureError when one does but
    none of them verifies.
    """
    message = pae(envelope.payload_type, envelope.payload)
    failed = None
    for keyid, signature in envelope.signatures:
        public = trusted.public(keyid)
        if public is None:
            continue
        try:
            public.verify(signature, message)
        except InvalidSignature:
            failed = keyid
            continue
        return keyid
    if failed is not None:
        raise BadSignatureError(sig, failed)
    raise UntrustedKeyError(sig, [keyid for keyid, _ in envelope.signatures])


def parse_statement(sig: str, payload: bytes) -> Statement:
    """Step 4 (only on an authenticated payload): the in-toto Statement with the town predicate."""
    problem = nesting_problem(payload)
    if problem is not None:
        raise SignatureFormatError(sig, f"payload: {problem}")
    try:
        return Statement.model_validate_json(payload, strict=True)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "<statement>"
        raise SignatureFormatError(sig, f"payload: field '{where}': {first['msg']}") from None


def check_subject(sig: str, statement: Statement, trace: str, digest: str) -> None:
    """Step 5: the statement's subject is this file (its name) and exactly its bytes (its SHA-256)."""
    subject = statement.subject[0]
    name = Path(trace).name
    if subject.name != name:
        raise SubjectMismatchError(sig, f"signs the trace {subject.name!r}, not {name!r}")
    if subject.digest.sha256 != digest:
        signed = subject.digest.sha256
        raise SubjectMismatchError(sig, f"signs bytes with SHA-256 {signed[:16]}..., the trace's bytes hash to "
                                        f"{digest[:16]}...: the trace was changed after signing")  # fmt: skip


def verify_signature_file(sig: str | os.PathLike[str], trace: str | os.PathLike[str], trusted: TrustedKeys,
                          digest: str | None = None) -> VerifiedSignature:  # fmt: skip
    """Check that `sig` proves `trace`'s exact bytes (whole-file SHA-256 `digest`, computed when
    None) were signed by a trusted key; raises the `SignatureError` of the first step that fails."""
    where, name = os.fspath(sig), os.fspath(trace)
    envelope = parse_envelope(where, read_envelope(where))
    keyid = check_signatures(where, envelope, trusted)
    statement = parse_statement(where, envelope.payload)
    check_subject(where, statement, name, sha256_file(name) if digest is None else digest)
    return VerifiedSignature(keyid, statement)


__all__ = [
    "MAX_ENVELOPE_BYTES",
    "PAYLOAD_TYPE",
    "PREDICATE_TYPE",
    "SIGNATURE_SUFFIX",
    "STATEMENT_TYPE",
    "BadSignatureError",
    "Envelope",
    "KeyFileError",
    "KeyFileMissingError",
    "Predicate",
    "RunIdentity",
    "SignatureError",
    "SignatureFormatError",
    "SigningKey",
    "Statement",
    "SubjectMismatchError",
    "TrustedKeys",
    "UntrustedKeyError",
    "VerifiedSignature",
    "VerifyResult",
    "check_signatures",
    "check_subject",
    "drop_signature",
    "envelope_text",
    "keyid_of",
    "load_public_key",
    "load_signing_key",
    "load_trusted_keys",
    "pae",
    "parse_envelope",
    "parse_statement",
    "private_pem",
    "public_key_path",
    "public_pem",
    "read_envelope",
    "sign_statement",
    "signature_path",
    "statement_for",
    "verify_signature_file",
    "open_regular",
]
