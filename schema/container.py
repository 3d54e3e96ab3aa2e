"""The MCAP container of a trace, read by the project itself: every record, every CRC, both views.

Standard readers see a file two ways: front to back (the data section) or through the summary
section's indexes (what Foxglove and `mcap cat` seek by). A forger who recomputes every CRC can
make the two disagree, or hide records in opcodes that standard readers skip. `Container` walks
the data section record by record (a memory map, one reused zstd context), yields each message
with its channel facts, and checks on the way and at the end that

- every record is one the town profile knows (unknown opcodes, attachments and metadata are
  findings: no standard reader shows them the same way);
- each chunk's declared sizes, CRC and time range match its content, and its message indexes
  list exactly its messages;
- the summary repeats exactly the data section's schemas and channels, indexes exactly its chunks
  and counts exactly its messages (statistics), and its offsets point where they say.

Damage (a CRC that fails, a record cut short, a size past a limit) raises a `TraceError` at once;
disagreements between the views are `findings` (strings), read after the last message: the
verifier reports them as property S2, and `schema.reader.iter_trace` refuses such a file.
Resource use is bounded by `Limits`: no allocation is sized by a field of the file beyond them.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import NamedTuple

import zstandard

from schema.constants import MCAP_PROFILE
from schema.errors import TraceError, TraceTruncatedError

MCAP_MAGIC = b"\x89MCAP0\r\n"
# Opcodes of the MCAP specification (https://mcap.dev/spec).
HEADER, FOOTER, SCHEMA, CHANNEL, MESSAGE, CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
MESSAGE_INDEX, CHUNK_INDEX, ATTACHMENT, ATTACHMENT_INDEX, STATISTICS = 0x07, 0x08, 0x09, 0x0A, 0x0B
METADATA, METADATA_INDEX, SUMMARY_OFFSET, DATA_END = 0x0C, 0x0D, 0x0E, 0x0F
OPCODE_NAMES = {
    HEADER: "Header", FOOTER: "Footer", SCHEMA: "Schema", CHANNEL: "Channel", MESSAGE: "Message",
    CHUNK: "Chunk", MESSAGE_INDEX: "MessageIndex", CHUNK_INDEX: "ChunkIndex", ATTACHMENT: "Attachment",
    ATTACHMENT_INDEX: "AttachmentIndex", STATISTICS: "Statistics", METADATA: "Metadata",
    METADATA_INDEX: "MetadataIndex", SUMMARY_OFFSET: "SummaryOffset", DATA_END: "DataEnd",
}  # fmt: skip
# Opcode (1) + record length (8).
_PREFIX = 9
# The footer's content: summary_start (8), summary_offset_start (8), summary_crc (4).
_FOOTER_CONTENT = 20
_FOOTER_RECORD = _PREFIX + _FOOTER_CONTENT
MIB = 1 << 20
# A message record's fixed fields: channel id, sequence, log time, publish time.
_MESSAGE_FIELDS = struct.Struct("<HIQQ")


@dataclass(frozen=True)
class Limits:
    """What one trace may cost the reader; past a limit it stops with a `TraceError` (exit 2)."""

    # Largest declared uncompressed size of one chunk (the writer's chunks are a few MiB at most).
    max_chunk_bytes: int = 256 * MIB
    # Largest single message (a route is a few KiB; a step with an action chunk well under 1 MiB).
    max_message_bytes: int = 16 * MIB
    # Largest total of decompressed chunk bytes over the whole file.
    max_total_bytes: int = 8192 * MIB


DEFAULT_LIMITS = Limits()


class ContainerMessage(NamedTuple):
    """One message of the data section, in file order, with the facts of its channel."""

    # Position among the file's messages, from 0.
    position: int
    topic: str
    message_encoding: str
    schema_encoding: str
    # The channel's schema (name and bytes), to compare with the schema this version ships.
    schema_name: str
    schema_data: bytes
    # MCAP message sequence number.
    sequence: int
    log_time: int
    publish_time: int
    data: bytes


@dataclass(frozen=True)
class _SchemaRec:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class _ChannelRec:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: tuple[tuple[str, str], ...]


@dataclass
class _ChunkSeen:
    offset: int
    length: int
    start_time: int
    end_time: int
    compression: str
    compressed_size: int
    uncompressed_size: int
    # channel id -> [(log_time, offset in the uncompressed records)], as a message index lists them.
    messages: dict[int, list[tuple[int, int]]] = field(default_factory=dict)
    # channel id -> file offset of the message index record after the chunk.
    index_offsets: dict[int, int] = field(default_factory=dict)
    index_length: int = 0
    # channel id -> (messages, first log_time, last log_time): `messages` once the walk is past the chunk.
    totals: dict[int, tuple[int, int, int]] = field(default_factory=dict)

    def compact(self) -> None:
        """Keep only what the summary checks read (messages and times per channel) once no message index
        can refer to the chunk any more (a later chunk began): the walk holds one chunk's list at a time."""
        for channel_id, listed in self.messages.items():
            times = [t for t, _ in listed]
            self.totals[channel_id] = (len(listed), min(times), max(times))
        self.messages = {}

    def channels(self) -> set[int]:
        """The channels with messages in the chunk."""
        return set(self.messages) | set(self.totals)


