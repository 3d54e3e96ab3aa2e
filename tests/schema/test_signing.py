"""The signature format (`schema.signing`): DSSE's PAE, keys, the envelope, and each verification step.

The "trace" here is any file: the envelope binds bytes, and `schema.signing` never reads a trace.
Real keys are generated per test; named tables of malformed envelopes each expect one error class.
"""

from __future__ import annotations

import base64
import hashlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.hazmat.primitives.asymmetric.rsa import generate_private_key

from schema.errors import DataError, UsageError
from schema.hashing import sha256_file
from schema.signing import (
    MAX_ENVELOPE_BYTES,
    PAYLOAD_TYPE,
    PREDICATE_TYPE,
    STATEMENT_TYPE,
    BadSignatureError,
    KeyFileError,
    KeyFileMissingError,
    SignatureError,
    SignatureFormatError,
    SigningKey,
    SubjectMismatchError,
    TrustedKeys,
    UntrustedKeyError,
    VerifyResult,
    envelope_text,
    keyid_of,
    load_public_key,
    load_signing_key,
    load_trusted_keys,
    pae,
    private_pem,
    public_pem,
    sign_statement,
    signature_path,
    statement_for,
    verify_signature_file,
)
from tests.schema.test_records import make_header

Json = dict[str, Any]
RESULT = VerifyResult(exit_code=0, violations={"S1": 0, "I1": 0}, allow_violations=False, verifier_version="0.1.0")


def _key(path: Path) -> SigningKey:
    key = Ed25519PrivateKey.generate()
    path.write_bytes(private_pem(key))
    Path(f"{path}.pub").write_bytes(public_pem(key.public_key()))
    return SigningKey(str(path), key)


def _trusted(key: SigningKey) -> TrustedKeys:
    return load_trusted_keys([f"{key.path}.pub"])


def _signed(tmp_path: Path, key: SigningKey, name: str = "run.mcap", data: bytes = b"trace bytes\n") -> Path:
    """A file and its signature file; returns the file."""
    trace = tmp_path / name
    trace.write_bytes(data)
    statement = statement_for(trace, sha256_file(trace), make_header(), RESULT)
    signature_path(trace).write_text(envelope_text(sign_statement(statement, key)), encoding="utf-8")
    return trace


@pytest.fixture
def key(tmp_path: Path) -> SigningKey:
    return _key(tmp_path / "key")


def _envelope(trace: Path) -> Json:
    envelope: Json = json.loads(signature_path(trace).read_text(encoding="utf-8"))
    return envelope


def _rewrite(trace: Path, change: Callable[[Json], object]) -> None:
    envelope = _envelope(trace)
    change(envelope)
    signature_path(trace).write_text(json.dumps(envelope), encoding="utf-8")


# ---------------------------------------------------------------------------------------------
# The format
# ---------------------------------------------------------------------------------------------


def test_pae_is_dssev1() -> None:
    # The example of the DSSE specification (protocol.md).
    assert (
        pae("http://example.com/HelloWorld", b"hello world")
        == b"DSSEv1 29 http://example.com/HelloWorld 11 hello world"
    )
    assert pae("t\u00e9", b"") == "DSSEv1 3 t\u00e9 0 ".encode()


def test_keyid_is_the_sha256_of_the_raw_public_key(key: SigningKey) -> None:
    raw = key.key.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    assert len(raw) == 32
    assert key.keyid == keyid_of(key.key.public_key()) == hashlib.sha256(raw).hexdigest()


