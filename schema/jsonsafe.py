"""JSON that cannot exhaust the stack: a cheap nesting-depth scan before parsing.

Python's `json` recurses once per array or object level, so `[[[[...]]]]` nested some thousand
levels deep raises `RecursionError`, which no `except DataError` catches: the command would exit 1,
which `town verify` means as "violated". pydantic's `model_validate_json` (jiter) stops itself
near 200 levels with a `ValidationError` of type `json_invalid` ("recursion limit exceeded"),
which the callers already map to their own errors. Every JSON entry point of the project reads
through `loads_bounded`, or, where the text goes to pydantic or a reader with its own error type,
asks `nesting_problem` first.

`MAX_JSON_DEPTH` is far above what any of our formats nests (a route record nests 4 levels, a
LeRobot `info.json` 5) and far below both parsers' limits.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from itertools import accumulate
from typing import Any

from schema.errors import DataError

__all__ = ["MAX_JSON_DEPTH", "JsonNestingError", "json_depth", "loads_bounded", "nesting_problem"]

# Arrays and objects nested at most this deep are read; deeper is bad data.
MAX_JSON_DEPTH = 100

# A complete JSON string (escapes included): brackets inside strings do not nest anything.
_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_NOT_BRACKET = bytes(b for b in range(256) if b not in b"[]{}")
# The depth change of each bracket byte (only the four bracket bytes are ever looked up).
_STEP = [0] * 256
for _open in b"[{":
    _STEP[_open] = 1
for _close in b"]}":
    _STEP[_close] = -1


def _problem(depth: int, limit: int) -> str:
    return f"JSON nested {depth} levels deep, expected at most {limit}"


class JsonNestingError(DataError):
    """JSON text nests arrays and objects deeper than the reader accepts (bad data, exit 2)."""

    def __init__(self, where: str, depth: int, limit: int) -> None:
        self.where, self.depth, self.limit = where, depth, limit
        self.problem = _problem(depth, limit)
        super().__init__(f"{where}: {self.problem}")


def json_depth(text: str | bytes) -> int:
    """The deepest array/object nesting of JSON `text` (0 for a scalar), without parsing it.

    Exact for valid JSON; for invalid JSON (an unterminated string) it may count brackets the
    parser would have rejected anyway. Costs a fraction of parsing (about 15 ms per MB here).
    """
    data = text.encode("utf-8", "surrogatepass") if isinstance(text, str) else text
    # Without a backslash no quote is escaped: every other piece between quotes is a string.
    outside = b"".join(data.split(b'"')[::2]) if b"\\" not in data else _STRING.sub(b"", data)
    brackets = outside.translate(None, _NOT_BRACKET)
    return max(accumulate(map(_STEP.__getitem__, brackets)), default=0)


def _too_deep(text: str | bytes, max_depth: int) -> int | None:
    """The depth of `text` when it exceeds `max_depth`, else None; text with few brackets is not scanned."""
    data = text.encode("utf-8", "surrogatepass") if isinstance(text, str) else text
    if data.count(b"[") + data.count(b"{") <= max_depth:
        return None
    depth = json_depth(data)
    return depth if depth > max_depth else None


def nesting_problem(text: str | bytes, max_depth: int = MAX_JSON_DEPTH) -> str | None:
    """None when JSON `text` nests at most `max_depth` levels, else a one-line problem to report.

    For readers that raise their own error type (a `TraceError` naming the record) before parsing
    `text` themselves. Cheap on ordinary records: text with at most `max_depth` opening brackets
    is not scanned at all.
    """
    depth = _too_deep(text, max_depth)
    return None if depth is None else _problem(depth, max_depth)


def loads_bounded(text: str | bytes, *, where: str, max_depth: int = MAX_JSON_DEPTH,
                  error: Callable[[JsonNestingError], DataError] | None = None, **options: Any) -> Any:  # fmt: skip
    """`json.loads(text, **options)`, refusing text nested deeper than `max_depth` levels.

    Raises `JsonNestingError` (a `DataError`, whose message starts with `where`: a file, and its
    line) instead of ever letting `RecursionError` out, or `error(that JsonNestingError)` for a
    reader with an error type of its own (`lambda e: MemoryFileError(path, "<json>", e.problem)`).
    `json.JSONDecodeError` for text that is not JSON propagates unchanged, for the caller to name (a
    number Python refuses to convert is raised as one too).
    """
    depth = _too_deep(text, max_depth)
    try:
        if depth is not None:
            raise JsonNestingError(where, depth, max_depth)
        try:
            return json.loads(text, **options)
        except RecursionError as err:  # a deep call stack at the caller: still bad data, not a crash
            raise JsonNestingError(where, json_depth(text), max_depth) from err
        except ValueError as err:
            if isinstance(err, json.JSONDecodeError):
                raise
            # Not a syntax error but a value Python will not convert (an integer of more than 4,300
            # digits): raised as the JSONDecodeError every caller already names its file and field for.
            raise json.JSONDecodeError(f"unreadable JSON: {err}", "", 0) from None
    except JsonNestingError as nesting:
        if error is None:
            raise
        raise error(nesting) from nesting