class _Cursor:
    """Little-endian fields of one record's content, bounds-checked."""

    def __init__(self, buf: memoryview, start: int, end: int, where: str) -> None:
        self.buf, self.pos, self.end, self.where = buf, start, end, where

    def _take(self, n: int) -> int:
        at = self.pos
        if n < 0 or at + n > self.end:
            raise ValueError(f"{self.where}: field runs past the end of its record")
        self.pos = at + n
        return at

    def u8(self) -> int:
        return self.buf[self._take(1)]

    def u16(self) -> int:
        return int(struct.unpack_from("<H", self.buf, self._take(2))[0])

    def u32(self) -> int:
        return int(struct.unpack_from("<I", self.buf, self._take(4))[0])

    def u64(self) -> int:
        return int(struct.unpack_from("<Q", self.buf, self._take(8))[0])

    def raw(self, n: int) -> memoryview:
        at = self._take(n)
        return self.buf[at : at + n]

    def string(self) -> str:
        return bytes(self.raw(self.u32())).decode("utf-8")

    def prefixed_bytes(self) -> bytes:
        return bytes(self.raw(self.u32()))

    def string_map(self) -> tuple[tuple[str, str], ...]:
        length = self.u32()
        end = self.pos + length
        pairs = []
        while self.pos < end:
            pairs.append((self.string(), self.string()))
        if self.pos != end:
            raise ValueError(f"{self.where}: map length disagrees with its entries")
        return tuple(pairs)


