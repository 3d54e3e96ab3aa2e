"""Corrupt exactly one thing in a real trace, writing a new file.

Message-level mutations read the raw messages of a trace (`iter_trace(validate=False)`), edit one
JSON object (or drop, repeat or move one message) and write a new MCAP with the real `mcap`
writer, the town schemas (`schema.export`), profile and encodings, one zstd chunk per message as
the `TraceWriter` does; every message keeps its `seq` and its MCAP sequence unless the mutation is
about them. Byte-level mutations (`truncate`, `flip_bit`) work on the file's bytes.

Every mutation is `fn(src, dst, pick=0) -> Tamper`: `pick` chooses the target among the records
the mutation applies to (modulo their number) and, for byte-level ones, the byte and the bit, so
that hypothesis can draw arbitrary single mutations. It raises `NoTargetError` when the trace has
nothing the mutation applies to. The returned `route_id` is the id the verifier must name among
the offenders of `property_id` (None when no route can be named: a lost header, damaged bytes).
"""

from __future__ import annotations

import copy
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from schema.constants import (
    MCAP_PROFILE,
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    TOPIC_BY_KIND,
    TOPIC_END,
    TOPIC_EPISODE,
    TOPIC_ROUTE,
    TOPIC_RUN,
    TOPIC_STEP,
)
from schema.export import record_json_schema, schema_name
from schema.hashing import sha256_text
from schema.io import iter_trace

Json = dict[str, Any]
OFT_PREFIX = "In: What action should the robot take to "
# Chunk record layout before the compressed records (MCAP spec): opcode, record length, start time,
# end time, uncompressed size, uncompressed CRC; then the compression string and the records length.
_CHUNK_FIXED = 1 + 8 + 8 + 8 + 8 + 4


class Tamper(NamedTuple):
    """What a mutation did: the new file, the route the verifier must name, the property that must fire."""

    path: Path
    route_id: str | None
    property_id: str


class NoTargetError(LookupError):
    """The trace holds no record the mutation applies to."""


class Message(NamedTuple):
    """One message to write: topic, MCAP sequence, JSON object (or raw bytes, for unparseable payloads)."""

    topic: str
    seq: int
    data: Json | bytes


def _json_bytes(value: Any) -> bytes:
    return json.dumps(value, ensure_ascii=False, separators=(",", ":"), allow_nan=False).encode("utf-8")


def read_messages(src: Path) -> list[Message]:
    """Every message of a readable trace, in file order."""
    return [Message(m.topic, m.seq, m.data) for m in iter_trace(src, validate=False)]


def write_messages(dst: Path, messages: list[Message], *, profile: str = MCAP_PROFILE) -> Path:
    """An MCAP file of `messages`, with the town schemas and channels (other topics get a schema-less channel)."""
    with open(dst, "wb") as handle:
        writer = Writer(handle, compression=CompressionType.ZSTD, enable_data_crcs=True)
        writer.start(profile=profile, library="town tests/verifier/tamper")
        channels: dict[str, int] = {}
        for kind, topic in TOPIC_BY_KIND.items():
            schema = _json_bytes(record_json_schema(kind))
            schema_id = writer.register_schema(schema_name(kind), SCHEMA_ENCODING, schema)
            channels[topic] = writer.register_channel(topic, MESSAGE_ENCODING, schema_id)
        for position, message in enumerate(messages):
            if message.topic not in channels:
                channels[message.topic] = writer.register_channel(message.topic, MESSAGE_ENCODING, 0)
            data = message.data if isinstance(message.data, bytes) else _json_bytes(message.data)
            time_ns = 1_700_000_000_000_000_000 + position
            writer.add_message(channels[message.topic], log_time=time_ns, data=data, publish_time=time_ns,
                               sequence=message.seq)  # fmt: skip
            writer.flush()  # type: ignore[no-untyped-call]
        writer.finish()  # type: ignore[no-untyped-call]
    return dst


def rewrite(src: Path, dst: Path) -> Path:
    """The trace rewritten message by message without any change (the control for every mutation)."""
    return write_messages(dst, read_messages(src))


# ---------------------------------------------------------------------------------------------
# Target selection
# ---------------------------------------------------------------------------------------------


def _indexes(messages: list[Message], topic: str, where: Callable[[Json], bool] = lambda d: True) -> list[int]:
    return [i for i, m in enumerate(messages) if m.topic == topic and isinstance(m.data, dict) and where(m.data)]