def test_envelope_carries_an_in_toto_statement_over_the_whole_file(tmp_path: Path, key: SigningKey) -> None:
    trace = _signed(tmp_path, key)
    envelope = _envelope(trace)
    assert set(envelope) == {"payloadType", "payload", "signatures"}
    assert envelope["payloadType"] == PAYLOAD_TYPE == "application/vnd.in-toto+json"
    assert [s["keyid"] for s in envelope["signatures"]] == [key.keyid]
    payload = base64.b64decode(envelope["payload"], validate=True)
    sig = base64.b64decode(envelope["signatures"][0]["sig"], validate=True)
    key.key.public_key().verify(sig, pae(PAYLOAD_TYPE, payload))  # raises if not over the PAE
    statement = json.loads(payload)
    assert statement["_type"] == STATEMENT_TYPE == "https://in-toto.io/Statement/v1"
    assert statement["predicateType"] == PREDICATE_TYPE
    assert statement["subject"] == [
        {"name": "run.mcap", "digest": {"sha256": hashlib.sha256(b"trace bytes\n").hexdigest()}}
    ]
    header = make_header()
    run = statement["predicate"]["run"]
    assert (run["run_id"], run["method"], run["profile"], run["renderer"]) == (header.run_id, "town", "paper",
                                                                              "openvla-oft")  # fmt: skip
    assert header.memory is not None and header.policy is not None and header.encoder is not None
    assert run["memory_sha256"] == header.memory.sha256
    assert run["encoder_sha256"] == header.encoder.weights_sha256
    assert (run["policy_id"], run["policy_sha256"]) == (header.policy.policy_id, header.policy.parameter_sha256)
    assert statement["predicate"]["verification"] == RESULT.model_dump(mode="json")


def test_round_trip(tmp_path: Path, key: SigningKey) -> None:
    trace = _signed(tmp_path, key)
    verified = verify_signature_file(signature_path(trace), trace, _trusted(key))
    assert verified.keyid == key.keyid
    assert verified.statement.predicate.verification == RESULT


def test_one_trusted_signature_among_others_is_enough(tmp_path: Path, key: SigningKey) -> None:
    other = _key(tmp_path / "other")
    trace = _signed(tmp_path, key)
    stranger = json.loads(envelope_text(sign_statement(statement_for(trace, sha256_file(trace), make_header(),
                                                                     RESULT), other)))  # fmt: skip
    _rewrite(trace, lambda e: e["signatures"].insert(0, stranger["signatures"][0]))
    assert verify_signature_file(signature_path(trace), trace, _trusted(key)).keyid == key.keyid


# ---------------------------------------------------------------------------------------------
# Each step's error
# ---------------------------------------------------------------------------------------------


def _b64json(value: object) -> str:
    return base64.b64encode(json.dumps(value).encode()).decode()


def _edit_payload(e: Json) -> None:
    statement = json.loads(base64.b64decode(e["payload"]))
    statement["predicate"]["verification"]["exit_code"] = 1
    e["payload"] = _b64json(statement)


def _folder_instead(path: Path) -> None:
    path.unlink()
    path.mkdir()


MALFORMED: list[tuple[str, Callable[[Path], object]]] = [
    ("not-json", lambda p: p.write_text('{"payloadType": ', encoding="utf-8")),
    ("not-utf8", lambda p: p.write_bytes(b"\xff\xfe{}")),
    ("empty-file", lambda p: p.write_bytes(b"")),
    ("a-json-array", lambda p: p.write_text("[]", encoding="utf-8")),
    ("too-deep", lambda p: p.write_text("[" * 500 + "]" * 500, encoding="utf-8")),
    ("too-large", lambda p: p.write_bytes(b" " * (MAX_ENVELOPE_BYTES + 1))),
    ("a-folder", _folder_instead),
]
SHAPE: list[tuple[str, Callable[[Json], object]]] = [
    ("missing-payload", lambda e: e.pop("payload")),
    ("unknown-field", lambda e: e.update(extra=1)),
    ("other-payload-type", lambda e: e.update(payloadType="application/json")),
    ("payload-not-base64", lambda e: e.update(payload="not base64!")),
    ("payload-not-a-string", lambda e: e.update(payload=7)),
    ("no-signatures", lambda e: e.update(signatures=[])),
    ("signatures-not-a-list", lambda e: e.update(signatures={"keyid": "x"})),
    ("signature-without-keyid", lambda e: e["signatures"][0].pop("keyid")),
    ("sig-not-base64", lambda e: e["signatures"][0].update(sig="%%%")),
]


