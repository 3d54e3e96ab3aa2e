"""Signatures of whole runs: every signed shard of a run must be checked (A1 across files), and a command that
replaces a trace never leaves the old trace's signature beside the new bytes.

Real keys (`town keygen`), real traces (`town eval --jobs 2 --sign` once per module, `town route`, `town trace
recover`, `town import lerobot`), `town verify --trusted-key --require-signature` in process.
"""

from __future__ import annotations

import base64
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from schema.cli_support import EXIT_OK, EXIT_VIOLATION
from schema.hashing import sha256_file
from schema.io import TraceWriter, read_trace
from schema.signing import envelope_text, load_signing_key, sign_statement, signature_path, statement_for
from tests.town_cli.test_sign_cli import INSTRUCTIONS, Verdict, _fast_encoder, town, verify
from town_cli.keys import sign_traces
from town_core.encoders import CachedEncoder
from town_core.interface import TownInterface
from verifier.signatures import signed_result

EVAL = ("eval", "--suites", "object", "--axes", "none", "--methods", "base,town", "--episodes-per-cell", "2",
        "--policy", "learned-words")  # fmt: skip


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory, cached_minilm: CachedEncoder) -> Path:
    """key, key.pub; in.txt; run.mcap (`town route --sign`); ev/ (`town eval --jobs 2 --sign`: 2 arms x 2 shards)."""
    folder = tmp_path_factory.mktemp("runs")
    (folder / "in.txt").write_text("\n".join(INSTRUCTIONS) + "\n", encoding="utf-8")
    with pytest.MonkeyPatch.context() as mp:
        _fast_encoder(mp, cached_minilm)
        assert town("keygen", "--out", folder / "key") == EXIT_OK
        assert town("route", folder / "in.txt", "--out", folder / "run.mcap", "--sign", folder / "key") == EXIT_OK
        assert town(*EVAL, "--jobs", "2", "--out", folder / "ev", "--sign", folder / "key") == EXIT_OK
    return folder


@pytest.fixture()
def folder(root: Path, tmp_path: Path) -> Path:
    """A fresh copy of the module's folder."""
    shutil.copytree(root, tmp_path, dirs_exist_ok=True)
    return tmp_path


def _verify(capsys: pytest.CaptureFixture[str], folder: Path, *paths: str | Path) -> Verdict:
    return verify(capsys, *paths, "--trusted-key", folder / "key.pub", "--require-signature")


def _statement(sig: Path) -> dict[str, object]:
    payload: dict[str, object] = json.loads(base64.b64decode(json.loads(sig.read_text(encoding="utf-8"))["payload"]))
    return payload


def _run_id(trace: Path) -> str:
    return read_trace(trace).header.run_id


def _a1_reasons(verdict: Verdict) -> list[str]:
    return [o["reason"] for f in verdict.report["files"] for o in f["properties"].get("A1", {}).get("offenders", [])]


# ---------------------------------------------------------------------------------------------
# Every shard of a signed run
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_each_statement_names_its_runs_shards(root: Path) -> None:
    names = json.loads((root / "ev" / "summary.json").read_text(encoding="utf-8"))["traces"]
    assert sorted(names) == ["eval-base-s0.mcap", "eval-base-s1.mcap", "eval-town-s0.mcap", "eval-town-s1.mcap"]
    for name in names:
        predicate = _statement(signature_path(root / "ev" / name))["predicate"]
        assert isinstance(predicate, dict) and predicate["run_shards"] == [0, 1], name
    assert _statement(signature_path(root / "run.mcap"))["predicate"]["run_shards"] == [0]  # type: ignore[index]


