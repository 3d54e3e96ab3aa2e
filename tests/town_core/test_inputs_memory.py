"""Reading route inputs, the memory file and routing manifests: good files, and tables of bad ones."""

from __future__ import annotations

import json
from collections import Counter
from importlib import resources
from pathlib import Path
from typing import Any

import pytest

from schema.errors import InputRecordError, ManifestFileError, MemoryFileError, UnknownNameError
from town_core.admission import load_manifest
from town_core.inputs import MAX_INSTRUCTION_CHARS, RouteInput, read_inputs
from town_core.memory import MEMORY_FORMAT, MEMORY_VERSION, MemoryFile, load_memory, memory_hash

# --------------------------------------------------------------------------------------------
# read_inputs
# --------------------------------------------------------------------------------------------

# (name, file name, bytes, expected (line, instruction, id, label) per input)
GOOD_INPUTS: list[tuple[str, str, bytes, list[tuple[int, str, str | None, str | None]]]] = [
    (
        "jsonl with id and label",
        "in.jsonl",
        b'{"instruction": "put the bowl on the plate", "id": "a", "label": "spatial_mug"}\n',
        [(1, "put the bowl on the plate", "a", "spatial_mug")],
    ),
    (
        "ndjson is jsonl",
        "in.ndjson",
        b'{"instruction": "put the bowl on the plate"}\n',
        [(1, "put the bowl on the plate", None, None)],
    ),
    (
        "json text in a .txt file is an instruction",
        "in.txt",
        b'{"instruction": "put the bowl on the plate"}\n',
        [(1, '{"instruction": "put the bowl on the plate"}', None, None)],
    ),
    (
        "text taken exactly as written",
        "in.txt",
        b"  Put the bowl on the plate.  \nput\tthe mug in the basket\n",
        [(1, "  Put the bowl on the plate.  ", None, None), (2, "put\tthe mug in the basket", None, None)],
    ),
    (
        "blank lines skipped, line numbers kept",
        "in.txt",
        b"\n\nput the bowl on the plate\n   \n\t\nput the mug in the basket\n\n",
        [(3, "put the bowl on the plate", None, None), (6, "put the mug in the basket", None, None)],
    ),
    (
        "blank jsonl lines skipped",
        "in.jsonl",
        b'\n{"instruction": "a on b"}\n \n{"instruction": "c in d"}\n',
        [(2, "a on b", None, None), (4, "c in d", None, None)],
    ),
    (
        "crlf text",
        "in.txt",
        b"put the bowl on the plate\r\nput the mug in the basket\r\n\r\n",
        [(1, "put the bowl on the plate", None, None), (2, "put the mug in the basket", None, None)],
    ),
    (
        "crlf jsonl",
        "in.jsonl",
        b'{"instruction": "a on b", "id": "x"}\r\n{"instruction": "c in d", "id": "y"}\r\n',
        [(1, "a on b", "x", None), (2, "c in d", "y", None)],
    ),
    (
        "bom text",
        "in.txt",
        b"\xef\xbb\xbfput the bowl on the plate\n",
        [(1, "put the bowl on the plate", None, None)],
    ),
    (
        "bom jsonl",
        "in.jsonl",
        b'\xef\xbb\xbf{"instruction": "put the bowl on the plate"}\n',
        [(1, "put the bowl on the plate", None, None)],
    ),
    (
        "no final newline",
        "in.txt",
        b"put the bowl on the plate",
        [(1, "put the bowl on the plate", None, None)],
    ),
    (
        "int id and label become strings",
        "in.jsonl",
        b'{"instruction": "a on b", "id": 7, "label": 3}\n{"instruction": "c in d", "id": 0}\n',
        [(1, "a on b", "7", "3"), (2, "c in d", "0", None)],
    ),
    (
        "null id and label",
        "in.jsonl",
        b'{"instruction": "a on b", "id": null, "label": null}\n',
        [(1, "a on b", None, None)],
    ),
    (
        "unicode kept",
        "in.txt",
        "Put the caf\u00e9 mug\u2019s lid on the plate \U0001f916\n".encode(),
        [(1, "Put the caf\u00e9 mug\u2019s lid on the plate \U0001f916", None, None)],
    ),
    (
        "longest allowed instruction",
        "in.txt",
        b"x" * MAX_INSTRUCTION_CHARS + b"\n",
        [(1, "x" * MAX_INSTRUCTION_CHARS, None, None)],
    ),
]