def _assert_one_line(err: SignatureError, sig: Path) -> None:
    assert "\n" not in str(err) and str(err).startswith(f"{sig}: "), str(err)
    assert isinstance(err, DataError)


@pytest.mark.parametrize("damage", [d for _, d in MALFORMED], ids=[n for n, _ in MALFORMED])
def test_unreadable_signature_files(tmp_path: Path, key: SigningKey, damage: Callable[[Path], object]) -> None:
    trace = _signed(tmp_path, key)
    damage(signature_path(trace))
    with pytest.raises(SignatureFormatError) as caught:
        verify_signature_file(signature_path(trace), trace, _trusted(key))
    _assert_one_line(caught.value, signature_path(trace))


@pytest.mark.parametrize("change", [c for _, c in SHAPE], ids=[n for n, _ in SHAPE])
def test_envelopes_of_the_wrong_shape(tmp_path: Path, key: SigningKey, change: Callable[[Json], object]) -> None:
    trace = _signed(tmp_path, key)
    _rewrite(trace, change)
    with pytest.raises(SignatureFormatError) as caught:
        verify_signature_file(signature_path(trace), trace, _trusted(key))
    _assert_one_line(caught.value, signature_path(trace))


def test_payload_edited_after_signing(tmp_path: Path, key: SigningKey) -> None:
    trace = _signed(tmp_path, key)
    _rewrite(trace, _edit_payload)
    with pytest.raises(BadSignatureError) as caught:
        verify_signature_file(signature_path(trace), trace, _trusted(key))
    assert caught.value.keyid == key.keyid
    _assert_one_line(caught.value, signature_path(trace))


def test_signed_by_another_key(tmp_path: Path, key: SigningKey) -> None:
    trace = _signed(tmp_path, _key(tmp_path / "other"))
    with pytest.raises(UntrustedKeyError) as caught:
        verify_signature_file(signature_path(trace), trace, _trusted(key))
    assert caught.value.keyids == [load_signing_key(tmp_path / "other").keyid]
    _assert_one_line(caught.value, signature_path(trace))


def test_a_trusted_key_signing_something_that_is_not_a_statement(tmp_path: Path, key: SigningKey) -> None:
    trace = _signed(tmp_path, key)
    payload = json.dumps({"_type": STATEMENT_TYPE, "subject": []}).encode()
    sig = base64.b64encode(key.key.sign(pae(PAYLOAD_TYPE, payload))).decode()
    _rewrite(trace, lambda e: e.update(payload=base64.b64encode(payload).decode(),
                                       signatures=[{"keyid": key.keyid, "sig": sig}]))  # fmt: skip
    with pytest.raises(SignatureFormatError, match="payload: field") as caught:
        verify_signature_file(signature_path(trace), trace, _trusted(key))
    _assert_one_line(caught.value, signature_path(trace))


def test_other_bytes_and_other_names(tmp_path: Path, key: SigningKey) -> None:
    trace = _signed(tmp_path, key)
    trace.write_bytes(b"trace bytes!\n")
    with pytest.raises(SubjectMismatchError, match="changed after signing"):
        verify_signature_file(signature_path(trace), trace, _trusted(key))
    twin = tmp_path / "twin.mcap"
    twin.write_bytes(b"trace bytes\n")  # the same bytes under another name
    _signed(tmp_path, key)
    signature_path(twin).write_bytes(signature_path(trace).read_bytes())
    with pytest.raises(SubjectMismatchError, match="signs the trace 'run.mcap', not 'twin.mcap'"):
        verify_signature_file(signature_path(twin), twin, _trusted(key))


