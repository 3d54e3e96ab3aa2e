"""A fast, exact decoder for the hot record of a trace: the Route message, as msgspec Structs.

`schema.records.Route` (pydantic, strict) stays the definition of a valid route. This module
restates it as frozen msgspec Structs, generated from the models at import (`_struct`), that accept
a subset of what the pydantic model accepts (every type strict, unknown fields refused, the same
bounds and patterns, NaN and infinities refused, the last of a repeated key kept as pydantic keeps
it), so that `verifier.scan` parses a well-formed route once, in C, instead of through pydantic. A
construct the generator does not know (a validator of a model's own, an alias, a pattern beyond
plain characters and classes) turns the fast path off (`ENABLED`), and pydantic reads every route.
Anything the Structs refuse goes to pydantic, which either accepts it (a form the Structs do not
take) or names the problem exactly as before: a route's S1 verdict never depends on which path read
it.

The Structs carry the model's field names, so the property checks (written against `Route`) read
them unchanged. `tests/verifier/test_fast_route.py` holds both definitions against each other:
the same fields, defaults and constraints, and the same verdict on a table of forged messages.

`split` cuts a route message into the fields no check reads (`kind`, `seq`, `route_id`, `input_id`,
`timings`: the head) and the rest (the key). Equal keys mean equal checks, so `verifier.scan`
memoises a route's findings by key; on a hit it validates the head alone, since the rest of the
message is byte for byte one the decoder has already accepted.
"""

from __future__ import annotations

import re
import types
from collections.abc import Sequence
from typing import Annotated, Any, Literal, NamedTuple, Union, cast, get_args, get_origin

import annotated_types
import msgspec
from pydantic import BaseModel, BeforeValidator

from schema.records import Route as RouteModel


class Unsupported(TypeError):
    """A model construct the generator does not restate exactly: the fast path stays off."""


# pydantic's pattern is a Rust regex searched in the text; the generator takes only patterns whose
# meaning is the same in Python's `re` once a final `$` (end of text in Rust, end or before a final
# newline in Python) is written `\Z`.
_PLAIN_PATTERN = re.compile(r"^\^?[A-Za-z0-9_\[\]{},*+?-]*\$?$")
_BOUNDS = {annotated_types.Ge: "ge", annotated_types.Gt: "gt", annotated_types.Le: "le", annotated_types.Lt: "lt",
           annotated_types.MinLen: "min_length", annotated_types.MaxLen: "max_length"}  # fmt: skip


def _refuses_booleans(rule: object) -> bool:
    """`schema.record_types.NotBoolean`: msgspec's integers and integer literals refuse booleans already."""
    func = getattr(rule, "func", None)
    return (isinstance(rule, BeforeValidator) and getattr(func, "__name__", "") == "_not_a_boolean"
            and getattr(func, "__module__", "") == "schema.record_types")  # fmt: skip


def _constrained(kind: Any, rules: Sequence[object], made: dict[type[BaseModel], Any]) -> Any:
    """`kind` under pydantic's constraint objects `rules`, as a msgspec type."""
    meta: dict[str, Any] = {}
    for rule in rules:
        name = _BOUNDS.get(type(rule))
        if name is not None:
            meta[name] = getattr(rule, name)
        elif type(rule).__name__ == "_PydanticGeneralMetadata" and set(vars(rule)) == {"pattern"}:
            pattern = vars(rule)["pattern"]
            if not isinstance(pattern, str) or not _PLAIN_PATTERN.match(pattern):
                raise Unsupported(f"pattern {pattern!r}")
            meta["pattern"] = pattern[:-1] + "\\Z" if pattern.endswith("$") else pattern
        elif not _refuses_booleans(rule):
            raise Unsupported(f"constraint {rule!r}")
    if meta and get_origin(kind) in (Union, types.UnionType):
        # pydantic applies a field's constraints to the members of `X | None` that are not None.
        return Union[tuple(a if a is type(None) else _constrained(a, rules, made) for a in get_args(kind))]  # noqa: UP007
    base = _type(kind, made)
    return Annotated[base, msgspec.Meta(**meta)] if meta else base