@pytest.mark.parametrize(
    ("filename", "data", "expected"), [c[1:] for c in GOOD_INPUTS], ids=[c[0] for c in GOOD_INPUTS]
)
def test_read_inputs(
    tmp_path: Path, filename: str, data: bytes, expected: list[tuple[int, str, str | None, str | None]]
) -> None:
    path = tmp_path / filename
    path.write_bytes(data)
    assert read_inputs(path) == [RouteInput(*row) for row in expected]


LONG = b"x" * (MAX_INSTRUCTION_CHARS + 1)
# (name, file name, bytes, line, field)
BAD_INPUTS: list[tuple[str, str, bytes, int, str]] = [
    ("invalid json", "in.jsonl", b'{"instruction": "a on b"}\n{"instruction": \n', 2, "<json>"),
    ("json array", "in.jsonl", b'["put the bowl on the plate"]\n', 1, "<json>"),
    ("json string", "in.jsonl", b'"put the bowl on the plate"\n', 1, "<json>"),
    ("missing instruction", "in.jsonl", b'{"id": "a"}\n', 1, "instruction"),
    ("instruction not a string", "in.jsonl", b'{"instruction": 5}\n', 1, "instruction"),
    ("instruction null", "in.jsonl", b'{"instruction": null}\n', 1, "instruction"),
    ("empty instruction", "in.jsonl", b'{"instruction": ""}\n', 1, "instruction"),
    ("blank instruction", "in.jsonl", b'{"instruction": " \\t "}\n', 1, "instruction"),
    ("over-long jsonl", "in.jsonl", b'{"instruction": "%s"}\n' % LONG, 1, "instruction"),
    ("over-long text", "in.txt", b"ok on ok\n" + LONG + b"\n", 2, "instruction"),
    ("control character jsonl", "in.jsonl", b'{"instruction": "put the bowl\\u0007 on the plate"}\n', 1, "instruction"),
    ("control character text", "in.txt", b"put the bowl\x1b on the plate\n", 1, "instruction"),
    ("carriage return inside a line", "in.txt", b"put the bowl\ron the plate\n", 1, "instruction"),
    ("escaped lone surrogate", "in.jsonl", b'{"instruction": "put the bowl \\ud800 on the plate"}\n', 1, "instruction"),
    ("invalid utf-8", "in.txt", b"put the bowl on the plate\nput the \xff bowl\n", 2, "<line>"),
    ("invalid utf-8 jsonl", "in.jsonl", b'{"instruction": "\xc3("}\n', 1, "<line>"),
    ("id a bool", "in.jsonl", b'{"instruction": "a on b", "id": true}\n', 1, "id"),
    ("id a list", "in.jsonl", b'{"instruction": "a on b", "id": [1]}\n', 1, "id"),
    ("label a float", "in.jsonl", b'{"instruction": "a on b", "label": 1.5}\n', 1, "label"),
    ("empty file", "in.txt", b"", 0, "<file>"),
    ("only blank lines", "in.jsonl", b"\n \r\n\t\n", 0, "<file>"),
    ("only a bom", "in.txt", b"\xef\xbb\xbf", 0, "<file>"),
]


@pytest.mark.parametrize(
    ("filename", "data", "line", "field"), [c[1:] for c in BAD_INPUTS], ids=[c[0] for c in BAD_INPUTS]
)
def test_read_inputs_refuses(tmp_path: Path, filename: str, data: bytes, line: int, field: str) -> None:
    path = tmp_path / filename
    path.write_bytes(data)
    with pytest.raises(InputRecordError) as info:
        read_inputs(path)
    err = info.value
    assert (err.path, err.line, err.field) == (str(path), line, field)
    message = str(err)
    where = f"{path}:{line}" if line else str(path)  # line 0 is the file as a whole
    assert message.startswith(f"{where}: field '{field}': ")
    assert "\n" not in message and "\r" not in message


def test_read_inputs_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "absent.jsonl"
    with pytest.raises(InputRecordError, match=r"absent\.jsonl: field '<file>': cannot read") as info:
        read_inputs(path)
    assert "\n" not in str(info.value)


def test_read_inputs_directory(tmp_path: Path) -> None:
    with pytest.raises(InputRecordError, match="field '<file>': cannot read"):
        read_inputs(tmp_path)


