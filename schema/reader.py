"""Reading `town` trace files in one streaming pass.

`iter_trace` streams records in one pass (flat memory) and raises a `TraceError` subclass at the
first damage, after yielding every record before it. Messages are one line:
`<path>: <where>: <problem>`, where `<where>` is `byte N` for damage to the MCAP container,
`record I (<topic>, seq S)` for a bad message (I counts messages from 0, S is the MCAP
sequence), or `end of file`. `iter_trace` checks the container, the topics, the order
header-first / end-last, the schema version, and each record against its model; that `seq`
values are consecutive and `TraceEnd` counts match is the verifier's job.
"""

from __future__ import annotations

import json
import os
import re
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import IO, Any, Literal, NamedTuple, overload

import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Footer, Header, McapRecord, Message, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from pydantic import ValidationError

from schema.constants import (
    KIND_BY_TOPIC,
    KIND_END,
    KIND_EPISODE,
    KIND_ROUTE,
    KIND_RUN,
    KIND_STEP,
    MCAP_PROFILE,
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    SCHEMA_MAJOR,
    TOPIC_BY_KIND,
    TOPIC_RUN,
)
from schema.errors import SchemaVersionError, TraceError, TraceTruncatedError
from schema.records import Episode, Route, RunHeader, Step, TraceEnd
from schema.writer import Record, StrPath

MCAP_MAGIC = b"\x89MCAP0\r\n"
# Footer record: opcode (1) + length (8) + summary_start (8) + summary_offset_start (8) + summary_crc (4).
_FOOTER_LENGTH = 29
_MODELS: dict[str, type[Record]] = {
    KIND_RUN: RunHeader,
    KIND_ROUTE: Route,
    KIND_STEP: Step,
    KIND_EPISODE: Episode,
    KIND_END: TraceEnd,
}
# What damaged MCAP bytes raise inside the mcap library; anything else is a bug, not bad data.
_CONTAINER_ERRORS = (
    McapError,
    CRCValidationError,
    zstandard.ZstdError,
    struct.error,
    UnicodeDecodeError,
    EOFError,
    # A corrupted uncompressed-size field can ask zstd for petabytes; the damage is the file's.
    MemoryError,
)
_VERSION = re.compile(r"([0-9]+)\.[0-9]+")


class RawMessage(NamedTuple):
    """One message as `iter_trace(path, validate=False)` yields it: unchecked against any model."""

    topic: str
    # The MCAP message sequence (the writer puts the record's `seq` there).
    seq: int
    data: dict[str, Any]
    # The message bytes as stored, and the encodings its channel and schema declare.
    payload: bytes = b""
    message_encoding: str = MESSAGE_ENCODING
    schema_encoding: str = SCHEMA_ENCODING


@dataclass(frozen=True)
class TraceContents:
    """A whole trace in memory, as `read_trace` returns it."""

    header: RunHeader
    routes: tuple[Route, ...]
    steps: tuple[Step, ...]
    episodes: tuple[Episode, ...]
    end: TraceEnd


class _Message(NamedTuple):
    position: int
    topic: str
    message_encoding: str
    schema_encoding: str
    sequence: int
    data: bytes

    @property
    def where(self) -> str:
        return f"record {self.position} ({self.topic}, seq {self.sequence})"


def _one_line(text: str) -> str:
    return "\\n".join(text.splitlines())


def _error(cls: type[TraceError], path: str, where: str, problem: str) -> TraceError:
    return cls(_one_line(path), _one_line(where), _one_line(problem))


