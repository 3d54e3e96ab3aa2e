"""Reading route inputs: JSONL (`instruction`, optional `id` and `label`) or plain text lines.

Everything is validated before the first route runs, so bad data stops a run before it writes
anything; errors name the file, the line and the field.
"""

from __future__ import annotations

import json
import unicodedata
from dataclasses import dataclass
from pathlib import Path

from schema.errors import InputRecordError
from schema.jsonsafe import loads_bounded

# Longer strings are not instructions; LIBERO's longest is about 200 characters.
MAX_INSTRUCTION_CHARS = 4096
JSONL_SUFFIXES = (".jsonl", ".ndjson")


@dataclass(frozen=True)
class RouteInput:
    """One instruction to route."""

    # 1-based line number in the input file.
    line: int
    instruction: str
    # The caller's id, if given.
    input_id: str | None
    # Benchmark label z, if given (task_prior admission only).
    label: str | None


def check_instruction(path: str, line: int, text: object) -> str:
    """The instruction, or InputRecordError saying what is wrong with it."""
    if not isinstance(text, str):
        raise InputRecordError(path, line, "instruction", f"expected a string, found {type(text).__name__}")
    if not text.strip():
        raise InputRecordError(path, line, "instruction", "is empty")
    if len(text) > MAX_INSTRUCTION_CHARS:
        raise InputRecordError(
            path, line, "instruction", f"is {len(text)} characters long; the limit is {MAX_INSTRUCTION_CHARS}"
        )
    bad = next((c for c in text if unicodedata.category(c) in {"Cc", "Cs"} and c != "\t"), None)
    if bad is not None:
        what = "an unpaired surrogate" if unicodedata.category(bad) == "Cs" else "control character"
        raise InputRecordError(path, line, "instruction", f"contains {what} U+{ord(bad):04X}")
    return text


def _optional_str(path: str, line: int, obj: dict[str, object], key: str) -> str | None:
    value = obj.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, str | int):
        raise InputRecordError(path, line, key, f"expected a string, found {type(value).__name__}")
    return str(value)


def _jsonl_record(path: str, line: int, raw: str) -> RouteInput:
    try:
        obj = loads_bounded(raw, where=path, error=lambda e: InputRecordError(path, line, e.field, e.problem))
    except json.JSONDecodeError as err:
        raise InputRecordError(path, line, "<json>", f"not valid JSON ({err.msg} at column {err.colno})") from err
    except ValueError as err:  # a number of more than 4300 digits: Python refuses to convert it
        raise InputRecordError(path, line, "<json>", f"unreadable JSON: {str(err).split(';')[0]}") from err
    if not isinstance(obj, dict):
        raise InputRecordError(path, line, "<json>", f"expected an object, found {type(obj).__name__}")
    if "instruction" not in obj:
        raise InputRecordError(path, line, "instruction", "is missing")
    return RouteInput(
        line=line,
        instruction=check_instruction(path, line, obj["instruction"]),
        input_id=_optional_str(path, line, obj, "id"),
        label=_optional_str(path, line, obj, "label"),
    )


def read_inputs(path: str | Path) -> list[RouteInput]:
    """All inputs of a file: JSONL when it ends in .jsonl/.ndjson, otherwise one instruction a line.

    Blank lines are skipped. A plain-text line is taken exactly as written, without its line break.
    """
    name = str(path)
    try:
        data = Path(path).read_bytes().removeprefix(b"\xef\xbb\xbf")
    except OSError as err:
        raise InputRecordError(name, 0, "<file>", f"cannot read: {err.strerror or err}") from err
    jsonl = name.lower().endswith(JSONL_SUFFIXES)
    inputs: list[RouteInput] = []
    for number, raw_bytes in enumerate(data.split(b"\n"), start=1):
        try:
            raw = raw_bytes.decode("utf-8").removesuffix("\r")
        except UnicodeDecodeError as err:
            raise InputRecordError(name, number, "<line>", f"not valid UTF-8 at byte {err.start}") from err
        if not raw.strip():
            continue
        if jsonl:
            inputs.append(_jsonl_record(name, number, raw))
        else:
            inputs.append(RouteInput(number, check_instruction(name, number, raw), None, None))
    if not inputs:
        raise InputRecordError(name, 0, "<file>", "holds no instructions")
    return inputs
