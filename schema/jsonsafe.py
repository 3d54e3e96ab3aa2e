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

`loads_bounded` also refuses a string or key holding a lone surrogate: JSON may escape one
(`"\ud800"`, legal JSON text, not a Unicode string), and every later step that hashes or writes
the text as UTF-8 would fail on it with `UnicodeEncodeError`, a traceback. `JsonSurrogateError`
names the field (`entries.0.hint`, as pydantic paths read) and the code point.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from itertools import accumulate
from typing import Any

from schema.errors import DataError

__all__ = [
    "MAX_JSON_DEPTH",
    "JsonInputError",
    "JsonNestingError",
    "JsonSurrogateError",
    "json_depth",
    "lone_surrogate",
    "loads_bounded",
    "nesting_problem",
]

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


class JsonInputError(DataError):
    """JSON text `loads_bounded` refuses (bad data, exit 2): `where` (file, line), `field`, `problem`."""

    where: str
    field: str
    problem: str


class JsonNestingError(JsonInputError):
    """JSON text nests arrays and objects deeper than the reader accepts (bad data, exit 2)."""

    def __init__(self, where: str, depth: int, limit: int) -> None:
        self.where, self.depth, self.limit, self.field = where, depth, limit, "<json>"
        self.problem = _problem(depth, limit)
        super().__init__(f"{where}: {self.problem}")


class JsonSurrogateError(JsonInputError):
    """A JSON string or key holds a lone surrogate (`"\\ud800"`): not text UTF-8 can encode (exit 2)."""

    def __init__(self, where: str, field: str, code_point: int) -> None:
        self.where, self.field, self.code_point = where, field, code_point
        self.problem = f"contains an unpaired surrogate U+{code_point:04X}"
        super().__init__(f"{where}: field '{field}': {self.problem}")


class JsonByteOrderMarkError(JsonInputError):
    """JSON text that starts with a UTF-8 byte-order mark, which JSON forbids (bad data, exit 2)."""

    def __init__(self, where: str) -> None:
        self.where, self.field = where, "<file>"
        self.problem = "starts with a UTF-8 byte-order mark (U+FEFF), which JSON does not allow: save it without one"
        super().__init__(f"{where}: {self.problem}")


# Where a lone surrogate may hide: a \uD800-\uDFFF escape, a surrogate character (text), its UTF-8-style bytes.
_MAYBE_SURROGATE_TEXT = re.compile("\\\\u[dD][89a-fA-F]|[\ud800-\udfff]")
_MAYBE_SURROGATE_BYTES = re.compile(rb"\\u[dD][89a-fA-F]|\xed[\xa0-\xbf]")
_SURROGATE = re.compile("[\ud800-\udfff]")


def lone_surrogate(value: Any) -> tuple[str, str] | None:
    """(field path, character) of the first string or key in parsed JSON `value` holding a lone
    surrogate (path parts joined by dots, list positions as numbers; `<root>` for a bare string), else None."""
    stack: list[tuple[tuple[str, ...], Any]] = [((), value)]
    while stack:
        path, item = stack.pop()
        if isinstance(item, str):
            found = None if item.isascii() else _SURROGATE.search(item)
            if found:
                return ".".join(path) or "<root>", found.group()
        elif isinstance(item, dict):
            for key in reversed(list(item)):
                bad = None if key.isascii() else _SURROGATE.search(key)
                if bad:
                    return ".".join((*path, key.encode("utf-8", "backslashreplace").decode())), bad.group()
                stack.append(((*path, key), item[key]))
        elif isinstance(item, list):
            stack.extend(((*path, str(i)), v) for i, v in reversed(list(enumerate(item))))
    return None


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
                  error: Callable[[JsonInputError], DataError] | None = None, **options: Any) -> Any:  # fmt: skip
    """`json.loads(text, **options)`, refusing text nested deeper than `max_depth` levels.

    Raises `JsonNestingError` (a `DataError`, whose message starts with `where`: a file, and its
    line) instead of ever letting `RecursionError` out, or `error(that JsonNestingError)` for a
    reader with an error type of its own (`lambda e: MemoryFileError(path, e.field, e.problem)`).
    A string or key holding a lone surrogate raises `JsonSurrogateError` naming the field (through
    `error` too); text without a surrogate escape is not searched.
    Text that starts with a byte-order mark raises `JsonByteOrderMarkError` (through `error` too).
    `json.JSONDecodeError` for other text that is not JSON propagates unchanged, for the caller to name (a
    number Python refuses to convert is raised as one too).
    """
    depth = _too_deep(text, max_depth)
    try:
        if depth is not None:
            raise JsonNestingError(where, depth, max_depth)
        try:
            value = json.loads(text, **options)
        except RecursionError as err:  # a deep call stack at the caller: still bad data, not a crash
            raise JsonNestingError(where, json_depth(text), max_depth) from err
        except ValueError as err:
            if isinstance(err, json.JSONDecodeError):
                if err.pos == 0 and err.msg.startswith("Unexpected UTF-8 BOM"):
                    raise JsonByteOrderMarkError(where) from None
                raise
            # Not a syntax error but a value Python will not convert (an integer of more than 4,300
            # digits): raised as the JSONDecodeError every caller already names its file and field for.
            raise json.JSONDecodeError(f"unreadable JSON: {err}", "", 0) from None
        maybe = _MAYBE_SURROGATE_TEXT if isinstance(text, str) else _MAYBE_SURROGATE_BYTES
        found = lone_surrogate(value) if maybe.search(text) else None  # type: ignore[arg-type]
        if found is not None:
            raise JsonSurrogateError(where, found[0], ord(found[1]))
        return value
    except JsonInputError as refused:
        if error is None:
            raise
        raise error(refused) from refused
