"""schema.jsonsafe: the nesting scan agrees with the parser, and deep JSON is a DataError, never a RecursionError."""

from __future__ import annotations

import json
import re

import pytest

from schema.errors import DataError, MemoryFileError
from schema.jsonsafe import (
    MAX_JSON_DEPTH,
    JsonNestingError,
    JsonSurrogateError,
    json_depth,
    loads_bounded,
    lone_surrogate,
    nesting_problem,
)

# (name, JSON text, its nesting depth): brackets inside strings, escaped quotes and backslashes,
# non-ASCII text and lone surrogates must not fool the scan.
DEPTHS = [
    ("scalar", "1", 0),
    ("string-of-brackets", '"[[[[{{"', 0),
    ("empty-array", "[]", 1),
    ("object-in-array", '[{"a": [1, 2]}]', 3),
    ("brackets-in-a-value", '{"a": "[[[[", "b": [["]]]]"]]}', 3),
    ("escaped-quote", r'["\"[[[", [[]]]', 3),
    ("escaped-backslash-before-quote", r'["\\", [[]]]', 3),
    ("unicode", '{"é": ["ü", {"ß": []}]}', 4),
    ("surrogate-escape", r'["\ud800[", []]', 2),
    ("siblings", "[[], [], [[]]]", 3),
]


@pytest.mark.parametrize(("text", "depth"), [c[1:] for c in DEPTHS], ids=[c[0] for c in DEPTHS])
def test_json_depth(text: str, depth: int) -> None:
    assert json_depth(text) == depth
    assert json_depth(text.encode("utf-8", "surrogatepass")) == depth
    json.loads(text)  # every case is valid JSON


def test_json_depth_of_real_records_matches_a_recursive_count() -> None:
    def depth(value: object) -> int:
        if isinstance(value, dict):
            return 1 + max((depth(v) for v in value.values()), default=0)
        if isinstance(value, list):
            return 1 + max((depth(v) for v in value), default=0)
        return 0

    value = {"a": [{"b": "x]y", "c": [[1, {"d": '\\"['}]]}, []], "e": {"f": {"g": ["\u2028"]}}}
    for text in (json.dumps(value), json.dumps(value, ensure_ascii=False), json.dumps(value, indent=2)):
        assert json_depth(text) == depth(value) == 6


@pytest.mark.parametrize("depth", [10, MAX_JSON_DEPTH, MAX_JSON_DEPTH + 1, 100_000, 1_000_000])
def test_loads_bounded_reads_up_to_the_limit_and_refuses_beyond(depth: int) -> None:
    text = "[" * depth + "]" * depth
    if depth <= MAX_JSON_DEPTH:
        assert nesting_problem(text) is None
        value = loads_bounded(text, where="x.json")
        for _ in range(depth - 1):
            value = value[0]
        assert value == []
        return
    assert nesting_problem(text) == f"JSON nested {depth} levels deep, expected at most {MAX_JSON_DEPTH}"
    with pytest.raises(JsonNestingError) as caught:
        loads_bounded(text, where="x.jsonl:7")
    err = caught.value
    assert isinstance(err, DataError)
    assert str(err) == f"x.jsonl:7: JSON nested {depth} levels deep, expected at most {MAX_JSON_DEPTH}"
    assert (err.where, err.depth, err.limit) == ("x.jsonl:7", depth, MAX_JSON_DEPTH)


def test_loads_bounded_raises_the_callers_error_type() -> None:
    text = '{"entries": ' + "[" * 500 + "]" * 500 + "}"
    with pytest.raises(MemoryFileError) as caught:
        loads_bounded(text, where="m.json", error=lambda e: MemoryFileError(e.where, "<json>", e.problem))
    expected = f"m.json: field '<json>': JSON nested 501 levels deep, expected at most {MAX_JSON_DEPTH}"
    assert str(caught.value) == expected
    assert isinstance(caught.value.__cause__, JsonNestingError)


def test_loads_bounded_passes_options_and_decode_errors_through() -> None:
    found: list[str] = []
    assert loads_bounded(b'[NaN, {"a": 1}]', where="x", parse_constant=found.append) == [None, {"a": 1}]
    assert found == ["NaN"]
    with pytest.raises(json.JSONDecodeError):
        loads_bounded('{"a": ', where="x")


def test_a_recursion_error_of_the_parser_is_still_a_nesting_error(monkeypatch: pytest.MonkeyPatch) -> None:
    def deep_stack(*_: object, **__: object) -> object:
        raise RecursionError("maximum recursion depth exceeded while decoding a JSON array")

    monkeypatch.setattr(json, "loads", deep_stack)
    with pytest.raises(JsonNestingError, match=r"^x\.json: JSON nested 3 levels deep"):
        loads_bounded("[[[]]]", where="x.json")


@pytest.mark.parametrize(
    ("text", "field", "point"),
    [
        ('{"entries": [{"hint": "ok"}, {"hint": "x \\ud800"}]}', "entries.1.hint", "D800"),
        ('{"description": "\\uDFFF"}', "description", "DFFF"),
        ('["\\ud83d"]', "0", "D83D"),  # a high surrogate with no low one after it
        ('"\\udc00\\ud800"', "<root>", "DC00"),  # a pair in the wrong order is two lone surrogates
        (b'{"k": {"a\\ud800b": 1}}', "k.a\\ud800b", "D800"),  # a key, from bytes
    ],
)
def test_loads_bounded_refuses_a_lone_surrogate_naming_the_field(text: str | bytes, field: str, point: str) -> None:
    with pytest.raises(JsonSurrogateError) as caught:
        loads_bounded(text, where="m.json")
    err = caught.value
    assert isinstance(err, DataError) and (err.where, err.field) == ("m.json", field)
    assert str(err) == f"m.json: field '{field}': contains an unpaired surrogate U+{point}"
    with pytest.raises(MemoryFileError, match=rf"^m\.json: field '{re.escape(field)}': contains an unpaired"):
        loads_bounded(text, where="m.json", error=lambda e: MemoryFileError(e.where, e.field, e.problem))


def test_loads_bounded_keeps_pairs_and_escaped_backslashes() -> None:
    assert loads_bounded('{"a": "\\ud83d\\ude00"}', where="x") == {"a": "\U0001f600"}
    assert loads_bounded('["\\\\ud800"]', where="x") == ["\\ud800"]  # a backslash, then the letters: no escape
    assert lone_surrogate({"a": ["ok", {"b": "\ud800"}]}) == ("a.1.b", "\ud800")
    assert lone_surrogate({"a": "fine", "b": [1, 2.5, None, True]}) is None


def test_text_that_starts_with_a_byte_order_mark_is_named_as_such() -> None:
    # json.loads says only "Unexpected UTF-8 BOM", which readers reported as "not valid JSON at line 1 column 1".
    from schema.jsonsafe import JsonByteOrderMarkError

    with pytest.raises(JsonByteOrderMarkError, match=r"^memory\.json: starts with a UTF-8 byte-order mark"):
        loads_bounded('\ufeff{"entries": []}', where="memory.json")
    assert loads_bounded('{"entries": []}', where="memory.json") == {"entries": []}
