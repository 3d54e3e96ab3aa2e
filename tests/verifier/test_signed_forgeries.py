"""A consistent forgery the catalogue cannot see is refused by A1 on the trace signed before the edit.

The forger (`forge.py`) appends a route under the next id (a fresh copy of a real one) and
recomputes `seq`, the `trace_end` counts, every hash, the CRCs and the summary: the file keeps
every property of the catalogue, so `town verify` alone passes it. The honest trace was signed
(`town sign`) before the edit; `town verify --trusted-key --require-signature` refuses the
forgery, whether the forger keeps the old signature file, removes it, or signs with a key of
its own.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from schema.cli_support import EXIT_OK, EXIT_VIOLATION
from schema.signing import signature_path
from tests.verifier import forge
from town_cli.main import main


def town(*argv: str | Path) -> int:
    """`town ARGV...` in process; its exit code."""
    try:
        return main([str(a) for a in argv])
    except SystemExit as exit_:
        return int(exit_.code or 0)


def verify(path: Path, *extra: str | Path) -> tuple[int, dict[str, Any]]:
    """`town verify PATH --json OUT [extra]`: the exit code and the file's properties."""
    out = path.with_name(path.name + ".report.json")
    out.unlink(missing_ok=True)
    code = town("verify", path, "--json", out, *extra)
    report = json.loads(out.read_text(encoding="utf-8"))
    properties: dict[str, Any] = report["files"][0]["properties"]
    return code, properties


def _violated(properties: dict[str, Any]) -> set[str]:
    return {pid for pid, t in properties.items() if t["violations"]}


def _keep_signature(folder: Path) -> None:
    pass


def _remove_signature(folder: Path) -> None:
    signature_path(folder / "run.mcap").unlink()


def _resign_with_own_key(folder: Path) -> None:
    assert town("keygen", "--out", folder / "forger") == EXIT_OK
    assert town("sign", folder / "run.mcap", "--key", folder / "forger", "--force") == EXIT_OK


AFTERWARDS: list[tuple[str, Callable[[Path], None], str]] = [
    ("old-signature-kept", _keep_signature, "the trace was changed after signing"),
    ("signature-removed", _remove_signature, "no signature file beside the trace"),
    ("re-signed-with-the-forgers-key", _resign_with_own_key, "signed by no trusted key"),
]


@pytest.mark.parametrize(("afterwards", "reason"), [c[1:] for c in AFTERWARDS], ids=[c[0] for c in AFTERWARDS])
def test_an_appended_route_with_everything_recomputed_is_caught_by_the_signature(
    strict_trace: Path, tmp_path: Path, afterwards: Callable[[Path], None], reason: str
) -> None:
    trace = shutil.copyfile(strict_trace, tmp_path / "run.mcap")
    assert town("keygen", "--out", tmp_path / "key") == EXIT_OK
    assert town("sign", trace, "--key", tmp_path / "key") == EXIT_OK
    signed = trace.read_bytes()

    forged, _ = forge.append_fresh_route(forge.load(trace), pick=12)
    forge.write(forged, trace)
    afterwards(tmp_path)
    assert trace.read_bytes() != signed
    assert len(forge.load(trace).routes()) == len(forge.load(strict_trace).routes()) + 1

    # The verifier alone cannot tell: the forgery keeps every property of the catalogue.
    code, properties = verify(trace)
    assert (code, _violated(properties)) == (EXIT_OK, set()), properties
    # The signature made before the edit can.
    code, properties = verify(trace, "--trusted-key", tmp_path / "key.pub", "--require-signature")
    assert (code, _violated(properties)) == (EXIT_VIOLATION, {"A1"}), properties
    assert reason in properties["A1"]["offenders"][0]["reason"]
