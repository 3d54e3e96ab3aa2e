"""A JSON-escaped lone surrogate ("\\ud800", legal JSON text) in a user's JSON input (red team round 3, m01/u01).

Each of a memory file's `hint`, a manifest's `description` and a route input line's `instruction`
is refused by `town route` in one line naming the file and the field, exit 2, nothing written:
never the `UnicodeEncodeError` traceback (exit 1) of hashing the text later.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from schema.cli_support import EXIT_DATA
from tests.town_cli.test_cli import fast_encoder, run  # noqa: F401 (a fixture, and the in-process runner)

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "town_core" / "data"


def _escaped_surrogate(data: dict[str, object]) -> str:
    # json.dumps escapes a lone surrogate as \ud800 (ASCII text that UTF-8 writes fine).
    text = json.dumps(data)
    assert "\\ud800" in text
    return text


@pytest.mark.usefixtures("fast_encoder")
@pytest.mark.parametrize("what", ["memory", "manifest", "input-line"])
def test_a_lone_surrogate_is_refused_naming_file_and_field(
    what: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    source = tmp_path / "in.txt"
    source.write_text("put the black bowl on the plate\n", encoding="utf-8")
    options: list[str] = []
    if what == "memory":
        memory = json.loads((DATA / "default_memory.json").read_text(encoding="utf-8"))
        memory["entries"][0]["hint"] = "\ud800"
        path = tmp_path / "memory.json"
        path.write_text(_escaped_surrogate(memory), encoding="utf-8")
        options, where = ["--memory", str(path)], f"{path}: field 'entries.0.hint'"
    elif what == "manifest":
        manifest = json.loads((DATA / "manifest_five_suite.json").read_text(encoding="utf-8"))
        manifest["description"] = "x \ud800"
        path = tmp_path / "manifest.json"
        path.write_text(_escaped_surrogate(manifest), encoding="utf-8")
        options = ["--admission", "task_prior", "--manifest", str(path)]
        where = f"{path}: field 'description'"
    else:
        source = tmp_path / "in.jsonl"
        source.write_text('{"instruction": "open the drawer"}\n{"instruction": "put the bowl \\ud800"}\n')
        where = f"{source}:2: field 'instruction'"
    out = tmp_path / "out.mcap"
    code, stdout, stderr = run(capsys, "route", str(source), "--out", str(out), *options)
    assert code == EXIT_DATA and stdout == "", stderr
    lines = stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("town route: error: "), stderr
    assert f"{where}: contains an unpaired surrogate U+D800" in lines[0], stderr
    assert not out.exists()


@pytest.mark.usefixtures("fast_encoder")
def test_a_surrogate_pair_is_text_and_routes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    memory = json.loads((DATA / "default_memory.json").read_text(encoding="utf-8"))
    memory["entries"][0]["hint"] = "\U0001f600"  # escaped by json.dumps as the pair \ud83d\ude00: one character
    path = tmp_path / "memory.json"
    path.write_text(json.dumps(memory), encoding="utf-8")
    assert "\\ud83d\\ude00" in path.read_text(encoding="utf-8")
    source = tmp_path / "in.txt"
    source.write_text("put the black bowl on the plate\n", encoding="utf-8")
    code, _, stderr = run(capsys, "route", str(source), "--out", str(tmp_path / "out.mcap"), "--memory", str(path))
    assert code == 0, stderr