class Container:
    """One trace file's MCAP container; iterate `messages()` once, then read `findings`."""

    def __init__(self, path: str | os.PathLike[str], limits: Limits = DEFAULT_LIMITS) -> None:
        self.path = os.fspath(path)
        self.limits = limits
        self.findings: list[str] = []
        self.profile: str | None = None
        self.schemas: dict[int, _SchemaRec] = {}
        self.channels: dict[int, _ChannelRec] = {}
        self.count = 0
        self._chunks: list[_ChunkSeen] = []
        self._dctx = zstandard.ZstdDecompressor()
        self._decompressed = 0

    # -- errors -------------------------------------------------------------------------------

    def _error(self, offset: int | str, problem: str, cls: type[TraceError] = TraceError) -> TraceError:
        where = offset if isinstance(offset, str) else f"byte {offset}"
        return cls(self.path, where, " ".join(problem.split()))

    def _finding(self, problem: str) -> None:
        self.findings.append(problem)

    def _padding(self, cur: _Cursor, offset: int) -> None:
        """Bytes after a record's last field: the spec lets readers skip them, so nothing may hide there."""
        if cur.pos != cur.end:
            record = cur.where.split(" ")[0]
            self._finding(f"byte {offset}: {cur.end - cur.pos} bytes after the last field of a {record} record, "
                          "which readers skip; the writer leaves none")  # fmt: skip

    # -- the walk -----------------------------------------------------------------------------

    def messages(self) -> Iterator[ContainerMessage]:
        """The data section's messages in order; raises `TraceError` at the first damage."""
        try:
            handle = open(self.path, "rb")  # noqa: SIM115 (closed in the finally below)
        except OSError as exc:
            raise self._error("file", f"cannot read: {exc.strerror or exc}") from exc
        try:
            size = os.fstat(handle.fileno()).st_size
            head = handle.read(len(MCAP_MAGIC))
            self._check_magic(head)
            if size < len(MCAP_MAGIC) + _PREFIX:
                raise self._truncated(len(head), "file ends after the MCAP magic, before any record")
            mapped = mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ)
            try:
                yield from self._walk(memoryview(mapped), size)
            finally:
                # A traceback may still hold views into the map; then it closes when they go.
                with contextlib.suppress(BufferError):
                    mapped.close()
        finally:
            handle.close()

    def _check_magic(self, head: bytes) -> None:
        if head == MCAP_MAGIC:
            return
        if not head:
            raise self._error(0, "empty file, expected an MCAP trace")
        if MCAP_MAGIC.startswith(head):
            problem = f"file ends inside the MCAP magic ({len(head)} of {len(MCAP_MAGIC)} bytes)"
            raise self._error(0, problem, TraceTruncatedError)
        raise self._error(0, f"not an MCAP file: starts with {head.hex(' ')}, expected {MCAP_MAGIC.hex(' ')}")

    def _truncated(self, offset: int, problem: str) -> TraceError:
        return self._error(offset, f"{problem}; the writer was killed or the file was cut", TraceTruncatedError)

    def _walk(self, buf: memoryview, size: int) -> Iterator[ContainerMessage]:
        offset = len(MCAP_MAGIC)
        data_end_at: int | None = None
        summary: list[tuple[int, int, int]] = []  # (opcode, offset, length) after DataEnd
        footer: tuple[int, int, int] | None = None
        first = True
        while footer is None:
            if offset + _PREFIX > size:
                if offset == size:
                    raise self._truncated(offset, f"file ends after {self.count} records without the MCAP footer")
                raise self._truncated(offset, f"file ends inside an MCAP record after {self.count} records")
            opcode = buf[offset]
            (length,) = struct.unpack_from("<Q", buf, offset + 1)
            start, end = offset + _PREFIX, offset + _PREFIX + length
            if end > size:
                raise self._truncated(offset, f"file ends inside an MCAP record after {self.count} records")
            name = OPCODE_NAMES.get(opcode, f"opcode {opcode:#04x}")
            if first and opcode != HEADER:
                raise self._error(offset, f"first record is {name}, expected the MCAP Header")
            first = False
            try:
                if data_end_at is None:
                    if opcode == DATA_END:
                        self._data_end(buf, offset, start, end)
                        data_end_at = end
                    else:
                        yield from self._data_record(buf, opcode, offset, start, end, name)
                elif opcode == FOOTER:
                    footer = self._footer(buf, offset, start, end)
                else:
                    summary.append((opcode, offset, length))
            except (ValueError, UnicodeDecodeError, struct.error) as exc:
                raise self._error(offset, f"corrupted MCAP data: {name} record: {exc}") from exc
            offset = end
        magic_at = offset
        tail = bytes(buf[magic_at : magic_at + len(MCAP_MAGIC)])
        if tail != MCAP_MAGIC:
            if MCAP_MAGIC.startswith(tail):
                raise self._truncated(magic_at, "file ends inside the closing MCAP magic")
            raise self._error(magic_at, "corrupted MCAP data: no closing magic after the footer")
        if magic_at + len(MCAP_MAGIC) < size:
            extra = size - magic_at - len(MCAP_MAGIC)
            raise self._error(magic_at + len(MCAP_MAGIC), f"{extra} unexpected bytes after the MCAP footer")
        assert data_end_at is not None
        self._summary(buf, data_end_at, summary, footer)

    # -- data section -------------------------------------------------------------------------

    def _data_record(self, buf: memoryview, opcode: int, offset: int, start: int, end: int,
                     name: str) -> Iterator[ContainerMessage]:  # fmt: skip
        cur = _Cursor(buf, start, end, f"{name} at byte {offset}")
        if opcode == HEADER:
            if self.profile is not None:
                raise self._error(offset, "a second MCAP Header")
            self.profile = cur.string()
            cur.string()  # library
            self._padding(cur, offset)
            if self.profile != MCAP_PROFILE:
                problem = f"MCAP profile is {self.profile!r}, expected {MCAP_PROFILE!r}: not a town trace"
                raise self._error(offset, problem)
        elif opcode == SCHEMA:
            self._schema(cur, offset, "data section")
        elif opcode == CHANNEL:
            self._channel(cur, offset, "data section")
        elif opcode == MESSAGE:
            yield self._message(cur, offset, end, None)
        elif opcode == CHUNK:
            yield from self._chunk(buf, cur, offset, end)
        elif opcode == MESSAGE_INDEX:
            self._message_index(cur, offset, end)
        elif opcode in (ATTACHMENT, METADATA):
            self._finding(f"byte {offset}: an MCAP {name} record; a town trace holds none, and the verifier "
                          "cannot check what it says")  # fmt: skip
        else:
            self._finding(f"byte {offset}: a record with {name} in the data section, which standard readers "
                          "skip or read differently; a town trace holds none")  # fmt: skip

    def _schema(self, cur: _Cursor, offset: int, section: str) -> None:
        rec = _SchemaRec(cur.u16(), cur.string(), cur.string(), cur.prefixed_bytes())
        self._padding(cur, offset)
        if rec.id == 0:
            raise ValueError("schema id 0 is reserved")
        known = self.schemas.get(rec.id)
        if section == "summary":
            if known != rec:
                self._finding(f"byte {offset}: the summary's schema {rec.id} differs from the data section's")
            return
        if known is not None and known != rec:
            self._finding(f"byte {offset}: schema {rec.id} is declared twice with different content")
        self.schemas[rec.id] = rec

    def _channel(self, cur: _Cursor, offset: int, section: str) -> None:
        rec = _ChannelRec(cur.u16(), cur.u16(), cur.string(), cur.string(), cur.string_map())
        self._padding(cur, offset)
        known = self.channels.get(rec.id)
        if section == "summary":
            if known != rec:
                self._finding(f"byte {offset}: the summary's channel {rec.id} differs from the data section's")
            return
        if known is not None and known != rec:
            self._finding(f"byte {offset}: channel {rec.id} is declared twice with different content")
        if rec.schema_id != 0 and rec.schema_id not in self.schemas:
            raise ValueError(f"channel {rec.id} names schema {rec.schema_id}, which was never declared")
        self.channels[rec.id] = rec

    def _message(self, cur: _Cursor, offset: int, end: int, chunk: _ChunkSeen | None) -> ContainerMessage:
        channel_id, sequence, log_time, publish_time = cur.u16(), cur.u32(), cur.u64(), cur.u64()
        length = end - cur.pos
        if length > self.limits.max_message_bytes:
            raise self._error(offset, f"message of {length} bytes exceeds the limit of "
                              f"{self.limits.max_message_bytes} (--max-message-bytes)")  # fmt: skip
        return self._new_message(offset, channel_id, sequence, log_time, publish_time, bytes(cur.raw(length)), chunk)

    def _new_message(self, offset: int, channel_id: int, sequence: int, log_time: int, publish_time: int,
                     data: bytes, chunk: _ChunkSeen | None) -> ContainerMessage:  # fmt: skip
        channel = self.channels.get(channel_id)
        if channel is None:
            raise self._error(f"record {self.count} (seq {sequence})",
                              f"message on MCAP channel {channel_id}, which was never declared")  # fmt: skip
        schema = self.schemas.get(channel.schema_id)
        message = ContainerMessage(
            self.count, channel.topic, channel.message_encoding, schema.encoding if schema else "",
            schema.name if schema else "", schema.data if schema else b"", sequence, log_time, publish_time, data,
        )  # fmt: skip
        self.count += 1
        if chunk is None:
            self._finding(f"byte {offset}: message {message.position} is outside any chunk, so no chunk index "
                          "lists it; the writer chunks every message")  # fmt: skip
        return message

    def _chunk(self, buf: memoryview, cur: _Cursor, offset: int, end: int) -> Iterator[ContainerMessage]:
        start_time, end_time, uncompressed_size, crc = cur.u64(), cur.u64(), cur.u64(), cur.u32()
        compression = cur.string()
        records_length = cur.u64()
        compressed = cur.raw(records_length)
        self._padding(cur, offset)
        limit = self.limits.max_chunk_bytes
        if uncompressed_size > limit:
            raise self._error(offset, f"chunk declares {uncompressed_size} uncompressed bytes, past the limit of "
                              f"{limit} (--max-chunk-bytes)")  # fmt: skip
        self._decompressed += uncompressed_size
        if self._decompressed > self.limits.max_total_bytes:
            raise self._error(offset, f"chunks decompress to more than {self.limits.max_total_bytes} bytes in all "
                              "(--max-total-bytes)")  # fmt: skip
        data = self._inflate(offset, compression, compressed, uncompressed_size)
        if crc != 0 and zlib.crc32(data) != crc:
            raise self._error(offset, f"corrupted chunk: CRC {zlib.crc32(data):#010x}, the chunk records {crc:#010x}")
        seen = _ChunkSeen(offset, end - offset, start_time, end_time, compression, records_length, uncompressed_size)
        if self._chunks:
            self._chunks[-1].compact()  # message indexes name the latest chunk only
        self._chunks.append(seen)
        inner = memoryview(data)
        at, max_message = 0, self.limits.max_message_bytes
        while at < len(data):
            if at + _PREFIX > len(data):
                raise self._error(offset, "corrupted chunk: a record is cut short inside the chunk")
            opcode = inner[at]
            (length,) = struct.unpack_from("<Q", inner, at + 1)
            rec_end = at + _PREFIX + length
            if rec_end > len(data):
                raise self._error(offset, "corrupted chunk: a record runs past the end of the chunk")
            if opcode == MESSAGE and length >= _MESSAGE_FIELDS.size:
                # The common record, read without a cursor: its fixed fields at once, its data a slice.
                channel_id, sequence, log_time, publish_time = _MESSAGE_FIELDS.unpack_from(data, at + _PREFIX)
                if length - _MESSAGE_FIELDS.size > max_message:
                    raise self._error(offset, f"message of {length - _MESSAGE_FIELDS.size} bytes exceeds the limit "
                                      f"of {max_message} (--max-message-bytes)")  # fmt: skip
                body = data[at + _PREFIX + _MESSAGE_FIELDS.size : rec_end]
                message = self._new_message(offset, channel_id, sequence, log_time, publish_time, body, seen)
                by_channel = seen.messages.get(channel_id)
                if by_channel is None:
                    by_channel = seen.messages[channel_id] = []
                by_channel.append((log_time, at))
                if not start_time <= log_time <= end_time:
                    self._finding(f"byte {offset}: message {message.position} log_time {log_time} is "
                                  f"outside its chunk's range [{start_time}, {end_time}]")  # fmt: skip
                yield message
                at = rec_end
                continue
            name = OPCODE_NAMES.get(opcode, f"opcode {opcode:#04x}")
            rcur = _Cursor(inner, at + _PREFIX, rec_end, f"{name} in the chunk at byte {offset}")
            if opcode == SCHEMA:
                self._schema(rcur, offset, "chunk")
            elif opcode == CHANNEL:
                self._channel(rcur, offset, "chunk")
            elif opcode == MESSAGE:
                message = self._message(rcur, offset, rec_end, seen)
                seen.messages.setdefault(self._channel_of(inner, at), []).append((message.log_time, at))
                if not start_time <= message.log_time <= end_time:
                    self._finding(f"byte {offset}: message {message.position} log_time {message.log_time} is "
                                  f"outside its chunk's range [{start_time}, {end_time}]")  # fmt: skip
                yield message
            else:
                self._finding(f"byte {offset}: the chunk holds a record with {name}, which standard readers skip; "
                              "a town trace holds none")  # fmt: skip
            at = rec_end

    @staticmethod
    def _channel_of(inner: memoryview, at: int) -> int:
        return int(struct.unpack_from("<H", inner, at + _PREFIX)[0])

    def _inflate(self, offset: int, compression: str, compressed: memoryview, size: int) -> bytes:
        if compression == "":
            data = bytes(compressed)
        elif compression == "zstd":
            try:
                declared = zstandard.frame_content_size(compressed)
                if declared not in (-1, size):
                    raise self._error(offset, f"corrupted chunk: its zstd frame holds {declared} bytes, the chunk "
                                      f"declares {size}")  # fmt: skip
                # max_output_size bounds the output even when the frame does not say its size.
                data = self._dctx.decompress(compressed, max_output_size=size)
            except zstandard.ZstdError as exc:
                raise self._error(offset, f"corrupted chunk: {exc}") from exc
        else:
            raise self._error(offset, f"chunk compression {compression!r}; town traces use zstd")
        if len(data) != size:
            raise self._error(offset, f"corrupted chunk: {len(data)} bytes uncompressed, the chunk declares {size}")
        return data

    def _message_index(self, cur: _Cursor, offset: int, end: int) -> None:
        channel_id = cur.u16()
        entries_length = cur.u32()
        entries_end = cur.pos + entries_length
        entries = []
        while cur.pos < entries_end:
            entries.append((cur.u64(), cur.u64()))
        self._padding(cur, offset)
        chunk = self._chunks[-1] if self._chunks else None
        if chunk is None:
            self._finding(f"byte {offset}: a message index before any chunk")
            return
        chunk.index_offsets[channel_id] = offset
        chunk.index_length += end - offset
        listed = chunk.messages.get(channel_id, [])
        if sorted(entries) != sorted(listed):
            self._finding(f"byte {offset}: the message index of channel {channel_id} lists {len(entries)} "
                          f"messages, the chunk at byte {chunk.offset} holds {len(listed)} on it (or at other "
                          "offsets)")  # fmt: skip

    def _data_end(self, buf: memoryview, offset: int, start: int, end: int) -> None:
        cur = _Cursor(buf, start, end, "DataEnd")
        crc = cur.u32()
        self._padding(cur, offset)
        if crc != 0:
            actual = zlib.crc32(buf[:offset])
            if actual != crc:
                raise self._error(offset, f"corrupted MCAP data: crc validation failed in DataEnd, expected "
                                  f"{crc}, calculated: {actual}")  # fmt: skip
        for chunk in self._chunks:
            # Every channel with messages in a chunk needs its index, or seeking readers miss them.
            missing = sorted(chunk.channels() - set(chunk.index_offsets))
            if missing:
                self._finding(f"byte {chunk.offset}: the chunk has no message index for channel(s) {missing}")

    def _footer(self, buf: memoryview, offset: int, start: int, end: int) -> tuple[int, int, int]:
        cur = _Cursor(buf, start, end, "Footer")
        summary_start, offset_start, crc = cur.u64(), cur.u64(), cur.u32()
        self._padding(cur, offset)
        if summary_start != 0 and crc != 0:
            actual = zlib.crc32(buf[summary_start : offset + _FOOTER_RECORD - 4])
            if actual != crc:
                raise self._error(summary_start, f"summary section corrupted: CRC {actual:#010x}, the footer records "
                                  f"{crc:#010x}")  # fmt: skip
        return summary_start, offset_start, offset

    # -- summary section ----------------------------------------------------------------------

    def _summary(self, buf: memoryview, data_end_at: int, records: list[tuple[int, int, int]],
                 footer: tuple[int, int, int] | None) -> None:  # fmt: skip
        assert footer is not None
        summary_start, offset_start, footer_at = footer
        first_summary = data_end_at  # the byte after the DataEnd record
        if records and summary_start != first_summary:
            self._finding(f"footer: summary_start {summary_start}, but the summary section begins at byte "
                          f"{first_summary}")  # fmt: skip
        if not records and summary_start not in (0, footer_at):
            self._finding(f"footer: summary_start {summary_start} points into a file with no summary section")
        indexes: dict[int, tuple[int, ...]] = {}
        statistics: tuple[int, ...] | None = None
        channel_counts: dict[int, int] = {}
        groups: dict[int, tuple[int, int]] = {}
        offsets: list[tuple[int, int, int, int]] = []
        for opcode, offset, length in records:
            name = OPCODE_NAMES.get(opcode, f"opcode {opcode:#04x}")
            cur = _Cursor(buf, offset + _PREFIX, offset + _PREFIX + length, f"{name} at byte {offset}")
            try:
                if opcode != SUMMARY_OFFSET:
                    lo, hi = groups.get(opcode, (offset, offset))
                    groups[opcode] = (min(lo, offset), max(hi, offset + _PREFIX + length))
                if opcode == SCHEMA:
                    self._schema(cur, offset, "summary")
                elif opcode == CHANNEL:
                    self._channel(cur, offset, "summary")
                elif opcode == CHUNK_INDEX:
                    fields = (cur.u64(), cur.u64(), cur.u64(), cur.u64())
                    index_offsets = dict(self._u16_u64_map(cur))
                    index_length = cur.u64()
                    compression = cur.string()
                    sizes = (cur.u64(), cur.u64())
                    self._padding(cur, offset)
                    start_offset = fields[2]
                    if start_offset in indexes:
                        self._finding(f"byte {offset}: the chunk at byte {start_offset} is indexed twice")
                    indexes[start_offset] = (*fields, index_length, *sizes, hash(compression),
                                             hash(tuple(sorted(index_offsets.items()))))  # fmt: skip
                elif opcode == STATISTICS:
                    statistics = (cur.u64(), cur.u16(), cur.u32(), cur.u32(), cur.u32(), cur.u32(), cur.u64(),
                                  cur.u64())  # fmt: skip
                    channel_counts = dict(self._u16_u64_map(cur))
                    self._padding(cur, offset)
                elif opcode == SUMMARY_OFFSET:
                    offsets.append((offset, cur.u8(), cur.u64(), cur.u64()))
                    self._padding(cur, offset)
                elif opcode in (ATTACHMENT_INDEX, METADATA_INDEX):
                    self._finding(f"byte {offset}: the summary holds an {name}; a town trace has no attachments "
                                  "or metadata")  # fmt: skip
                else:
                    self._finding(f"byte {offset}: the summary holds a record with {name}, which standard readers "
                                  "skip or read differently")  # fmt: skip
            except (ValueError, UnicodeDecodeError, struct.error) as exc:
                raise self._error(offset, f"corrupted MCAP data: {name} record: {exc}") from exc
        if records:
            self._check_indexes(indexes)
            self._check_statistics(statistics, channel_counts)
        for at, group, group_start, group_length in offsets:
            expected = groups.get(group)
            if expected is None and group_length == 0:
                continue  # the writer lists empty groups (attachment and metadata indexes) too
            if expected is None or (group_start, group_length) != (expected[0], expected[1] - expected[0]):
                self._finding(f"byte {at}: a summary offset for {OPCODE_NAMES.get(group, group)} records points at "
                              f"bytes {group_start}..{group_start + group_length}, not at those records")  # fmt: skip
        if offsets and offset_start != offsets[0][0]:
            self._finding(f"footer: summary_offset_start {offset_start}, the summary offsets begin at {offsets[0][0]}")

    @staticmethod
    def _u16_u64_map(cur: _Cursor) -> list[tuple[int, int]]:
        length = cur.u32()
        end = cur.pos + length
        pairs = []
        while cur.pos < end:
            pairs.append((cur.u16(), cur.u64()))
        return pairs

    def _check_indexes(self, indexes: dict[int, tuple[int, ...]]) -> None:
        for chunk in self._chunks:
            found = indexes.pop(chunk.offset, None)
            if found is None:
                self._finding(f"byte {chunk.offset}: no chunk index in the summary lists this chunk, so readers "
                              "that seek by the summary never see its messages")  # fmt: skip
                continue
            expected = (chunk.start_time, chunk.end_time, chunk.offset, chunk.length, chunk.index_length,
                        chunk.compressed_size, chunk.uncompressed_size, hash(chunk.compression),
                        hash(tuple(sorted(chunk.index_offsets.items()))))  # fmt: skip
            if found != expected:
                self._finding(f"byte {chunk.offset}: the summary's chunk index disagrees with the chunk (times, "
                              "length, sizes, compression or message index offsets)")  # fmt: skip
        for start in sorted(indexes):
            self._finding(f"summary: a chunk index points at byte {start}, where the data section has no chunk")

    def _check_statistics(self, statistics: tuple[int, ...] | None, channel_counts: dict[int, int]) -> None:
        if statistics is None:
            self._finding("summary: no Statistics record; the writer always writes one")
            return
        counted: dict[int, int] = {}
        first: list[int] = []
        last: list[int] = []
        for chunk in self._chunks:
            chunk.compact()
            for channel_id, (n, lo, hi) in chunk.totals.items():
                counted[channel_id] = counted.get(channel_id, 0) + n
                first.append(lo)
                last.append(hi)
        expected = (self.count, len(self.schemas), len(self.channels), 0, 0, len(self._chunks),
                    min(first, default=0), max(last, default=0))  # fmt: skip
        names = ("message_count", "schema_count", "channel_count", "attachment_count", "metadata_count",
                 "chunk_count", "message_start_time", "message_end_time")  # fmt: skip
        for name, logged, actual in zip(names, statistics, expected, strict=True):
            if logged != actual:
                self._finding(f"summary: statistics say {name} {logged}, the data section has {actual}")
        if {k: v for k, v in channel_counts.items() if v} != counted:
            self._finding("summary: statistics' per-channel message counts differ from the data section's")