def _describe(exc: BaseException) -> str:
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class _Scanner:
    """Walks the MCAP container of one open file, yielding its messages with their channel facts."""

    def __init__(self, path: str, handle: IO[bytes], size: int) -> None:
        self.path, self.handle, self.size = path, handle, size
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.count = 0
        self.footer_seen = False

    def messages(self) -> Iterator[_Message]:
        # No record can be longer than the file: a corrupted length field must not make the
        # reader try to allocate it.
        reader = StreamReader(self.handle, emit_chunks=True, validate_crcs=True, record_size_limit=self.size)
        records = reader.records
        offset = 0
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except _CONTAINER_ERRORS as exc:
                raise self._damage(offset, exc) from exc
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except _CONTAINER_ERRORS as exc:
                    problem = f"corrupted chunk: {_describe(exc)}"
                    raise _error(TraceError, self.path, f"byte {offset}", problem) from exc
                for item in inner:
                    yield from self._accept(item, offset)
            else:
                yield from self._accept(record, offset)
            offset = self.handle.tell()
        end = self.handle.tell()
        if end < self.size:
            problem = f"{self.size - end} unexpected bytes after the MCAP footer"
            raise _error(TraceError, self.path, f"byte {end}", problem)
        self._check_summary_crc()

    def _check_summary_crc(self) -> None:
        """The footer's CRC of the summary section (the stream reader does not check it)."""
        footer_at = self.size - len(MCAP_MAGIC) - _FOOTER_LENGTH
        self.handle.seek(footer_at)
        raw = self.handle.read(_FOOTER_LENGTH)
        summary_start, _, crc = struct.unpack("<QQI", raw[9:])
        if summary_start == 0 or crc == 0:
            return
        self.handle.seek(summary_start)
        covered = self.handle.read(footer_at + _FOOTER_LENGTH - 4 - summary_start)
        actual = zlib.crc32(covered)
        if actual != crc:
            problem = f"summary section corrupted: CRC {actual:#010x}, the footer records {crc:#010x}"
            raise _error(TraceError, self.path, f"byte {summary_start}", problem)

    def _damage(self, offset: int, exc: BaseException) -> TraceError:
        if self.handle.tell() < self.size:
            return _error(TraceError, self.path, f"byte {offset}", f"corrupted MCAP data: {_describe(exc)}")
        if self.footer_seen:
            problem = "file ends inside the closing MCAP magic"
        elif offset >= self.size:
            problem = f"file ends after {self.count} records without the MCAP footer"
        else:
            problem = f"file ends inside an MCAP record after {self.count} records"
        problem += "; the writer was killed or the file was cut"
        return _error(TraceTruncatedError, self.path, f"byte {offset}", problem)

    def _accept(self, record: McapRecord, offset: int) -> Iterator[_Message]:
        if isinstance(record, Header) and record.profile != MCAP_PROFILE:
            problem = f"MCAP profile is {record.profile!r}, expected {MCAP_PROFILE!r}: not a town trace"
            raise _error(TraceError, self.path, f"byte {offset}", problem)
        if isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Footer):
            self.footer_seen = True
        elif isinstance(record, Message):
            channel = self.channels.get(record.channel_id)
            if channel is None:
                where = f"record {self.count} (seq {record.sequence})"
                problem = f"message on MCAP channel {record.channel_id}, which was never declared"
                raise _error(TraceError, self.path, where, problem)
            schema = self.schemas.get(channel.schema_id)
            schema_encoding = schema.encoding if schema is not None else ""
            topic, encoding = channel.topic, channel.message_encoding
            yield _Message(self.count, topic, encoding, schema_encoding, record.sequence, record.data)
            self.count += 1


def _check_magic(path: str, head: bytes) -> None:
    if head == MCAP_MAGIC:
        return
    if not head:
        raise _error(TraceError, path, "byte 0", "empty file, expected an MCAP trace")
    if MCAP_MAGIC.startswith(head):
        problem = f"file ends inside the MCAP magic ({len(head)} of {len(MCAP_MAGIC)} bytes)"
        raise _error(TraceTruncatedError, path, "byte 0", problem)
    problem = f"not an MCAP file: starts with {head.hex(' ')}, expected {MCAP_MAGIC.hex(' ')}"
    raise _error(TraceError, path, "byte 0", problem)


def _messages(path: str) -> Iterator[_Message]:
    try:
        with open(path, "rb") as handle:
            size = os.fstat(handle.fileno()).st_size
            _check_magic(path, handle.read(len(MCAP_MAGIC)))
            handle.seek(0)
            yield from _Scanner(path, handle, size).messages()
    except OSError as exc:
        raise _error(TraceError, path, "file", f"cannot read: {exc.strerror or exc}") from exc


def _check_version(path: str, where: str, data: bytes) -> None:
    try:
        value = json.loads(data.decode("utf-8"))
    except ValueError:
        return  # not JSON: the model validation reports it
    version = value.get("schema_version") if isinstance(value, dict) else None
    if not isinstance(version, str):
        return
    match = _VERSION.fullmatch(version)
    if match is None:
        problem = f"field 'schema_version': {version!r} is not 'major.minor'"
        raise _error(SchemaVersionError, path, where, problem)
    if int(match.group(1)) != SCHEMA_MAJOR:
        major = match.group(1)
        problem = f"field 'schema_version': {version!r} has major {major}, this reader reads {SCHEMA_MAJOR}"
        raise _error(SchemaVersionError, path, where, problem)


def _non_json_constants(data: bytes) -> list[str]:
    """NaN / Infinity tokens, which Python's and pydantic's parsers accept but JSON does not."""
    if b"NaN" not in data and b"Infinity" not in data:
        return []
    found: list[str] = []
    try:
        json.loads(data.decode("utf-8"), parse_constant=found.append)
    except ValueError:
        return []  # not JSON at all: the model validation reports it
    return found


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _validation_problem(kind: str, exc: ValidationError) -> str:
    errors = exc.errors(include_url=False)
    first = errors[0]
    loc = ".".join(str(part) for part in first["loc"])
    if first["type"] == "json_invalid":
        problem = str(first["msg"])
    elif loc == "kind":
        # The other errors only restate that the record is not of the topic's kind.
        return f"topic carries a record of kind {_short(first['input'])}, expected {kind!r}"
    else:
        found = first.get("input")
        shown = f" (found {_short(found)})" if isinstance(found, str | int | float | bool) else ""
        problem = f"field '{loc}': {first['msg']}{shown}" if loc else f"{first['msg']}{shown}"
    if len(errors) > 1:
        problem += f" (and {len(errors) - 1} more errors)"
    return problem