def test_read_inputs_reports_the_first_bad_line(tmp_path: Path) -> None:
    path = tmp_path / "in.jsonl"
    path.write_text('{"instruction": "a on b"}\n{"id": 1}\n{"instruction": 3}\n', encoding="utf-8")
    with pytest.raises(InputRecordError) as info:
        read_inputs(path)
    assert (info.value.line, info.value.field) == (2, "instruction")


# --------------------------------------------------------------------------------------------
# The default memory
# --------------------------------------------------------------------------------------------

FIVE_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")


def _default_memory_text() -> str:
    return resources.files("town_core.data").joinpath("default_memory.json").read_text(encoding="utf-8")


def test_default_memory_entries() -> None:
    memory = load_memory()
    assert len(memory.entries) == 48
    ids = [e.id for e in memory.entries]
    assert len(set(ids)) == len(ids)
    assert all(memory.by_id(i).id == i for i in ids)
    for entry in memory.entries:
        assert entry.description.strip() and entry.raw_plan.strip() and entry.hint.strip()
    suites = Counter(e.source.get("suite") for e in memory.entries)
    assert sum(suites[s] for s in FIVE_SUITES) == 40 and suites["libero_90"] == 8
    assert set(suites) == {*FIVE_SUITES, "libero_90"}


def test_default_memory_hash_is_the_hash_of_its_entries() -> None:
    memory = load_memory()
    assert memory.sha256 == memory_hash(memory.entries)
    assert load_memory().sha256 == memory.sha256
    assert memory.source.endswith("default_memory.json")


def test_memory_hash_ignores_file_formatting(tmp_path: Path) -> None:
    raw = json.loads(_default_memory_text())
    path = tmp_path / "memory.json"
    # Other indentation, other key order, non-ASCII escaped: the same entries, the same hash.
    path.write_text(json.dumps(raw, indent=None, sort_keys=True, ensure_ascii=True), encoding="utf-8")
    assert load_memory(path).sha256 == load_memory().sha256
    raw["entries"][0]["hint"] += "!"
    path.write_text(json.dumps(raw), encoding="utf-8")
    assert load_memory(path).sha256 != load_memory().sha256


def test_default_memory_file_header() -> None:
    file = MemoryFile.model_validate_json(_default_memory_text())
    assert (file.format, file.version) == (MEMORY_FORMAT, MEMORY_VERSION)
    assert "LIBERO" in file.license and "MIT" in file.license


# --------------------------------------------------------------------------------------------
# Malformed memory files
# --------------------------------------------------------------------------------------------


def _entry(entry_id: str = "a", **changes: Any) -> dict[str, Any]:
    entry: dict[str, Any] = {
        "id": entry_id,
        "description": "put the bowl on the plate",
        "context": {"object": "bowl", "relation": "on", "target": "plate"},
        "raw_plan": "Step 1: grasp the bowl.",
        "hint": "bowl -> plate",
    }
    entry.update(changes)
    return entry


def _memory(**changes: Any) -> str:
    doc: dict[str, Any] = {"format": "town-memory", "version": 1, "entries": [_entry("a"), _entry("b")]}
    doc.update(changes)
    return json.dumps(doc)


def _without_context_target() -> str:
    entry = _entry()
    del entry["context"]["target"]
    return _memory(entries=[entry])


# (name, file text, field named in the error)
BAD_MEMORIES: list[tuple[str, str, str]] = [
    ("not json", "{entries: []", "<json>"),
    ("empty file", "", "<json>"),
    ("json list", "[]", "<root>"),
    ("wrong format tag", _memory(format="town-memory-v2"), "format"),
    ("missing format", json.dumps({"version": 1, "entries": [_entry()]}), "format"),
    ("wrong version", _memory(version=2), "version"),
    ("no entries", _memory(entries=[]), "entries"),
    ("missing entries", json.dumps({"format": "town-memory", "version": 1}), "entries"),
    ("missing context field", _without_context_target(), "entries.0.context.target"),
    ("missing context", _memory(entries=[{k: v for k, v in _entry().items() if k != "context"}]), "entries.0.context"),
    ("context field not a string", _memory(entries=[_entry(context={"object": 1, "relation": "on", "target": "x"})]),
     "entries.0.context.object"),
    ("blank description", _memory(entries=[_entry(description="  ")]), "entries.0.description"),
    ("empty id", _memory(entries=[_entry("")]), "entries.0.id"),
    ("unknown entry field", _memory(entries=[_entry(extra="x")]), "entries.0.extra"),
    ("unknown top-level field", _memory(entires=[]), "entires"),
    ("duplicate ids", _memory(entries=[_entry("a"), _entry("b"), _entry("a")]), "entries.2.id"),
]  # fmt: skip