def summary_topic_counts(path: str | os.PathLike[str]) -> dict[str, int] | None:
    """Messages per topic as the summary section's statistics state them, or None when they cannot be read.

    A cheap look at the end of the file before the full pass (it trusts the summary; the full pass
    then checks the summary against the data section).
    """
    try:
        with open(path, "rb") as handle:
            size = os.fstat(handle.fileno()).st_size
            if size < len(MCAP_MAGIC) * 2 + _FOOTER_RECORD:
                return None
            handle.seek(size - len(MCAP_MAGIC) - _FOOTER_RECORD)
            footer = handle.read(_FOOTER_RECORD)
            if footer[0] != FOOTER:
                return None
            summary_start = struct.unpack_from("<Q", footer, _PREFIX)[0]
            summary_end = size - len(MCAP_MAGIC) - _FOOTER_RECORD
            if not 0 < summary_start < summary_end or summary_end - summary_start > 64 * MIB:
                return None
            handle.seek(summary_start)
            data = memoryview(handle.read(summary_end - summary_start))
    except OSError:
        return None
    topics: dict[int, str] = {}
    counts: dict[int, int] | None = None
    at = 0
    try:
        while at + _PREFIX <= len(data):
            opcode = data[at]
            (length,) = struct.unpack_from("<Q", data, at + 1)
            cur = _Cursor(data, at + _PREFIX, at + _PREFIX + length, "summary")
            if opcode == CHANNEL:
                channel_id, _schema = cur.u16(), cur.u16()
                topics[channel_id] = cur.string()
            elif opcode == STATISTICS:
                for read in (cur.u64, cur.u16, cur.u32, cur.u32, cur.u32, cur.u32, cur.u64, cur.u64):
                    read()
                length_of_map = cur.u32()
                end = cur.pos + length_of_map
                counts = {}
                while cur.pos < end:
                    channel_id = cur.u16()  # before the value: `d[k()] = v()` evaluates v() first
                    counts[channel_id] = cur.u64()
            at += _PREFIX + length
    except (ValueError, UnicodeDecodeError, struct.error):
        return None
    if counts is None:
        return None
    return {topic: counts.get(channel_id, 0) for channel_id, topic in topics.items()}