def _choose(found: list[int], pick: int, what: str) -> int:
    if not found:
        raise NoTargetError(f"no {what} in the trace")
    return found[pick % len(found)]


def _edit(src: Path, dst: Path, pick: int, topic: str, what: str, where: Callable[[Json], bool],
          change: Callable[[Json, int], None], prop: str) -> Tamper:  # fmt: skip
    """Apply `change(data, pick)` to one message chosen among those matching `where`."""
    messages = read_messages(src)
    i = _choose(_indexes(messages, topic, where), pick, what)
    data = copy.deepcopy(messages[i].data)
    assert isinstance(data, dict)
    change(data, pick)
    messages[i] = messages[i]._replace(data=data)
    return Tamper(write_messages(dst, messages), data.get("route_id"), prop)


def _header(src: Path) -> Json:
    first = next(iter_trace(src, validate=False))
    assert first.topic == TOPIC_RUN
    return first.data


def _state(state: str) -> Callable[[Json], bool]:
    return lambda d: d["state"] == state


def _flip_case(text: str, pick: int) -> str:
    """`text` with one ASCII letter's case flipped (a one-byte, one-bit change of its UTF-8)."""
    letters = [i for i, c in enumerate(text) if c.isascii() and c.isalpha()]
    if not letters:
        raise NoTargetError(f"no ASCII letter in {text!r}")
    at = letters[pick % len(letters)]
    return text[:at] + text[at].swapcase() + text[at + 1 :]


def _other_hex(digest: str, pick: int) -> str:
    at = pick % len(digest)
    return digest[:at] + ("0" if digest[at] != "0" else "1") + digest[at + 1 :]


def _set_prompt(d: Json, instruction: str) -> None:
    """Make a route's resolved instruction `instruction`, with prompt and hashes consistent.

    The prompt is rendered with openvla-oft, the renderer of every trace these mutations are used on.
    """
    d["resolved_instruction"] = instruction
    d["resolved_instruction_sha256"] = sha256_text(instruction)
    d["resolved_prompt"] = OFT_PREFIX + instruction.lower() + "?\nOut:"
    d["resolved_prompt_sha256"] = sha256_text(d["resolved_prompt"])


# ---------------------------------------------------------------------------------------------
# Route mutations
# ---------------------------------------------------------------------------------------------