def _signed_payload(trace: Path, key: SigningKey, change: Callable[[Json], object]) -> None:
    """Replace the statement of `trace`'s signature by an edited one, signed again by `key`."""
    statement: Json = json.loads(base64.b64decode(_envelope(trace)["payload"]))
    change(statement)
    payload = json.dumps(statement).encode()
    sig = base64.b64encode(key.key.sign(pae(PAYLOAD_TYPE, payload))).decode()
    _rewrite(trace, lambda e: e.update(payload=base64.b64encode(payload).decode(),
                                       signatures=[{"keyid": key.keyid, "sig": sig}]))  # fmt: skip


def test_the_statement_names_the_shards_of_its_run(tmp_path: Path, key: SigningKey) -> None:
    trace = tmp_path / "run.mcap"
    trace.write_bytes(b"trace bytes\n")
    statement = statement_for(trace, sha256_file(trace), make_header(), RESULT, run_shards=[1, 0, 1])
    signature_path(trace).write_text(envelope_text(sign_statement(statement, key)), encoding="utf-8")
    verified = verify_signature_file(signature_path(trace), trace, _trusted(key))
    assert verified.statement.predicate.run_shards == (0, 1)
    assert json.loads(base64.b64decode(_envelope(trace)["payload"]))["predicate"]["run_shards"] == [0, 1]
    # Older statements have no such field: read as None.
    _signed_payload(trace, key, lambda st: st["predicate"].pop("run_shards"))
    assert verify_signature_file(signature_path(trace), trace, _trusted(key)).statement.predicate.run_shards is None


@pytest.mark.parametrize("shards", [[], [1], [1, 0], [0, 0], [-1, 0], [True], ["0"], 2])
def test_run_shards_that_leave_out_the_trace_or_are_not_shard_indices(tmp_path: Path, key: SigningKey,
                                                                      shards: object) -> None:  # fmt: skip
    trace = _signed(tmp_path, key)  # make_header(): shard 0
    _signed_payload(trace, key, lambda st: st["predicate"].update(run_shards=shards))
    with pytest.raises(SignatureFormatError, match="payload: field 'predicate") as caught:
        verify_signature_file(signature_path(trace), trace, _trusted(key))
    _assert_one_line(caught.value, signature_path(trace))


# ---------------------------------------------------------------------------------------------
# Keys
# ---------------------------------------------------------------------------------------------


def test_key_files(tmp_path: Path, key: SigningKey) -> None:
    assert load_signing_key(key.path).keyid == key.keyid
    assert keyid_of(load_public_key(f"{key.path}.pub")) == key.keyid
    assert set(load_trusted_keys([f"{key.path}.pub", f"{key.path}.pub"]).keys) == {key.keyid}


BAD_KEYS: list[tuple[str, bytes, str]] = [
    ("garbage", b"not a key\n", "not a PEM"),
    ("empty", b"", "not a PEM"),
    ("rsa", generate_private_key(public_exponent=65537, key_size=1024).private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()), "Ed25519"),
    ("encrypted", Ed25519PrivateKey.generate().private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
        serialization.BestAvailableEncryption(b"secret")), "encrypted"),
]  # fmt: skip


@pytest.mark.parametrize(("data", "expected"), [(d, e) for _, d, e in BAD_KEYS], ids=[n for n, _, _ in BAD_KEYS])
def test_bad_private_keys(tmp_path: Path, data: bytes, expected: str) -> None:
    path = tmp_path / "k"
    path.write_bytes(data)
    with pytest.raises(KeyFileError, match=expected) as caught:
        load_signing_key(path)
    assert str(caught.value).startswith(f"{path}: ") and "\n" not in str(caught.value)


def test_keys_of_the_wrong_kind_and_missing_keys(tmp_path: Path, key: SigningKey) -> None:
    with pytest.raises(KeyFileError, match="is a public key"):
        load_signing_key(f"{key.path}.pub")
    with pytest.raises(KeyFileError, match="is a private key"):
        load_public_key(key.path)
    with pytest.raises(KeyFileMissingError) as caught:
        load_trusted_keys([tmp_path / "absent.pub"])
    assert isinstance(caught.value, UsageError)
    assert str(caught.value) == f"{tmp_path / 'absent.pub'}: no such key file"