@pytest.mark.parametrize(("text", "field"), [c[1:] for c in BAD_MEMORIES], ids=[c[0] for c in BAD_MEMORIES])
def test_malformed_memory(tmp_path: Path, text: str, field: str) -> None:
    path = tmp_path / "memory.json"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(MemoryFileError) as info:
        load_memory(path)
    err = info.value
    assert (err.path, err.field) == (str(path), field)
    assert str(err).startswith(f"{path}: field '{field}': ") and "\n" not in str(err)


@pytest.mark.parametrize("kind", ["missing", "directory", "not utf-8"])
def test_unreadable_memory(tmp_path: Path, kind: str) -> None:
    path = tmp_path / "memory.json"
    if kind == "directory":
        path.mkdir()
    elif kind == "not utf-8":
        path.write_bytes(b'{"format": "town-memory", "description": "\xff"}')
    with pytest.raises(MemoryFileError) as info:
        load_memory(path)
    assert info.value.field == "<file>" and "cannot read" in str(info.value)
    assert "\n" not in str(info.value)


def test_a_valid_memory_file_loads(tmp_path: Path) -> None:
    path = tmp_path / "memory.json"
    path.write_text(_memory(), encoding="utf-8")
    memory = load_memory(path)
    assert [e.id for e in memory.entries] == ["a", "b"] and memory.source == str(path)


# --------------------------------------------------------------------------------------------
# Routing manifests
# --------------------------------------------------------------------------------------------


def test_five_suite_manifest() -> None:
    manifest = load_manifest("five-suite")
    assert manifest.name == "five-suite"
    assert manifest.allow == ("spatial_red_stick", "spatial_mug", "spatial_yellow_book")
    assert manifest.skip == ("spatial_standard", "object_mug")
    assert not set(manifest.allow) & set(manifest.skip)


def test_manifest_from_a_path(tmp_path: Path) -> None:
    path = tmp_path / "m.json"
    path.write_text(json.dumps({"name": "mine", "allow": ["a"], "skip": []}), encoding="utf-8")
    manifest = load_manifest(str(path))
    assert (manifest.name, manifest.allow, manifest.skip) == ("mine", ("a",), ())


# (name, file text, field)
BAD_MANIFESTS: list[tuple[str, str, str]] = [
    ("not json", "{allow: [", "<json>"),
    ("missing allow", json.dumps({"name": "m", "skip": []}), "allow"),
    ("missing name", json.dumps({"allow": [], "skip": []}), "name"),
    ("allow not a list", json.dumps({"name": "m", "allow": "a", "skip": []}), "allow"),
    ("label not a string", json.dumps({"name": "m", "allow": [1], "skip": []}), "allow.0"),
    ("unknown field", json.dumps({"name": "m", "allow": [], "skip": [], "deny": []}), "deny"),
    ("label allowed and skipped", json.dumps({"name": "m", "allow": ["a", "b"], "skip": ["b"]}), "allow"),
]


@pytest.mark.parametrize(("text", "field"), [c[1:] for c in BAD_MANIFESTS], ids=[c[0] for c in BAD_MANIFESTS])
def test_malformed_manifest(tmp_path: Path, text: str, field: str) -> None:
    path = tmp_path / "manifest.json"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ManifestFileError) as info:
        load_manifest(str(path))
    assert (info.value.path, info.value.field) == (str(path), field)
    assert "\n" not in str(info.value)


def test_unknown_manifest_name_suggests_the_builtin() -> None:
    with pytest.raises(UnknownNameError, match="did you mean 'five-suite'"):
        load_manifest("five_suite")


def test_manifest_that_is_not_utf8_is_a_manifest_error(tmp_path: Path) -> None:
    path = tmp_path / "manifest.json"
    path.write_bytes(b'{"name": "\xff", "allow": [], "skip": []}')
    with pytest.raises(ManifestFileError):
        load_manifest(str(path))
