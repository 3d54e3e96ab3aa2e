"""`town keygen`, `town sign`, `--sign` on `town route` and `town eval`, and A1 in `town verify`.

Real keys and real traces (made by `town route --sign` once per module); every tampering case
starts from a fresh copy and expects the exit code of `town verify --trusted-key`, one A1
violation, and a one-line reason that names the signature file.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import stat
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from schema.cli_support import EXIT_DATA, EXIT_OK, EXIT_USAGE, EXIT_VIOLATION
from schema.hashing import sha256_file
from schema.io import read_trace
from schema.signing import (
    VerifyResult,
    envelope_text,
    load_signing_key,
    sign_statement,
    signature_path,
    statement_for,
)
from tests.verifier import forge
from town_cli.main import main
from town_core.encoders import CachedEncoder

Json = dict[str, Any]
INSTRUCTIONS = ["Place the black bowl on the plate.", "open the top drawer of the cabinet",
                "pick up the ketchup and place it in the basket"]  # fmt: skip


def town(*argv: str | Path) -> int:
    """`town ARGV...` in process; its exit code (argparse's SystemExit included)."""
    try:
        return main([str(a) for a in argv])
    except SystemExit as exit_:
        return int(exit_.code or 0)


def _fast_encoder(mp: pytest.MonkeyPatch, cached: CachedEncoder) -> None:
    # In-process `town route` reuses the session's MiniLM instead of loading the weights again.
    import town_core.encoders
    import town_core.interface

    real = town_core.encoders.build_encoder
    mp.setattr(town_core.interface, "build_encoder",
               lambda spec, checkpoint=None: cached if spec == "minilm" else real(spec, checkpoint))  # fmt: skip


@dataclass(frozen=True)
class Made:
    """What the module's traces and keys are, in a folder the tests copy from."""

    root: Path

    def copy(self, dst: Path) -> Path:
        """Every file of the module's folder copied into `dst` (keys keep their modes); returns `dst`."""
        shutil.copytree(self.root, dst, dirs_exist_ok=True)
        return dst


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory, cached_minilm: CachedEncoder) -> Made:
    """key, key.pub, other, other.pub; run.mcap (+ .sig.json by `town route --sign key`); second.mcap
    (another input, signed); b/run.mcap (another input under the same name, signed)."""
    root = tmp_path_factory.mktemp("signed")
    (root / "in.txt").write_text("\n".join(INSTRUCTIONS) + "\n", encoding="utf-8")
    (root / "in2.txt").write_text(INSTRUCTIONS[0] + "\n", encoding="utf-8")
    (root / "b").mkdir()
    with pytest.MonkeyPatch.context() as mp:
        _fast_encoder(mp, cached_minilm)
        assert town("keygen", "--out", root / "key") == EXIT_OK
        assert town("keygen", "--out", root / "other") == EXIT_OK
        assert town("route", root / "in.txt", "--out", root / "run.mcap", "--sign", root / "key") == EXIT_OK
        assert town("route", root / "in2.txt", "--out", root / "second.mcap", "--sign", root / "key") == EXIT_OK
        assert town("route", root / "in2.txt", "--out", root / "b" / "run.mcap", "--sign", root / "key") == EXIT_OK
    return Made(root)


@dataclass(frozen=True)
class Verdict:
    """What `town verify --json` said."""

    exit_code: int
    report: Json
    stdout: str

    def file(self, name: str = "run.mcap") -> Json:
        found: list[Json] = [f for f in self.report["files"] if Path(f["path"]).name == name]
        assert len(found) == 1
        return found[0]

    def violated(self, name: str = "run.mcap") -> set[str]:
        return {pid for pid, t in self.file(name)["properties"].items() if t["violations"]}

    def a1(self, name: str = "run.mcap") -> Json:
        a1: Json = self.file(name)["properties"]["A1"]
        return a1


def verify(capsys: pytest.CaptureFixture[str], *args: str | Path) -> Verdict:
    """`town verify ARGS --json -`: the exit code, the JSON report, the table."""
    capsys.readouterr()
    code = town("verify", *args, "--json", "-")
    out, err = capsys.readouterr()
    assert "Traceback" not in err, err
    table, _, report = out.partition("\n{")
    return Verdict(code, json.loads("{" + report), table)


def trusted(folder: Path, *paths: str | Path) -> tuple[str | Path, ...]:
    return (*paths, "--trusted-key", folder / "key.pub", "--require-signature")


# ---------------------------------------------------------------------------------------------
# Round trip
# ---------------------------------------------------------------------------------------------