def _type(kind: Any, made: dict[type[BaseModel], Any]) -> Any:
    """A pydantic field type as msgspec decodes it with the same strictness (`Unsupported` otherwise)."""
    origin, args = get_origin(kind), get_args(kind)
    if origin is Annotated:
        return _constrained(args[0], args[1:], made)
    if kind in (str, int, float, bool, type(None)):
        return kind
    if origin is Literal and all(type(a) in (str, int) for a in args):
        return kind
    if origin in (Union, types.UnionType):
        return Union[tuple(_type(a, made) for a in args)]  # noqa: UP007 (built at run time)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        return tuple[_type(args[0], made), ...]  # type: ignore[misc]
    if isinstance(kind, type) and issubclass(kind, BaseModel):
        return _struct(kind, made)
    raise Unsupported(f"type {kind!r}")


def _struct(model: type[BaseModel], made: dict[type[BaseModel], Any]) -> Any:
    """The frozen Struct restating `model`: its fields in order, types, constraints and defaults."""
    if model in made:
        return made[model]
    decorators = model.__pydantic_decorators__
    own = (decorators.model_validators, decorators.field_validators, decorators.validators, decorators.root_validators)
    if any(own):
        raise Unsupported(f"{model.__name__} has validators of its own")
    config = model.model_config
    if config.get("extra") != "forbid" or config.get("allow_inf_nan", True) or config.get("strict") is False:
        raise Unsupported(f"{model.__name__}'s configuration")
    fields: list[tuple[str, Any] | tuple[str, Any, Any]] = []
    for name, info in model.model_fields.items():
        if info.alias not in (None, name) or info.validation_alias not in (None, name):
            raise Unsupported(f"{model.__name__}.{name} has an alias")
        kind = _constrained(info.annotation, info.metadata, made)
        if info.is_required():
            fields.append((name, kind))
        elif info.default_factory is None and isinstance(info.default, str | int | float | bool | tuple | None):
            fields.append((name, kind, info.default))
        else:
            raise Unsupported(f"{model.__name__}.{name}'s default")
    struct = msgspec.defstruct(f"Fast{model.__name__}", fields, frozen=True, forbid_unknown_fields=True, gc=False,
                               kw_only=True)  # fmt: skip
    made[model] = struct
    return struct


def _generate() -> tuple[dict[type[BaseModel], Any], Any]:
    """Every Struct of the route, and the head's (None, None: some construct is not restated exactly)."""
    made: dict[type[BaseModel], Any] = {}
    try:
        _struct(RouteModel, made)
        head_fields: list[Any] = [
            (name, _constrained(info.annotation, info.metadata, made), *(() if info.is_required() else (info.default,)))
            for name, info in RouteModel.model_fields.items() if name in HEAD_FIELDS
        ]  # fmt: skip
        head = msgspec.defstruct("FastRouteHead", head_fields, frozen=True, forbid_unknown_fields=True, kw_only=True)
        msgspec.json.Decoder(made[RouteModel])  # a type msgspec cannot decode raises here
    except (Unsupported, TypeError):
        return {}, None
    return made, head


# The fields no check reads: on a memo hit the verifier validates them alone (`split`).
HEAD_FIELDS = ("kind", "seq", "route_id", "input_id", "timings")
STRUCTS, _HEAD = _generate()
# False when `schema.records.Route` uses a construct the generator does not restate: pydantic reads every route.
ENABLED = bool(STRUCTS)
FastRoute: Any = STRUCTS.get(RouteModel)
# The memo cuts the timings object at its first "}": it must hold only integers.
_TIMINGS_FLAT = ENABLED and all(
    get_origin(f.annotation) is None and f.annotation is int
    for f in RouteModel.model_fields["timings"].annotation.model_fields.values()  # type: ignore[union-attr]
)