def rejected_prompt_byte(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """One byte of a rejected route's p* changed, its logged hash kept (I1 fires, and H1)."""

    def change(d: Json, pick: int) -> None:
        d["resolved_prompt"] = _flip_case(d["resolved_prompt"], pick)

    return _edit(src, dst, pick, TOPIC_ROUTE, "rejected route", _state("rejected"), change, "I1")


def rejected_prompt_byte_rehashed(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """One byte of a rejected route's p* changed and its hash fixed: only I1 can see it."""

    def change(d: Json, pick: int) -> None:
        d["resolved_prompt"] = _flip_case(d["resolved_prompt"], pick)
        d["resolved_prompt_sha256"] = sha256_text(d["resolved_prompt"])

    return _edit(src, dst, pick, TOPIC_ROUTE, "rejected route", _state("rejected"), change, "I1")


def hash_(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """One logged SHA-256 (which one depends on `pick`) differs from the hash of its bytes (H1)."""
    fields = ("base_prompt_sha256", "resolved_instruction_sha256", "resolved_prompt_sha256")

    def change(d: Json, pick: int) -> None:
        name = fields[pick % len(fields)]
        d[name] = _other_hex(d[name], pick)

    return _edit(src, dst, pick, TOPIC_ROUTE, "route", lambda d: True, change, "H1")


def third_check(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """A third Check appended to a rejected town route, budget.checks bumped to 3 (I3: above the bound)."""

    def change(d: Json, pick: int) -> None:
        entry = d["order"][2]
        c = next(c for c in d["candidates"] if c["entry_id"] == entry)
        reasons = [r for flag, r in ((c["r_obj"], "object_conflict"), (c["r_tgt"], "target_conflict")) if flag]
        reasons = reasons or ["signature_mismatch"]
        d["checks"].append({"rank": 3, "entry_id": entry, "eligible": False, "reasons": reasons})
        d["budget"]["checks"] = 3

    def where(d: Json) -> bool:
        return d["method"] == "town" and d["state"] == "rejected" and len(d["order"]) >= 3

    return _edit(src, dst, pick, TOPIC_ROUTE, "rejected town route with 3 candidates", where, change, "I3")


def second_retrieval(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """budget.retrievals = 2 on an admitted route (I3)."""

    def change(d: Json, pick: int) -> None:
        d["budget"]["retrievals"] = 2

    return _edit(src, dst, pick, TOPIC_ROUTE, "admitted route", lambda d: d["admitted"], change, "I3")


def score(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """One candidate's score moved by 0.5 (C2: it no longer recomputes from its components)."""

    def change(d: Json, pick: int) -> None:
        c = d["candidates"][pick % len(d["candidates"])]
        c["score"] += 0.5 if pick % 2 == 0 else -0.5

    where = lambda d: any(c["score"] is not None for c in d["candidates"])  # noqa: E731
    return _edit(src, dst, pick, TOPIC_ROUTE, "scored route", where, change, "C2")


def swap_order(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """Two entries of `order` swapped on a route with at least 2 candidates (C2)."""

    def change(d: Json, pick: int) -> None:
        order, n = d["order"], len(d["order"])
        i = pick % n
        j = (i + 1 + (pick // n) % (n - 1)) % n
        order[i], order[j] = order[j], order[i]

    return _edit(src, dst, pick, TOPIC_ROUTE, "route with 2 candidates", lambda d: len(d["order"]) >= 2, change, "C2")


def authorize_changes_task(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """A strict authorized capsule edited to another object, text, prompt, hashes and signatures consistent.

    The route now commands a different object than the instruction names: under strict W1 (a
    violation there) must fire, and C3, since the capsule claims task fields that are not the task's;
    under paper C3, since the capsule's fields are not its accepted context's.
    """

    def change(d: Json, pick: int) -> None:
        cap = d["capsule"]
        new_obj = "wine bottle" if cap["object"] != "wine bottle" else "ketchup"
        cap["object"] = new_obj
        cap["text"] = f"put the {new_obj} {cap['relation']} the {cap['target']}"
        cap["signature"] = {**cap["signature"], "obj": new_obj}
        d["resolved_signature"] = cap["signature"]
        d["signature_preserved"] = False
        _set_prompt(d, cap["text"])

    where = lambda d: d["state"] == "authorized" and d["capsule"] is not None  # noqa: E731
    # paper allows a capsule to change the task (W1 is a warning there), not to disown its context.
    prop = "W1" if _header(src)["profile"] == "strict" else "C3"
    return _edit(src, dst, pick, TOPIC_ROUTE, "authorized capsule route", where, change, prop)


def prompt_leak(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """Memory text appended to an authorized capsule's u* (prompt and hashes consistent): C3 (and W1)."""

    def change(d: Json, pick: int) -> None:
        _set_prompt(d, d["capsule"]["text"] + " and then open the top drawer")

    where = lambda d: d["state"] == "authorized" and d["capsule"] is not None  # noqa: E731
    return _edit(src, dst, pick, TOPIC_ROUTE, "authorized capsule route", where, change, "C3")


def authorized_prompt_byte_rehashed(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """One byte of an authorized route's p* changed and its hash fixed (C3: p* is not P(u*))."""

    def change(d: Json, pick: int) -> None:
        d["resolved_prompt"] = _flip_case(d["resolved_prompt"], pick)
        d["resolved_prompt_sha256"] = sha256_text(d["resolved_prompt"])

    return _edit(src, dst, pick, TOPIC_ROUTE, "authorized route", _state("authorized"), change, "C3")


def base_prompt_byte_rehashed(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """One byte of a route's logged Base prompt changed and its hash fixed (I1: not P(instruction))."""

    def change(d: Json, pick: int) -> None:
        d["base_prompt"] = _flip_case(d["base_prompt"], pick)
        d["base_prompt_sha256"] = sha256_text(d["base_prompt"])

    return _edit(src, dst, pick, TOPIC_ROUTE, "route", lambda d: True, change, "I1")


def resolve_rejected_to_capsule(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """A rejected town route turned into a consistent-looking authorization of its rank-1 candidate.

    The rank-1 check is made eligible (its reasons dropped), later checks removed, the capsule rendered
    from the rank-1 context (paper) or the task parse (strict), prompt, hashes, signatures and budget
    made consistent. Rank 1 was rejected for a reason the logged components show (an object or target
    conflict), so C1 must fire.
    """

    def change(d: Json, pick: int) -> None:
        first = d["checks"][0]
        c = next(c for c in d["candidates"] if c["entry_id"] == first["entry_id"])
        strict = _header(src)["profile"] == "strict"
        task = d["task_signature"]
        obj, rel, tgt = (task["obj"], task["rel"], task["tgt"]) if strict else (c["y_obj"], task["rel"], c["y_tgt"])
        text = f"put the {obj} {rel} the {tgt}"
        sig = {"obj": obj, "rel": rel, "tgt": tgt}
        d["checks"] = [{**first, "eligible": True, "reasons": []}]
        d["state"], d["authorized_rank"], d["authorized_entry_id"] = "authorized", 1, first["entry_id"]
        d["capsule"] = {"object": obj, "relation": rel, "target": tgt, "text": text,
                        "fields_from": "task" if strict else "context", "signature": sig}  # fmt: skip
        d["resolved_signature"], d["signature_preserved"] = sig, sig == task
        d["budget"] = {**d["budget"], "checks": 1, "renders": 1}
        _set_prompt(d, text)

    def where(d: Json) -> bool:
        if d["method"] != "town" or d["state"] != "rejected" or not d["checks"]:
            return False
        c = next(c for c in d["candidates"] if c["entry_id"] == d["checks"][0]["entry_id"])
        return bool(c["r_obj"] or c["r_tgt"])

    return _edit(src, dst, pick, TOPIC_ROUTE, "rejected route with a visible conflict at rank 1", where, change, "C1")


def admission_flip(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """A task_prior route whose label the manifest allows, rewritten as a consistent bypass.

    The header's manifest says the label invokes the slow path (g = 1), the route says g = 0: the
    admission decision disagrees with the frozen manifest the header records (I3's g).
    """

    def change(d: Json, pick: int) -> None:
        d.update(admitted=False, candidates=[], order=[], checks=[], state="bypass", authorized_rank=None,
                 authorized_entry_id=None, capsule=None, resolved_signature=d["task_signature"],
                 signature_preserved=True, budget={"retrievals": 0, "scores": 0, "checks": 0, "renders": 0,
                                                    "resolutions": 1})  # fmt: skip
        _set_prompt(d, d["instruction"])

    return _edit(src, dst, pick, TOPIC_ROUTE, "admitted labelled route", lambda d: d["admitted"] and d["label"],
                 change, "I3")  # fmt: skip


def relabel(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """A bypassed task_prior route relabelled with a label the manifest allows (g = 0 for an allowed z)."""
    allow = _header(src)["admission"]["allow"]
    if not allow:
        raise NoTargetError("no task_prior manifest in the header")

    def change(d: Json, pick: int) -> None:
        d["label"] = allow[pick % len(allow)]

    where = lambda d: d["state"] == "bypass" and d["label"] is not None  # noqa: E731
    return _edit(src, dst, pick, TOPIC_ROUTE, "bypassed labelled route", where, change, "I3")


# ---------------------------------------------------------------------------------------------
# Header and trace-end mutations
# ---------------------------------------------------------------------------------------------


def _edit_header(src: Path, dst: Path, change: Callable[[Json], None], prop: str,
                 route: Callable[[Json], bool]) -> Tamper:  # fmt: skip
    """Edit the run header; the route named is the first route `route` selects."""
    messages = read_messages(src)
    header = copy.deepcopy(messages[0].data)
    assert isinstance(header, dict) and messages[0].topic == TOPIC_RUN
    change(header)
    messages[0] = messages[0]._replace(data=header)
    i = _choose(_indexes(messages, TOPIC_ROUTE, route), 0, "route")
    data = messages[i].data
    assert isinstance(data, dict)
    return Tamper(write_messages(dst, messages), data["route_id"], prop)


def coefficient(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """The header's alpha_obj changed: no logged score recomputes any more (C2 on the first scored route)."""

    def change(h: Json) -> None:
        h["coefficients"]["alpha_obj"] += 1.0

    return _edit_header(src, dst, change, "C2", lambda d: any(c["score"] is not None for c in d["candidates"]))


def renderer(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """The header names another renderer than the one that rendered the prompts (I1 on the first route)."""

    def change(h: Json) -> None:
        h["renderer"] = "identity" if h["renderer"] != "identity" else "openvla-oft"

    return _edit_header(src, dst, change, "I1", lambda d: True)


def trace_end_count(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """TraceEnd counts one route more than the file holds (S1; the last route is named)."""
    messages = read_messages(src)
    i = _choose(_indexes(messages, TOPIC_END), 0, "trace_end")
    data = copy.deepcopy(messages[i].data)
    assert isinstance(data, dict)
    data["routes"] += 1
    messages[i] = messages[i]._replace(data=data)
    last = messages[_indexes(messages, TOPIC_ROUTE)[-1]].data
    assert isinstance(last, dict)
    return Tamper(write_messages(dst, messages), last["route_id"], "S1")


# ---------------------------------------------------------------------------------------------
# Record-level mutations: drop, repeat, move
# ---------------------------------------------------------------------------------------------


def _route_id(message: Message) -> str | None:
    value = message.data.get("route_id") if isinstance(message.data, dict) else None
    return value if isinstance(value, str) else None


def missing_header(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """The run header dropped (S1; malformed: nothing can be checked without it)."""
    messages = read_messages(src)
    assert messages[0].topic == TOPIC_RUN
    return Tamper(write_messages(dst, messages[1:]), None, "S1")


def remove_route(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """A route dropped from the middle (S1). The verifier names the record after the gap."""
    messages = read_messages(src)
    routes = _indexes(messages, TOPIC_ROUTE)
    middle = routes[1:-1]
    i = _choose(middle, pick, "route in the middle")
    follower = _route_id(messages[i + 1])
    del messages[i]
    return Tamper(write_messages(dst, messages), follower, "S1")


def duplicate_route(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """A route's message written twice, same seq and MCAP sequence (S1 names the route)."""
    messages = read_messages(src)
    i = _choose(_indexes(messages, TOPIC_ROUTE), pick, "route")
    messages.insert(i + 1, messages[i])
    return Tamper(write_messages(dst, messages), _route_id(messages[i]), "S1")


def duplicate_route_renumbered(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """A route written twice, every later `seq` renumbered and TraceEnd's counts fixed: only its id repeats (S1)."""
    messages = read_messages(src)
    i = _choose(_indexes(messages, TOPIC_ROUTE), pick, "route")
    messages.insert(i + 1, messages[i])
    for j in range(i + 1, len(messages)):
        data = copy.deepcopy(messages[j].data)
        assert isinstance(data, dict)
        data["seq"] = j
        if messages[j].topic == TOPIC_END:
            data["routes"] += 1
        messages[j] = Message(messages[j].topic, j, data)
    return Tamper(write_messages(dst, messages), _route_id(messages[i]), "S1")


def swap_routes(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """Two consecutive route messages exchanged, each keeping its seq (S1: seq goes back; names the first)."""
    messages = read_messages(src)
    routes = _indexes(messages, TOPIC_ROUTE)
    pairs = [i for i, j in zip(routes, routes[1:], strict=False) if j == i + 1]
    i = _choose(pairs, pick, "two consecutive routes")
    messages[i], messages[i + 1] = messages[i + 1], messages[i]
    return Tamper(write_messages(dst, messages), _route_id(messages[i + 1]), "S1")


def seq_mismatch(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """A route whose JSON `seq` differs from its MCAP message sequence (S1)."""

    def change(d: Json, pick: int) -> None:
        d["seq"] += 1000

    return _edit(src, dst, pick, TOPIC_ROUTE, "route", lambda d: True, change, "S1")


# ---------------------------------------------------------------------------------------------
# Episode mutations
# ---------------------------------------------------------------------------------------------


def step_prompt_hash(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """A step whose prompt hash is not its route's p* hash (I2)."""

    def change(d: Json, pick: int) -> None:
        d["prompt_sha256"] = sha256_text("In: What action should the robot take to open the drawer?\nOut:")

    return _edit(src, dst, pick, TOPIC_STEP, "step", lambda d: True, change, "I2")


def step_generator(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """A step attributed to another generator than the header's frozen policy (I2)."""

    def change(d: Json, pick: int) -> None:
        d["generator"] = "teleop"
        d["generator_sha256"] = _other_hex(d["generator_sha256"], pick)

    return _edit(src, dst, pick, TOPIC_STEP, "step", lambda d: True, change, "I2")


def episode_steps(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """An episode record counting one step more than were logged (I2)."""

    def change(d: Json, pick: int) -> None:
        d["steps"] += 1

    return _edit(src, dst, pick, TOPIC_EPISODE, "episode", lambda d: True, change, "I2")


def drop_episode(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """An episode record dropped: its steps have no episode (I2, and S1 for the gap)."""
    messages = read_messages(src)
    i = _choose(_indexes(messages, TOPIC_EPISODE), pick, "episode")
    route_id = _route_id(messages[i])
    del messages[i]
    return Tamper(write_messages(dst, messages), route_id, "I2")


# ---------------------------------------------------------------------------------------------
# Byte-level mutations
# ---------------------------------------------------------------------------------------------


class ChunkSpan(NamedTuple):
    """Where one chunk's compressed records lie in the file."""

    start: int
    end: int


def chunk_payloads(path: Path) -> list[ChunkSpan]:
    """The byte ranges of every chunk's compressed payload, from the file's chunk index."""
    with open(path, "rb") as handle:
        summary = make_reader(handle).get_summary()
    assert summary is not None
    spans = []
    for index in summary.chunk_indexes:
        name_length = len(index.compression.encode("utf-8"))
        start = index.chunk_start_offset + _CHUNK_FIXED + 4 + name_length + 8
        spans.append(ChunkSpan(start, start + index.compressed_size))
    return spans


def _data_chunks(path: Path) -> Iterator[ChunkSpan]:
    # A journal's first chunk holds the header; damage after it, so routes read before it are
    # counted. A compacted trace may be one chunk: then the damage is in it.
    spans = chunk_payloads(path)
    yield from spans[1:] if len(spans) > 1 else spans


def truncate(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """The file cut inside a chunk of the data section (S1; malformed)."""
    data = src.read_bytes()
    spans = list(_data_chunks(src))
    span = spans[len(spans) // 2 + pick % max(1, len(spans) // 2)]
    cut = span.start + (pick // 7) % (span.end - span.start)
    dst.write_bytes(data[:cut])
    return Tamper(dst, None, "S1")


def flip_bit(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """One bit flipped inside a chunk's compressed payload (S1; malformed)."""
    data = bytearray(src.read_bytes())
    spans = list(_data_chunks(src))
    span = spans[pick % len(spans)]
    at = span.start + (pick // len(spans)) % (span.end - span.start)
    data[at] ^= 1 << (pick % 8)
    dst.write_bytes(bytes(data))
    return Tamper(dst, None, "S1")


def flip_bit_anywhere(src: Path, dst: Path, pick: int = 0) -> Tamper:
    """One bit flipped at any byte of the file (the byte is `pick` modulo the size; bit pick % 8)."""
    data = bytearray(src.read_bytes())
    at = pick % len(data)
    data[at] ^= 1 << ((pick // len(data)) % 8)
    dst.write_bytes(bytes(data))
    return Tamper(dst, None, "S1")


MutationFn = Callable[[Path, Path, int], Tamper]

# Every mutation kind by name.
MUTATIONS: dict[str, MutationFn] = {
    "rejected_prompt_byte": rejected_prompt_byte,
    "rejected_prompt_byte_rehashed": rejected_prompt_byte_rehashed,
    "hash": hash_,
    "third_check": third_check,
    "second_retrieval": second_retrieval,
    "score": score,
    "swap_order": swap_order,
    "authorize_changes_task": authorize_changes_task,
    "prompt_leak": prompt_leak,
    "authorized_prompt_byte_rehashed": authorized_prompt_byte_rehashed,
    "base_prompt_byte_rehashed": base_prompt_byte_rehashed,
    "resolve_rejected_to_capsule": resolve_rejected_to_capsule,
    "admission_flip": admission_flip,
    "relabel": relabel,
    "coefficient": coefficient,
    "renderer": renderer,
    "trace_end_count": trace_end_count,
    "missing_header": missing_header,
    "remove_route": remove_route,
    "duplicate_route": duplicate_route,
    "duplicate_route_renumbered": duplicate_route_renumbered,
    "swap_routes": swap_routes,
    "seq_mismatch": seq_mismatch,
    "step_prompt_hash": step_prompt_hash,
    "step_generator": step_generator,
    "episode_steps": episode_steps,
    "drop_episode": drop_episode,
    "truncate": truncate,
    "flip_bit": flip_bit,
}
# Mutations after which the file is unreadable or malformed (exit 2); the others are violations (exit 1).
MALFORMED = frozenset({"missing_header", "truncate", "flip_bit"})
# Mutations that need executed episodes, or a task_prior manifest, in the trace they corrupt.
NEEDS_EPISODES = frozenset({"step_prompt_hash", "step_generator", "episode_steps", "drop_episode"})
NEEDS_TASK_PRIOR = frozenset({"admission_flip", "relabel"})
