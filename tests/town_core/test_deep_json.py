"""Deeply nested JSON in the interface's inputs is bad data (each reader's own DataError), never a RecursionError."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from schema.errors import InputRecordError, ManifestFileError, MemoryFileError
from schema.jsonsafe import MAX_JSON_DEPTH
from town_core.admission import load_manifest
from town_core.inputs import read_inputs
from town_core.libero import libero_tasks
from town_core.memory import load_memory

DEPTH = 100_000
DEEP = "[" * DEPTH + "]" * DEPTH
PROBLEM = f"JSON nested {DEPTH} levels deep, expected at most {MAX_JSON_DEPTH}"


def test_a_deep_input_line_names_its_line(tmp_path: Path) -> None:
    path = tmp_path / "in.jsonl"
    lines = [json.dumps({"instruction": "open the drawer"}), '{"instruction": "x", "id": ' + DEEP + "}"]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    with pytest.raises(InputRecordError) as caught:
        read_inputs(path)
    assert str(caught.value) == f"{path}:2: field '<json>': {PROBLEM.replace(str(DEPTH), str(DEPTH + 1))}"
    assert (caught.value.line, caught.value.field) == (2, "<json>")


def test_a_deep_memory_file(tmp_path: Path) -> None:
    path = tmp_path / "memory.json"
    path.write_text('{"format": "town-memory", "version": 1, "entries": ' + DEEP + "}", encoding="utf-8")
    with pytest.raises(MemoryFileError) as caught:
        load_memory(path)
    assert str(caught.value) == f"{path}: field '<json>': {PROBLEM.replace(str(DEPTH), str(DEPTH + 1))}"


def test_a_deep_manifest_file(tmp_path: Path) -> None:
    path = tmp_path / "manifest.json"
    path.write_text(DEEP, encoding="utf-8")
    with pytest.raises(ManifestFileError) as caught:
        load_manifest(str(path))
    assert str(caught.value) == f"{path}: field '<json>': {PROBLEM}"


def test_the_embedded_data_reads_through_the_bounded_reader() -> None:
    assert len(libero_tasks()) == 130
    assert len(load_memory().entries) > 0
