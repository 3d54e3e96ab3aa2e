"""A LeRobot dataset whose JSON metadata nests too deeply is a DatasetError naming the file, never a RecursionError."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from replay.lerobot.dataset import DatasetError, read_dataset
from replay.lerobot.format import INFO_PATH
from replay.lerobot.v21 import _jsonl
from schema.jsonsafe import MAX_JSON_DEPTH

V3_FIXTURE = Path(__file__).resolve().parents[1] / "data" / "lerobot" / "v3_piper"
DEPTH = 100_000
DEEP = "[" * DEPTH + "]" * DEPTH


@pytest.mark.parametrize("where", ["whole-file", "one-field"])
def test_deep_info_json(where: str, tmp_path: Path) -> None:
    root = tmp_path / "dataset"
    shutil.copytree(V3_FIXTURE, root)
    info = root / INFO_PATH
    if where == "whole-file":
        info.write_text(DEEP, encoding="utf-8")
    else:
        text = json.dumps(json.loads(info.read_text(encoding="utf-8")))
        info.write_text(text[:-1] + ', "extra": ' + DEEP + "}", encoding="utf-8")
    with pytest.raises(DatasetError) as caught:
        read_dataset(root)
    message = str(caught.value)
    assert message.startswith(f"{info}: field '<json>': JSON nested ")
    assert message.endswith(f"levels deep, expected at most {MAX_JSON_DEPTH}") and "\n" not in message


def test_deep_episodes_jsonl_line(tmp_path: Path) -> None:
    path = tmp_path / "episodes.jsonl"
    path.write_text('{"episode_index": 0, "length": 3}\n{"episode_index": ' + DEEP + "}\n", encoding="utf-8")
    with pytest.raises(DatasetError) as caught:
        _jsonl(path)
    expected = f"{path}:2: field '<json>': JSON nested {DEPTH + 1} levels deep, expected at most {MAX_JSON_DEPTH}"
    assert str(caught.value) == expected