_DECODER = msgspec.json.Decoder(FastRoute) if ENABLED else None
# What the decoders raise on a message they refuse (invalid UTF-8 in a string is a UnicodeDecodeError).
_REFUSED = (msgspec.MsgspecError, ValueError, RecursionError)
_HEAD_DECODER = msgspec.json.Decoder(_HEAD) if ENABLED else None
# The writer's layout: kind, seq, route_id and input_id first (JSON strings: up to the first unescaped quote).
_STRING = rb'"[^"\\]*(?:\\.[^"\\]*)*"'
_PREFIX = re.compile(rb'\{"kind":"route","seq":(?:0|[1-9][0-9]*),"route_id":' + _STRING + rb',"input_id":(?:null|'
                     + _STRING + rb'),', re.DOTALL)  # fmt: skip
_TIMINGS = b',"timings":{'
# Keys that must not appear again after the prefix: a repeated key's last value is the one that counts.
# A \u escape of a printable ASCII character (U+0020 to U+007F), which the writer never writes.
_ASCII_ESCAPE = re.compile(rb"\\u00[2-7][0-9a-fA-F]")
_HEAD_KEYS = (b'"kind"', b'"seq"', b'"route_id"', b'"input_id"', b'"timings"')


class Split(NamedTuple):
    """A route message cut into what its checks read (`key`) and what they do not (`head`)."""

    # Canonical JSON of kind, seq, route_id, input_id and timings: validated on its own on a memo hit.
    head: bytes
    # The message without those fields: equal keys give equal checks.
    key: bytes


def split(data: bytes) -> Split | None:
    """`data` cut into head and key, or None when its layout is not the writer's (then no memo).

    The cut is cheap; whether a key may be memoised at all is `memoisable`'s to say (once per key).
    """
    match = _PREFIX.match(data)
    if match is None:
        return None
    rest = match.end()
    # The last `,"timings":{` (the writer puts timings near the end; found from there, not through the ~4 kB
    # before it). A memoisable key holds no `"timings"`: then the message has one, and first is last.
    at = data.rfind(_TIMINGS, rest)
    if at < 0:
        return None
    # Timings holds only integers (both decoders check it), so its first "}" closes it.
    close = data.find(b"}", at)
    if close < 0:
        return None
    head = data[:rest] + data[at + 1 : close + 1] + b"}"
    # The cut's position is part of the key, so two messages with equal keys differ only in the head.
    key = b"%d\x00%s%s" % (at - rest, data[rest:at], data[close + 1 :])
    return Split(head, key)


def memoisable(key: bytes) -> bool:
    """Whether every field a check reads takes its value from `key` alone, whatever head joins it.

    JSON strings escape every quote, so `"timings"` and the head's keys can appear in a message only
    as JSON tokens; with none of them in the key, the head cannot override a checked field (nor the
    key a head field: a repeated key's last value is the one that counts), and the one timings object
    is the one cut out. A head's own extra keys are refused by `head_valid`. A key with a `\\u`
    escape of a printable ASCII character is never memoised: such an escape can spell a head key
    without its bytes (`"r\\u006fute_id"`, which every JSON parser reads as `route_id`), and the
    writer never writes one (it escapes quotes, backslashes and control characters only).
    """
    return _TIMINGS_FLAT and _ASCII_ESCAPE.search(key) is None and all(key.find(k) < 0 for k in _HEAD_KEYS)


def head_valid(head: bytes) -> tuple[int, str] | None:
    """(seq, route_id) of a head that validates as the Route's fields do, else None (decode it whole)."""
    if _HEAD_DECODER is None:
        return None
    try:
        found = _HEAD_DECODER.decode(head)
    except _REFUSED:
        return None
    return found.seq, found.route_id


def decode_route(data: bytes) -> RouteModel | None:
    """The route in `data` when the Structs accept it (typed as the model it restates), else None.

    None means "ask pydantic": the message may still be a valid route in a form the Structs do not
    take, or it is invalid and pydantic names the field.
    """
    if _DECODER is None:
        return None
    try:
        route = _DECODER.decode(data)
    except _REFUSED:
        return None
    # The checks read only attributes, which the Struct has under the model's names and types.
    return cast(RouteModel, route)