def _check_message(path: str, message: _Message, ended: bool) -> str:
    """Container-to-record checks of one message; returns its record kind."""
    where = message.where
    kind = KIND_BY_TOPIC.get(message.topic)
    if kind is None:
        known = ", ".join(TOPIC_BY_KIND.values())
        raise _error(TraceError, path, where, f"unknown topic {message.topic!r}, expected one of {known}")
    if message.message_encoding != MESSAGE_ENCODING:
        problem = f"message encoding is {message.message_encoding!r}, expected {MESSAGE_ENCODING!r}"
        raise _error(TraceError, path, where, problem)
    if message.schema_encoding != SCHEMA_ENCODING:
        problem = f"schema encoding is {message.schema_encoding!r}, expected {SCHEMA_ENCODING!r}"
        raise _error(TraceError, path, where, problem)
    if message.position == 0 and kind != KIND_RUN:
        raise _error(TraceError, path, where, f"missing run header: a trace starts with one on {TOPIC_RUN}")
    if message.position > 0 and kind == KIND_RUN:
        raise _error(TraceError, path, where, "second run header: a trace has exactly one, as record 0")
    if ended:
        raise _error(TraceError, path, where, f"record after the {KIND_END} record, which must be last")
    constants = _non_json_constants(message.data)
    if constants:
        raise _error(TraceError, path, where, f"not JSON: contains {', '.join(sorted(set(constants)))}")
    return kind


def _iter_records(path: str) -> Iterator[Record]:
    ended = False
    count = 0
    for message in _messages(path):
        kind = _check_message(path, message, ended)
        if kind == KIND_RUN:
            _check_version(path, message.where, message.data)
        try:
            # strict: "true" is not a bool nor "1" an int, as the embedded JSON Schema says.
            record = _MODELS[kind].model_validate_json(message.data, strict=True)
        except ValidationError as exc:
            raise _error(TraceError, path, message.where, _validation_problem(kind, exc)) from exc
        ended = kind == KIND_END
        count += 1
        yield record
    if count == 0:
        problem = f"no records: a trace starts with a run header on {TOPIC_RUN}"
        raise _error(TraceError, path, "end of file", problem)
    if not ended:
        problem = f"no {KIND_END} record after {count} records; the writer did not close the trace"
        raise _error(TraceTruncatedError, path, "end of file", problem)


class NonJsonConstant:
    """Stands in for a NaN or Infinity token in raw mode: it validates as no type at all."""

    def __init__(self, token: str) -> None:
        self.token = token

    def __repr__(self) -> str:
        return self.token


def _iter_raw(path: str) -> Iterator[RawMessage]:
    for message in _messages(path):
        try:
            value = json.loads(message.data.decode("utf-8"), parse_constant=NonJsonConstant)
        except ValueError as exc:
            raise _error(TraceError, path, message.where, f"invalid JSON: {exc}") from exc
        if not isinstance(value, dict):
            problem = f"message is a JSON {type(value).__name__}, expected an object"
            raise _error(TraceError, path, message.where, problem)
        yield RawMessage(
            message.topic, message.sequence, value, message.data, message.message_encoding, message.schema_encoding
        )


@overload
def iter_trace(path: StrPath, *, validate: Literal[True] = ...) -> Iterator[Record]: ...
@overload
def iter_trace(path: StrPath, *, validate: Literal[False]) -> Iterator[RawMessage]: ...
@overload
def iter_trace(path: StrPath, *, validate: bool) -> Iterator[Record] | Iterator[RawMessage]: ...
def iter_trace(path: StrPath, *, validate: bool = True) -> Iterator[Record] | Iterator[RawMessage]:
    """Stream the records of a trace file in one pass, raising a `TraceError` at the first damage.

    Every record before the damage is yielded first. `TraceTruncatedError`: the file ends early
    or lacks the `TraceEnd`; `SchemaVersionError`: the header's major version is not
    `SCHEMA_MAJOR`; `TraceError` otherwise. With `validate=False`, yields `RawMessage`s (topic,
    MCAP sequence, JSON object) and checks only the container, truncation and that each message
    is a JSON object: no topics, order, version, `TraceEnd` or model checks; a NaN or Infinity
    token comes back as a `NonJsonConstant`, which no model accepts.
    """
    name = os.fspath(path)
    return _iter_records(name) if validate else _iter_raw(name)


def read_trace(path: StrPath) -> TraceContents:
    """The whole trace in memory (for small files), with the errors of `iter_trace`."""
    header: RunHeader | None = None
    end: TraceEnd | None = None
    routes: list[Route] = []
    steps: list[Step] = []
    episodes: list[Episode] = []
    for record in iter_trace(path):
        if isinstance(record, RunHeader):
            header = record
        elif isinstance(record, Route):
            routes.append(record)
        elif isinstance(record, Step):
            steps.append(record)
        elif isinstance(record, Episode):
            episodes.append(record)
        else:
            end = record
    # iter_trace raises unless the header came first and the end last.
    assert header is not None and end is not None
    return TraceContents(header, tuple(routes), tuple(steps), tuple(episodes), end)