def test_route_sign_writes_a_signature_that_verifies(made: Made, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    folder = made.copy(tmp_path)
    trace = folder / "run.mcap"
    envelope = json.loads(signature_path(trace).read_text(encoding="utf-8"))
    statement = json.loads(base64.b64decode(envelope["payload"]))
    assert statement["subject"] == [{"name": "run.mcap", "digest": {"sha256": sha256_file(trace)}}]
    predicate = statement["predicate"]
    assert predicate["run"]["run_id"] == read_trace(trace).header.run_id
    assert predicate["verification"]["exit_code"] == 0 and predicate["verification"]["allow_violations"] is False
    assert envelope["signatures"][0]["keyid"] == load_signing_key(folder / "key").keyid
    verdict = verify(capsys, *trusted(folder, trace))
    assert verdict.exit_code == EXIT_OK, verdict.stdout
    assert verdict.a1() == {"checked": 1, "violations": 0, "warnings": 0, "offenders": []}
    assert verdict.report["not_checked"] == {}


def test_without_trusted_keys_nothing_is_checked(made: Made, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    folder = made.copy(tmp_path)
    signature_path(folder / "run.mcap").write_text("{", encoding="utf-8")  # would be an A1 finding
    verdict = verify(capsys, folder / "run.mcap")
    assert verdict.exit_code == EXIT_OK
    assert "A1" not in verdict.file()["properties"]
    assert verdict.report["not_checked"] == {"A1": "not checked (no --trusted-key)"}
    assert any(line.split()[:3] == ["A1", "not", "checked"] for line in verdict.stdout.splitlines()), verdict.stdout
    assert town("verify", folder / "run.mcap", "--require-signature") == EXIT_USAGE


def test_missing_signature(made: Made, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = made.copy(tmp_path)
    signature_path(folder / "run.mcap").unlink()
    required = verify(capsys, *trusted(folder, folder / "run.mcap"))
    assert required.exit_code == EXIT_VIOLATION and required.violated() == {"A1"}
    assert "no signature file beside the trace" in required.a1()["offenders"][0]["reason"]
    optional = verify(capsys, folder / "run.mcap", "--trusted-key", folder / "key.pub")
    assert optional.exit_code == EXIT_OK
    assert optional.a1()["checked"] == 1 and optional.a1()["violations"] == 0


# ---------------------------------------------------------------------------------------------
# Tampering: each is one A1 violation
# ---------------------------------------------------------------------------------------------


def _flip_library_byte(folder: Path) -> None:
    # One byte of the MCAP header's library string, inverted in place: the data-section CRC sees it too.
    trace = folder / "run.mcap"
    data = bytearray(trace.read_bytes())
    data[data.index(b"(mcap-python") + 1] ^= 0x20
    trace.write_bytes(bytes(data))


def _library_byte(folder: Path) -> None:
    # The same byte changed by a forger who recomputes the CRCs (`forge.write`): a file that differs
    # from the signed one in that byte and the CRC only, and that no trace check can tell from it.
    trace = forge.load(folder / "run.mcap")
    assert "(mcap-python" in trace.library
    trace.library = trace.library.replace("(mcap-python", "(Mcap-python")
    forge.write(trace, folder / "run.mcap")


def _chunk_byte(folder: Path) -> None:
    forge.flip_byte_in_chunk(folder / "run.mcap", folder / "run.mcap", chunk=0)  # a closed trace: one compacted chunk


def _other_key(folder: Path) -> None:
    assert town("sign", folder / "run.mcap", "--key", folder / "other", "--force") == EXIT_OK


def _payload_edited(folder: Path) -> None:
    sig = signature_path(folder / "run.mcap")
    envelope = json.loads(sig.read_text(encoding="utf-8"))
    statement = json.loads(base64.b64decode(envelope["payload"]))
    statement["predicate"]["verification"]["allow_violations"] = True
    envelope["payload"] = base64.b64encode(json.dumps(statement).encode()).decode()
    sig.write_text(json.dumps(envelope), encoding="utf-8")


def _copied_from(source: str) -> Callable[[Path], None]:
    def copy(folder: Path) -> None:
        shutil.copyfile(signature_path(folder / source), signature_path(folder / "run.mcap"))

    return copy


def _signed_result_disagrees(folder: Path) -> None:
    # The trusted key signed these very bytes, but with a verify result today's verifier does not give.
    trace = folder / "run.mcap"
    result = VerifyResult(exit_code=1, violations={"I1": 2}, allow_violations=True, verifier_version="0.0.1")
    statement = statement_for(trace, sha256_file(trace), read_trace(trace).header, result)
    text = envelope_text(sign_statement(statement, load_signing_key(folder / "key")))
    signature_path(trace).write_text(text, encoding="utf-8")


TAMPERED: list[tuple[str, Callable[[Path], object], int, str]] = [
    ("one-byte-of-the-trace-crcs-recomputed", _library_byte, EXIT_VIOLATION, "the trace was changed after signing"),
    ("one-byte-of-the-trace-flipped", _flip_library_byte, EXIT_DATA, "the trace was changed after signing"),
    ("one-byte-inside-a-chunk", _chunk_byte, EXIT_DATA, "the trace was changed after signing"),
    ("signed-by-another-key", _other_key, EXIT_VIOLATION, "signed by no trusted key"),
    ("payload-edited", _payload_edited, EXIT_VIOLATION, "does not verify"),
    ("signature-of-another-trace", _copied_from("second.mcap"), EXIT_VIOLATION,
     "signs the trace 'second.mcap', not 'run.mcap'"),
    ("signature-of-other-bytes-under-the-same-name", _copied_from("b/run.mcap"), EXIT_VIOLATION,
     "the trace was changed after signing"),
    ("malformed-json", lambda f: signature_path(f / "run.mcap").write_text('{"payload": ', encoding="utf-8"),
     EXIT_VIOLATION, "not JSON"),
    ("signed-result-is-not-todays", _signed_result_disagrees, EXIT_VIOLATION,
     "the signed verify result (exit 1, I1 2; town-vla 0.0.1) is not today's (exit 0, no violations)"),
]  # fmt: skip


@pytest.mark.parametrize(("tamper", "code", "reason"), [c[1:] for c in TAMPERED], ids=[c[0] for c in TAMPERED])
def test_tampering_is_an_a1_violation(made: Made, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                      tamper: Callable[[Path], object], code: int, reason: str) -> None:  # fmt: skip
    folder = made.copy(tmp_path)
    tamper(folder)
    verdict = verify(capsys, *trusted(folder, folder / "run.mcap"))
    assert verdict.exit_code == code, verdict.stdout
    if code == EXIT_VIOLATION:
        assert verdict.violated() == {"A1"}, verdict.stdout
    assert verdict.a1()["violations"] == 1
    found = verdict.a1()["offenders"][0]["reason"]
    assert reason in found and "\n" not in found, found
    assert found.startswith(f"{signature_path(folder / 'run.mcap')}: "), found
    assert f"A1 violation: -: {found}" in verdict.stdout


def test_only_the_tampered_file_is_named(made: Made, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = made.copy(tmp_path)
    _library_byte(folder)
    verdict = verify(capsys, *trusted(folder, folder / "run.mcap", folder / "second.mcap"))
    assert verdict.exit_code == EXIT_VIOLATION
    assert verdict.violated("run.mcap") == {"A1"} and verdict.violated("second.mcap") == set()


def test_signatures_are_checked_in_worker_processes(made: Made, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    folder = made.copy(tmp_path)
    _library_byte(folder)
    verdict = verify(capsys, *trusted(folder, folder / "run.mcap", folder / "second.mcap"), "--jobs", "2")
    assert verdict.exit_code == EXIT_VIOLATION
    assert verdict.violated("run.mcap") == {"A1"} and verdict.violated("second.mcap") == set()


# ---------------------------------------------------------------------------------------------
# town keygen
# ---------------------------------------------------------------------------------------------


def test_keygen_writes_a_private_key_no_one_else_can_read(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    opened: list[tuple[str, int, int]] = []
    real_open = os.open

    def recording_open(path: Any, flags: int, mode: int = 0o777, *args: Any, **kwargs: Any) -> int:
        opened.append((os.fspath(path), flags, mode))
        return real_open(path, flags, mode, *args, **kwargs)

    monkeypatch.setattr(os, "open", recording_open)
    old_umask = os.umask(0)  # even a permissive umask gives no one else a moment of access
    try:
        assert town("keygen", "--out", tmp_path / "key") == EXIT_OK
    finally:
        os.umask(old_umask)
    monkeypatch.undo()
    created = [(p, f, m) for p, f, m in opened if f & os.O_CREAT and Path(p).name.startswith(".key.")]
    assert created and all(f & os.O_EXCL and m == 0o600 for _, f, m in created), created
    assert stat.S_IMODE((tmp_path / "key").stat().st_mode) == 0o600
    assert b"PRIVATE KEY" in (tmp_path / "key").read_bytes()
    assert b"PUBLIC KEY" in (tmp_path / "key.pub").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["key", "key.pub"]  # no temporary file left


def test_keygen_refuses_to_overwrite_without_force(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert town("keygen", "--out", tmp_path / "key") == EXIT_OK
    before = (tmp_path / "key").read_bytes(), (tmp_path / "key.pub").read_bytes()
    capsys.readouterr()
    assert town("keygen", "--out", tmp_path / "key") == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "exists; pass --force" in err, err
    assert ((tmp_path / "key").read_bytes(), (tmp_path / "key.pub").read_bytes()) == before
    (tmp_path / "key").unlink()  # a lone public key is refused too
    assert town("keygen", "--out", tmp_path / "key") == EXIT_USAGE
    assert not (tmp_path / "key").exists()
    assert town("keygen", "--out", tmp_path / "key", "--force") == EXIT_OK
    assert (tmp_path / "key.pub").read_bytes() != before[1]
    assert stat.S_IMODE((tmp_path / "key").stat().st_mode) == 0o600


# ---------------------------------------------------------------------------------------------
# town sign
# ---------------------------------------------------------------------------------------------


def test_sign_refuses_a_malformed_trace(made: Made, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = made.copy(tmp_path)
    data = (folder / "run.mcap").read_bytes()
    cut = folder / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    capsys.readouterr()
    assert town("sign", cut, folder / "second.mcap", "--key", folder / "key", "--force") == EXIT_DATA
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"town sign: error: {cut}: malformed:"), err
    assert not signature_path(cut).exists()
    # Nothing is signed unless everything can be: second.mcap's old signature is untouched.
    assert signature_path(folder / "second.mcap").read_bytes() == signature_path(made.root / "second.mcap").read_bytes()
    assert town("sign", cut, "--key", folder / "key", "--allow-violations") == EXIT_DATA


def _with_violations(folder: Path) -> Path:
    trace = forge.load(folder / "run.mcap")
    at = trace.routes()[0]
    forged = forge.edit_route(trace, at, lambda d: d.update(resolved_prompt=d["resolved_prompt"] + " now"))
    return forge.write(forged, folder / "violated.mcap")


def test_sign_a_trace_with_violations_only_when_allowed(made: Made, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    folder = made.copy(tmp_path)
    trace = _with_violations(folder)
    capsys.readouterr()
    assert town("sign", trace, "--key", folder / "key") == EXIT_DATA
    err = capsys.readouterr().err
    assert "violation(s)" in err and "--allow-violations" in err and err.count("\n") == 1, err
    assert not signature_path(trace).exists()
    assert town("sign", trace, "--key", folder / "key", "--allow-violations") == EXIT_OK
    statement = json.loads(base64.b64decode(json.loads(signature_path(trace).read_text())["payload"]))
    verification = statement["predicate"]["verification"]
    assert verification["allow_violations"] is True and verification["exit_code"] == 1
    assert sum(verification["violations"].values()) > 0
    verdict = verify(capsys, *trusted(folder, trace))
    assert verdict.exit_code == EXIT_VIOLATION
    assert "A1" not in verdict.violated("violated.mcap") and verdict.violated("violated.mcap")
    assert verdict.a1("violated.mcap")["checked"] == 1


def test_sign_refuses_an_existing_signature_without_force(made: Made, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    folder = made.copy(tmp_path)
    before = signature_path(folder / "run.mcap").read_bytes()
    assert town("sign", folder / "run.mcap", "--key", folder / "other") == EXIT_USAGE
    assert signature_path(folder / "run.mcap").read_bytes() == before
    assert town("sign", folder / "run.mcap", "--key", folder / "key.pub", "--force") == EXIT_DATA  # a public key
    assert town("sign", folder / "run.mcap", "--key", folder / "absent", "--force") == EXIT_USAGE
    assert town("sign", folder / "run.mcap", "--key", folder / "key", "--force") == EXIT_OK
    assert signature_path(folder / "run.mcap").read_bytes() == before  # Ed25519 is deterministic
    assert not [p for p in folder.iterdir() if p.name.endswith(".partial")]


def test_route_sign_checks_the_key_before_routing(made: Made, tmp_path: Path) -> None:
    folder = made.copy(tmp_path)
    out = folder / "new.mcap"
    assert town("route", folder / "in2.txt", "--out", out, "--sign", folder / "absent") == EXIT_USAGE
    assert town("route", folder / "in2.txt", "--out", out, "--sign", folder / "key.pub") == EXIT_DATA
    assert not out.exists()


# ---------------------------------------------------------------------------------------------
# town eval --sign
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_eval_sign_signs_every_trace(made: Made, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = made.copy(tmp_path)
    out = folder / "eval"
    assert town("eval", "--suites", "spatial", "--axes", "none", "--methods", "base",
                "--episodes-per-cell", "1", "--out", out, "--sign", folder / "key") == EXIT_OK  # fmt: skip
    names = json.loads((out / "summary.json").read_text(encoding="utf-8"))["traces"]
    assert names and all(signature_path(out / n).exists() for n in names)
    verdict = verify(capsys, *trusted(folder, out))
    assert verdict.exit_code == EXIT_OK, verdict.stdout
    assert all(verdict.a1(n) == {"checked": 1, "violations": 0, "warnings": 0, "offenders": []} for n in names)
    # A rerun over the signatures it left needs --force, and is refused before it runs.
    assert town("eval", "--suites", "spatial", "--axes", "none", "--methods", "base",
                "--out", out, "--sign", folder / "key") == EXIT_USAGE  # fmt: skip