@pytest.mark.slow
def test_the_whole_signed_run_verifies(folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    verdict = _verify(capsys, folder, folder / "ev")
    assert verdict.exit_code == EXIT_OK, verdict.stdout
    assert _a1_reasons(verdict) == []


@pytest.mark.slow
def test_a_dropped_shard_is_an_a1_violation(folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ev = folder / "ev"
    run_id = _run_id(ev / "eval-town-s1.mcap")
    (ev / "eval-town-s1.mcap").unlink()
    signature_path(ev / "eval-town-s1.mcap").unlink()
    verdict = _verify(capsys, folder, ev)
    assert verdict.exit_code == EXIT_VIOLATION, verdict.stdout
    assert {pid for f in verdict.report["files"] for pid, t in f["properties"].items() if t["violations"]} == {"A1"}
    assert verdict.a1("eval-town-s0.mcap")["violations"] == 1
    found = verdict.a1("eval-town-s0.mcap")["offenders"][0]["reason"]
    assert found.startswith(f"{signature_path(ev / 'eval-town-s0.mcap')}: "), found
    assert f"run {run_id}" in found and "shard 1 is not among the files checked" in found, found
    assert all(verdict.a1(n)["violations"] == 0 for n in ("eval-base-s0.mcap", "eval-base-s1.mcap"))
    # One shard verified alone is a run with a shard missing too; with it beside, the run is whole.
    assert _verify(capsys, folder, ev / "eval-base-s0.mcap").exit_code == EXIT_VIOLATION
    assert _verify(capsys, folder, ev / "eval-base-s0.mcap", ev / "eval-base-s1.mcap").exit_code == EXIT_OK


@pytest.mark.slow
def test_a_shard_whose_signature_fails_is_not_present(folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ev = folder / "ev"
    shutil.copyfile(signature_path(ev / "eval-town-s0.mcap"), signature_path(ev / "eval-town-s1.mcap"))
    verdict = _verify(capsys, folder, ev)
    assert verdict.exit_code == EXIT_VIOLATION
    assert "signs the trace 'eval-town-s0.mcap'" in verdict.a1("eval-town-s1.mcap")["offenders"][0]["reason"]
    assert "shard 1 is not among the files checked" in verdict.a1("eval-town-s0.mcap")["offenders"][0]["reason"]


def _sign_without_shards(trace: Path, key: Path) -> None:
    """The statement an older town signed: no `run_shards`."""
    from verifier.scan import check_file

    statement = statement_for(trace, sha256_file(trace), read_trace(trace).header,
                              signed_result(check_file(trace), allow_violations=False))  # fmt: skip
    assert statement.predicate.run_shards is None
    signature_path(trace).write_text(envelope_text(sign_statement(statement, load_signing_key(key))), encoding="utf-8")


@pytest.mark.slow
def test_older_statements_verify_as_before_with_a_warning(folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ev = folder / "ev"
    for trace in sorted(ev.glob("eval-town-*.mcap")):
        _sign_without_shards(trace, folder / "key")
    (ev / "eval-town-s1.mcap").unlink()
    signature_path(ev / "eval-town-s1.mcap").unlink()
    verdict = _verify(capsys, folder, ev)
    assert verdict.exit_code == EXIT_OK, verdict.stdout  # as before: the loss cannot be seen
    a1 = verdict.a1("eval-town-s0.mcap")
    assert (a1["violations"], a1["warnings"]) == (0, 1)
    assert "signed before town recorded a run's shards" in a1["offenders"][0]["reason"]
    # `town sign` over the run's traces signs them again, naming the shards found together.
    assert town("sign", ev, "--key", folder / "key", "--force") == EXIT_OK
    assert _statement(signature_path(ev / "eval-town-s0.mcap"))["predicate"]["run_shards"] == [0]  # type: ignore[index]
    assert _statement(signature_path(ev / "eval-base-s0.mcap"))["predicate"]["run_shards"] == [0, 1]  # type: ignore[index]


# ---------------------------------------------------------------------------------------------
# A replaced trace takes its old signature with it
# ---------------------------------------------------------------------------------------------


def test_route_force_without_sign_removes_the_old_signature(folder: Path, cached_minilm: CachedEncoder,
                                                           monkeypatch: pytest.MonkeyPatch,
                                                           capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    _fast_encoder(monkeypatch, cached_minilm)
    other = signature_path(folder / "ev" / "eval-base-s0.mcap").read_bytes()
    (folder / "in.txt").write_text(INSTRUCTIONS[0] + "\n", encoding="utf-8")  # other bytes
    assert town("route", folder / "in.txt", "--out", folder / "run.mcap", "--force") == EXIT_OK
    assert not signature_path(folder / "run.mcap").exists()
    assert signature_path(folder / "ev" / "eval-base-s0.mcap").read_bytes() == other  # nothing else removed
    assert verify(capsys, folder / "run.mcap", "--trusted-key", folder / "key.pub").exit_code == EXIT_OK
    # --require-signature: an unsigned rerun is unsigned, not "changed after signing".
    reasons = _a1_reasons(_verify(capsys, folder, folder / "run.mcap"))
    assert len(reasons) == 1 and "no signature file beside the trace" in reasons[0]
    assert town("route", folder / "in.txt", "--out", folder / "run.mcap", "--force", "--sign", folder / "key") == 0
    assert _verify(capsys, folder, folder / "run.mcap").exit_code == EXIT_OK


@pytest.mark.slow
def test_eval_force_without_sign_removes_the_old_signatures(folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ev = folder / "ev"
    unrelated = ev / "notes.sig.json"
    unrelated.write_text("{}\n", encoding="utf-8")
    # One shard now: s0 is replaced, s1 removed; every old signature goes with its trace.
    assert town(*EVAL, "--jobs", "1", "--out", ev, "--force") == EXIT_OK
    assert sorted(p.name for p in ev.iterdir()) == ["eval-base-s0.mcap", "eval-town-s0.mcap", "notes.sig.json",
                                                    "summary.json"]  # fmt: skip
    assert unrelated.read_text(encoding="utf-8") == "{}\n"
    verdict = verify(capsys, ev, "--trusted-key", folder / "key.pub")
    assert verdict.exit_code == EXIT_OK, verdict.stdout


def test_trace_recover_force_removes_the_old_signature(folder: Path) -> None:
    trace = folder / "run.mcap"
    data = trace.read_bytes()
    cut = folder / "cut.mcap"
    cut.write_bytes(data[: int.from_bytes(data[-8 - 20 : -8 - 12], "little") - 1])  # cut inside the data
    assert town("trace", "recover", cut, "--out", trace, "--force") == EXIT_OK
    assert not signature_path(trace).exists() and trace.read_bytes() != data


def test_a_replacing_writer_that_fails_keeps_the_old_trace_and_signature(folder: Path) -> None:
    trace, sig = folder / "run.mcap", signature_path(folder / "run.mcap")
    before = (trace.read_bytes(), sig.read_bytes())
    writer = TraceWriter(trace, read_trace(trace).header, force=True)
    writer.abort()  # killed before its close: the old trace stays, so does its signature
    assert (trace.read_bytes(), sig.read_bytes()) == before


def test_import_lerobot_force_removes_the_old_signature(folder: Path, make_town: Callable[..., TownInterface]) -> None:
    from replay.lerobot.importer import import_lerobot
    from tests.replay.test_lerobot_import import POLICY, V3_FIXTURE

    out = folder / "imported.mcap"
    town_ = make_town(renderer="pi05", run_id="import")
    policy = {"policy_id": POLICY.policy_id, "policy_sha256": POLICY.parameter_sha256}
    import_lerobot(V3_FIXTURE, out, town=town_, progress=False, **policy)  # type: ignore[arg-type]
    sign_traces([out], load_signing_key(folder / "key"), force=False)
    assert signature_path(out).exists()
    import_lerobot(V3_FIXTURE, out, town=town_, progress=False, force=True, **policy)  # type: ignore[arg-type]
    assert not signature_path(out).exists()


@pytest.mark.slow
def test_a_failed_eval_force_keeps_the_old_signatures(folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ev = folder / "ev"
    before = {p.name: p.read_bytes() for p in ev.iterdir() if p.is_file()}
    failing = ("--policy", "tests.replay.test_eval_worker_error:NanPolicy")
    assert town(*EVAL[:-2], *failing, "--out", ev, "--force") != EXIT_OK
    assert {p.name: p.read_bytes() for p in ev.iterdir() if p.is_file()} == before  # the old run, signed, intact
    assert _verify(capsys, folder, ev).exit_code == EXIT_OK
