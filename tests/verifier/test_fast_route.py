"""The fast route decoder and the verifier's route memo give the slow path's verdicts, forgery for forgery.

`verifier.fast_route` restates `schema.records.Route` as msgspec Structs and `verifier.scan` memoises
a route's findings by the bytes its checks read. Neither may change a verdict. These tests hold them
to that three ways:

- the Structs against the model: the same fields in the same order, the same defaults, and the same
  JSON Schema constraints (types, enums, patterns, bounds, required fields, no extra keys);
- one message at a time, over a table of forged route messages and random byte edits of real ones:
  whatever the fast decoder accepts, pydantic (strict) accepts with the same content;
- whole files: forged traces that repeat real routes (so that the memo hits) with one copy's head,
  timings or body forged, checked with the fast path on and off: the same report, finding for finding.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ValidationError

from schema import records
from schema.constants import TOPIC_ROUTE
from schema.container import Container
from tests.verifier import tamper
from tests.verifier.conftest import Traces
from tests.verifier.tamper import Message
from verifier import fast_route, scan
from verifier.results import to_json

Json = dict[str, Any]
PAIRS: list[tuple[Any, type[BaseModel]]] = [(struct, model) for model, struct in fast_route.STRUCTS.items()]


# ---------------------------------------------------------------------------------------------
# The Structs restate the model
# ---------------------------------------------------------------------------------------------


def test_the_fast_path_is_on() -> None:
    # Off (every route through pydantic) when schema.records uses a construct verifier.fast_route cannot restate.
    assert fast_route.ENABLED and len(PAIRS) == 11


@pytest.mark.parametrize(("struct", "model"), PAIRS, ids=[m.__name__ for _, m in PAIRS])
def test_each_struct_has_its_models_fields_and_defaults(struct: Any, model: type[BaseModel]) -> None:
    assert struct.__struct_fields__ == tuple(model.model_fields)
    info = msgspec.inspect.type_info(struct)
    assert isinstance(info, msgspec.inspect.StructType)
    for field in info.fields:
        model_field = model.model_fields[field.name]
        assert field.required == model_field.is_required(), field.name
        if not field.required:
            assert field.default == model_field.default, field.name


def _normal(node: Any, defs: Json) -> Any:
    """A JSON Schema node without its prose, with references resolved by name and enums spelled one way."""
    if isinstance(node, list | tuple):
        return sorted((_normal(n, defs) for n in node), key=lambda n: json.dumps(n, sort_keys=True))
    if not isinstance(node, dict):
        return node
    out = {k: _normal(v, defs) for k, v in node.items() if k not in ("title", "description", "$defs")}
    if "$ref" in out:
        out["$ref"] = out["$ref"].rsplit("/", 1)[-1].removeprefix("Fast")
    if "const" in out:
        out["enum"] = [out.pop("const")]
    if "enum" in out:
        out.pop("type", None)
    if isinstance(out.get("pattern"), str) and out["pattern"].endswith("\\Z"):
        # The Structs end a pattern with `\Z`: Python's `$` would admit a trailing newline, pydantic's does not.
        out["pattern"] = out["pattern"][:-2] + "$"
    if out.get("type") == "object":
        out["required"] = sorted(out.get("required", []))
    return out


def test_the_structs_json_schema_is_the_models() -> None:
    model = records.Route.model_json_schema()
    fast = msgspec.json.schema(fast_route.FastRoute)
    model_defs = model["$defs"]
    fast_defs = {name.removeprefix("Fast"): node for name, node in fast["$defs"].items()}
    assert _normal(fast_defs.pop("Route"), fast_defs) == _normal({k: v for k, v in model.items()}, model_defs)
    assert sorted(fast_defs) == sorted(model_defs)
    for name in model_defs:
        assert _normal(fast_defs[name], fast_defs) == _normal(model_defs[name], model_defs), name


# ---------------------------------------------------------------------------------------------
# One message at a time: what the fast decoder accepts, pydantic accepts, with the same content
# ---------------------------------------------------------------------------------------------


def _slow(data: bytes) -> records.Route | None:
    try:
        return records.Route.model_validate_json(data, strict=True)
    except ValidationError:
        return None


def assert_no_looser(data: bytes) -> None:
    fast = fast_route.decode_route(data)
    if fast is None:
        return
    slow = _slow(data)
    assert slow is not None, f"the fast decoder accepts a route pydantic refuses: {data[:160]!r}"
    assert _typed(json.loads(msgspec.json.encode(fast))) == _typed(json.loads(slow.model_dump_json())), (
        "the two decoders read different routes"
    )


def _typed(value: Any) -> Any:
    """`value` with each scalar paired with its type (so that 1, 1.0 and True differ)."""
    if isinstance(value, dict):
        return {k: _typed(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_typed(v) for v in value]
    return (type(value).__name__, value)


def raw_messages(path: Path) -> list[Message]:
    """Every message of a trace with its bytes as written (`tamper.write_messages` writes bytes as they are)."""
    return [Message(m.topic, m.sequence, m.data) for m in Container(path).messages()]


@pytest.fixture(scope="module")
def route_messages(traces: Traces) -> list[bytes]:
    """Every route message of the honest traces, as written."""
    found = []
    for name in ("strict", "paper", "task_prior", "episode"):
        found += [m.data for m in raw_messages(traces.by_name(name)) if m.topic == TOPIC_ROUTE]
    return [d for d in found if isinstance(d, bytes)]


def _authorized(messages: list[bytes]) -> bytes:
    return next(d for d in messages if b'"state":"authorized"' in d and b'"score":null' not in d)


def _set(path: str, value: Any) -> Callable[[Json], None]:
    def change(d: Json) -> None:
        *parents, last = path.split(".")
        node: Any = d
        for p in parents:
            node = node[int(p)] if isinstance(node, list) else node[p]
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value

    return change


def _drop(name: str) -> Callable[[Json], None]:
    return lambda d: d.pop(name)


# Edits of the parsed message, each written back as compact JSON.
EDITS: dict[str, Callable[[Json], None]] = {
    "seq negative": _set("seq", -1),
    "seq a string": _set("seq", "3"),
    "seq a float": _set("seq", 3.0),
    "seq true": _set("seq", True),
    "kind another": _set("kind", "step"),
    "route_id a number": _set("route_id", 7),
    "route_id null": _set("route_id", None),
    "input_id a list": _set("input_id", ["a"]),
    "label a bool": _set("label", False),
    "admitted 1": _set("admitted", 1),
    "admitted 'true'": _set("admitted", "true"),
    "method unknown": _set("method", "oracle"),
    "state unknown": _set("state", "accepted"),
    "hash upper case": lambda d: d.update(base_prompt_sha256=d["base_prompt_sha256"].upper()),
    "hash short": lambda d: d.update(base_prompt_sha256=d["base_prompt_sha256"][:-1]),
    "hash with a newline": lambda d: d.update(resolved_prompt_sha256=d["resolved_prompt_sha256"] + "\n"),
    "hash with a newline, one short": lambda d: d.update(resolved_prompt_sha256=d["resolved_prompt_sha256"][1:] + "\n"),
    "clip_rank 0": _set("candidates.0.clip_rank", 0),
    "clip_rank 1.0": _set("candidates.0.clip_rank", 1.0),
    "r_obj 2": _set("candidates.0.r_obj", 2),
    "r_obj true": _set("candidates.0.r_obj", True),
    "r_obj 1.0": _set("candidates.0.r_obj", 1.0),
    "similarity a string": _set("candidates.0.similarity", "0.5"),
    "similarity an integer": _set("candidates.0.similarity", 1),
    "similarity huge integer": _set("candidates.0.similarity", 10**400),
    "score huge integer": _set("candidates.0.score", -(10**30)),
    "check rank 0": _set("checks.0.rank", 0),
    "check reasons a string": _set("checks.0.reasons", "object_conflict"),
    "eligible null": _set("checks.0.eligible", None),
    "budget negative": _set("budget.scores", -1),
    "budget huge": _set("budget.scores", 10**25),
    "timings a float": _set("timings.parse_ns", 1.5),
    "timings a string": _set("timings.parse_ns", "}"),
    "timings negative": _set("timings.parse_ns", -5),
    "timings huge": _set("timings.parse_ns", 10**30),
    "margins negative": lambda d: d.update(margins={"retrieval": -0.5}),
    "margins null": _set("margins", None),
    "grounding preamble negative": lambda d: d["grounding"] and d["grounding"].update(preamble=-1),
    "capsule form unknown": lambda d: d["capsule"] and d["capsule"].update(form="free"),
    "capsule fields_from unknown": lambda d: d["capsule"] and d["capsule"].update(fields_from="memory"),
    "capsule an extra key": lambda d: d["capsule"] and d["capsule"].update(note="x"),
    "task issues a tuple of numbers": _set("task.issues", [1]),
    "an extra key": lambda d: d.update(note="hello"),
    "an extra key in a candidate": lambda d: d["candidates"][0].update(extra=1),
    "candidates not a list": _set("candidates", {}),
    "order null": _set("order", None),
    "no route_id": _drop("route_id"),
    "no input_id": _drop("input_id"),
    "no timings": _drop("timings"),
    "no seq (a default)": _drop("seq"),
    "no kind (a default)": _drop("kind"),
    "no appended_text (a default)": lambda d: d.pop("appended_text", None),
    "capsule null": _set("capsule", None),
    "a lone surrogate": _set("instruction", "\ud800"),
    "a string of NULs": _set("instruction", "\x00\x00"),
}


def _edited(data: bytes, change: Callable[[Json], None]) -> bytes:
    d = json.loads(data)
    change(d)
    return json.dumps(d, separators=(",", ":"), ensure_ascii=False).encode("utf-8", "surrogatepass")


# Edits of the bytes themselves (layout, repeated keys, JSON the json module would not write).
RAW: dict[str, Callable[[bytes], bytes]] = {
    "pretty-printed": lambda b: json.dumps(json.loads(b), indent=2).encode(),
    "keys sorted": lambda b: json.dumps(json.loads(b), sort_keys=True).encode(),
    "trailing newline": lambda b: b + b"\n",
    "trailing garbage": lambda b: b + b"x",
    "two objects": lambda b: b + b,
    "a repeated key, last valid": lambda b: b.replace(b'"seq":', b'"seq":"x","seq":', 1),
    "a repeated key, last invalid": lambda b: (
        b.replace(b'"admitted":', b'"admitted":true,"admitted":', 1)
        .replace(b'"admitted":true,"admitted":true', b'"admitted":true,"admitted":5', 1)
        .replace(b'"admitted":true,"admitted":false', b'"admitted":true,"admitted":5', 1)
    ),
    "route_id repeated after the head": lambda b: b.replace(b'"label":', b'"route_id":"other-000009","label":', 1),
    "timings repeated": lambda b: b.replace(b'"label":', b'"timings":{"parse_ns":1},"label":', 1),
    "NaN": lambda b: b.replace(b'"similarity":', b'"similarity":NaN,"x":', 1),
    "Infinity by overflow": lambda b: b.replace(b'"similarity":', b'"similarity":1e400,"x":', 1),
    "an invalid escape": lambda b: b.replace(b'"instruction":"', b'"instruction":"\\x', 1),
    "a raw control byte": lambda b: b.replace(b'"instruction":"', b'"instruction":"\x01', 1),
    "invalid UTF-8": lambda b: b.replace(b'"instruction":"', b'"instruction":"\xff', 1),
    "an escaped lone surrogate": lambda b: b.replace(b'"instruction":"', b'"instruction":"\\ud800', 1),
    "a byte-order mark": lambda b: b"\xef\xbb\xbf" + b,
    "a trailing comma": lambda b: b[:-1] + b",}",
    "truncated": lambda b: b[:-1],
    "empty": lambda b: b"",
    "an array": lambda b: b"[" + b + b"]",
}


@pytest.mark.parametrize("name", list(EDITS))
def test_an_edited_route_is_no_looser_on_the_fast_path(route_messages: list[bytes], name: str) -> None:
    for data in (_authorized(route_messages), route_messages[0], route_messages[-1]):
        assert_no_looser(_edited(data, EDITS[name]))


@pytest.mark.parametrize("name", list(RAW))
def test_a_rewritten_route_is_no_looser_on_the_fast_path(route_messages: list[bytes], name: str) -> None:
    for data in (_authorized(route_messages), route_messages[0]):
        assert_no_looser(RAW[name](data))


def test_every_honest_route_takes_the_fast_path_and_reads_as_pydantic_reads_it(route_messages: list[bytes]) -> None:
    for data in route_messages:
        assert fast_route.decode_route(data) is not None
        assert_no_looser(data)


def test_the_hash_pattern_refuses_a_trailing_newline_that_pythons_dollar_admits(route_messages: list[bytes]) -> None:
    # The one difference found between the regex engines: pydantic's `$` is the end of the text.
    data = _edited(route_messages[0], EDITS["hash with a newline, one short"])
    assert _slow(data) is None and fast_route.decode_route(data) is None


@settings(max_examples=300, deadline=None)
@given(at=st.integers(0, 10**6), byte=st.integers(0, 255), how=st.sampled_from(["set", "insert", "delete"]))
def test_random_byte_edits_are_no_looser_on_the_fast_path(route_messages: list[bytes], at: int, byte: int,
                                                          how: str) -> None:  # fmt: skip
    data = _authorized(route_messages)
    i = at % len(data)
    edit = {"set": data[:i] + bytes([byte]) + data[i + 1 :], "insert": data[:i] + bytes([byte]) + data[i:],
            "delete": data[:i] + data[i + 1 :]}[how]  # fmt: skip
    assert_no_looser(edit)


# ---------------------------------------------------------------------------------------------
# Whole files: the memo and the fast path give the slow path's report
# ---------------------------------------------------------------------------------------------


def _verdicts(path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Json, Json]:
    fast = to_json([scan.check_file(path)])
    with monkeypatch.context() as m:
        m.setattr(fast_route, "ENABLED", False)
        slow = to_json([scan.check_file(path)])
    return fast, slow


def _repeated(messages: list[Message], copies: int) -> list[Message]:
    """The trace with its routes written `copies` times in turn (a route's own bytes each time: the memo hits)."""
    head, routes, end = messages[0], [m for m in messages if m.topic == TOPIC_ROUTE], messages[-1]
    return [head, *(routes * copies), end]


# Forgeries of one message (the second copy of a route: its first copy is in the memo).
HEAD_FORGERIES: dict[str, Callable[[bytes], bytes]] = {
    "unchanged": lambda b: b,
    "seq a string": lambda b: b.replace(b'"seq":', b'"seq":"1","x":', 1),
    "seq huge": lambda b: b.replace(b'"seq":', b'"seq":99999999999999999999999,"x":', 1),
    "seq with a leading zero": lambda b: b.replace(b'"seq":', b'"seq":0', 1),
    "route_id an invalid escape": lambda b: b.replace(b'"route_id":"', b'"route_id":"\\q', 1),
    "route_id a lone surrogate": lambda b: b.replace(b'"route_id":"', b'"route_id":"\\udc00', 1),
    "route_id a raw control byte": lambda b: b.replace(b'"route_id":"', b'"route_id":"\x02', 1),
    "route_id with an escaped quote": lambda b: b.replace(b'"route_id":"', b'"route_id":"\\"', 1),
    "route_id renamed": lambda b: b.replace(b'"route_id":"', b'"route_id":"x', 1),
    "input_id a number": lambda b: b.replace(b'"input_id":', b'"input_id":5,"x":', 1),
    "timings a float": lambda b: b.replace(b'"parse_ns":', b'"parse_ns":0.5,"x":', 1),
    "timings a string with a brace": lambda b: b.replace(b'"parse_ns":', b'"parse_ns":"}","x":', 1),
    "timings an unknown key": lambda b: b.replace(b'"parse_ns":', b'"seq":1,"parse_ns":', 1),
    "timings nested": lambda b: b.replace(b'"parse_ns":', b'"parse_ns":{},"x":', 1),
    "timings other values": lambda b: b.replace(b'"parse_ns":', b'"parse_ns":12345,"x":', 1).replace(
        b',"x":', b',"encode_ns":', 1
    ),
    "route_id repeated after the head": lambda b: b.replace(b'"label":', b'"route_id":"other-000009","label":', 1),
    "seq repeated after the head": lambda b: b.replace(b'"label":', b'"seq":5,"label":', 1),
    "kind repeated after the head": lambda b: b.replace(b'"label":', b'"kind":"step","label":', 1),
    "timings repeated": lambda b: b.replace(b'"label":', b'"timings":{"parse_ns":"x"},"label":', 1),
    "an extra key after the head": lambda b: b.replace(b'"label":', b'"note":1,"label":', 1),
    "the body edited": lambda b: b.replace(b'"admitted":true', b'"admitted":false', 1),
    "trailing whitespace": lambda b: b + b" ",
    "trailing garbage": lambda b: b + b"}",
}


@pytest.mark.parametrize("name", list(HEAD_FORGERIES))
@pytest.mark.parametrize("source", ["strict", "paper", "task_prior"])
def test_a_forged_copy_of_a_memoised_route_gets_the_slow_paths_verdict(traces: Traces, tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch, name: str,
                                                                       source: str) -> None:  # fmt: skip
    messages = _repeated(raw_messages(traces.by_name(source)), 3)
    n_routes = sum(m.topic == TOPIC_ROUTE for m in messages)
    for target in (1 + n_routes // 3, 1 + n_routes // 3 + 1, n_routes):  # copies 2 and 3 of routes in the memo
        forged = list(messages)
        data = forged[target].data
        assert isinstance(data, bytes)
        forged[target] = forged[target]._replace(data=HEAD_FORGERIES[name](data))
        path = tamper.write_messages(tmp_path / f"{name}-{target}.mcap", forged)
        fast, slow = _verdicts(path, monkeypatch)
        assert fast == slow


@pytest.mark.parametrize("source", ["strict", "paper", "task_prior", "episode"])
def test_an_honest_trace_gets_the_same_report_either_way(traces: Traces, monkeypatch: pytest.MonkeyPatch,
                                                         source: str) -> None:  # fmt: skip
    fast, slow = _verdicts(traces.by_name(source), monkeypatch)
    assert fast == slow


def test_the_memo_hits_and_a_repeated_route_is_still_named(traces: Traces, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    messages = _repeated(raw_messages(traces.strict), 2)
    path = tamper.write_messages(tmp_path / "twice.mcap", messages)
    hits = []
    real_head_valid = fast_route.head_valid

    def counting(head: bytes) -> tuple[int, str] | None:
        hits.append(head)
        return real_head_valid(head)

    monkeypatch.setattr(fast_route, "head_valid", counting)
    fast, slow = _verdicts(path, monkeypatch)
    n_routes = sum(m.topic == TOPIC_ROUTE for m in messages)
    # Every second copy hits (and a first copy whose checked bytes repeat an earlier route of the trace).
    assert len(hits) >= n_routes // 2, "the second copy of each route should be a memo hit"
    assert fast == slow
    s1 = fast["files"][0]["properties"]["S1"]
    assert s1["violations"] >= n_routes // 2 and any("logged twice" in o["reason"] for o in s1["offenders"])
