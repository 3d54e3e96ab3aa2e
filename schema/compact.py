"""Compaction: a trace journaled one chunk per record, rewritten into large zstd chunks on clean close.

While a run is live, `TraceWriter` ends a chunk after every record (or every `flush_every`), so a
killed process loses at most the record in flight; but a chunk and its index records per route
cost ~1.3 KB a route. When the run closes normally the journal is complete, and `compact` rewrites
it with the same schemas, channels and messages (same bytes, `log_time`, `publish_time` and
sequence) into chunks of `CHUNK_BYTES`, to a temporary file beside it that then replaces it in one
rename. A process killed during compaction leaves the complete journal where it was (and a
`.partial` file that no folder search picks up): compaction can cost nothing but time.
"""

from __future__ import annotations

import contextlib
import os
import struct
import tempfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import LIBRARY_IDENTIFIER

from schema.constants import MCAP_PROFILE
from schema.container import MCAP_MAGIC, Container

# Uncompressed bytes per chunk of a compacted trace: large enough that zstd sees many records,
# small enough that a reader holds one chunk at a time in a few MiB.
CHUNK_BYTES = 4 * 1024 * 1024
# zstd level of compacted chunks (the journal's are mcap's default, 3): compaction runs once per
# trace, so it can afford a slower, tighter level (bench/trace_size.py measures the trade).
LEVEL = 9


def compact(path: str | os.PathLike[str], *, library: str) -> None:
    """Rewrite the complete trace at `path` into large chunks, replacing it atomically."""
    source = Path(path)
    fd, tmp = tempfile.mkstemp(dir=source.parent, prefix=f".{source.name}.", suffix=".compact.partial")
    try:
        with os.fdopen(fd, "wb") as out:
            _rewrite(source, out, library)
            out.flush()
            os.fsync(out.fileno())
        os.chmod(tmp, os.stat(source).st_mode & 0o777)
        os.replace(tmp, source)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


class _Output:
    """The compacted file as it is written: its position and the running CRC of the data section."""

    def __init__(self, out: BinaryIO) -> None:
        self.out, self.position, self.crc = out, 0, 0

    def write(self, data: bytes) -> int:
        at = self.position
        self.out.write(data)
        self.position += len(data)
        self.crc = zlib.crc32(data, self.crc)
        return at

    def record(self, record: McapRecord) -> int:
        builder = RecordBuilder()
        record.write(builder)
        return self.write(builder.end())  # type: ignore[no-untyped-call]


@dataclass
class _Chunk:
    """The chunk being filled: its records, and per channel the (log time, offset) of its messages."""

    builder: RecordBuilder = field(default_factory=RecordBuilder)
    index: dict[int, list[tuple[int, int]]] = field(default_factory=dict)
    start: int | None = None
    end: int = 0


def _rewrite(source: Path, out: BinaryIO, library: str) -> None:
    """The same messages in chunks of CHUNK_BYTES at zstd level LEVEL, with the summary MCAP readers seek by."""
    output = _Output(out)
    output.write(MCAP_MAGIC)
    output.record(Header(profile=MCAP_PROFILE, library=f"{library} ({LIBRARY_IDENTIFIER})"))
    compressor = zstandard.ZstdCompressor(level=LEVEL)
    schemas: dict[bytes, Schema] = {}
    channels: dict[str, Channel] = {}
    chunk_indexes: list[ChunkIndex] = []
    counts: dict[int, int] = {}
    times: list[int] = []
    chunk = _Chunk()
    for message in Container(source).messages():
        channel = channels.get(message.topic)
        if channel is None:
            schema = schemas.get(message.schema_data)
            if schema is None:
                schema = schemas[message.schema_data] = Schema(id=len(schemas) + 1, name=message.schema_name,
                                                               encoding=message.schema_encoding,
                                                               data=message.schema_data)  # fmt: skip
                schema.write(chunk.builder)
            channel = channels[message.topic] = Channel(id=len(channels) + 1, topic=message.topic,
                                                        message_encoding=message.message_encoding, metadata={},
                                                        schema_id=schema.id)  # fmt: skip
            channel.write(chunk.builder)
        chunk.index.setdefault(channel.id, []).append((message.log_time, chunk.builder.count))
        Message(channel_id=channel.id, log_time=message.log_time, data=message.data,
                publish_time=message.publish_time, sequence=message.sequence).write(chunk.builder)  # fmt: skip
        chunk.start = message.log_time if chunk.start is None else min(chunk.start, message.log_time)
        chunk.end = max(chunk.end, message.log_time)
        counts[channel.id] = counts.get(channel.id, 0) + 1
        times.append(message.log_time)
        if chunk.builder.count >= CHUNK_BYTES:
            chunk_indexes.append(_finish_chunk(output, chunk, compressor))
            chunk = _Chunk()
    if chunk.index:
        chunk_indexes.append(_finish_chunk(output, chunk, compressor))
    output.record(DataEnd(data_section_crc=output.crc))
    _summary(output, list(schemas.values()), list(channels.values()), chunk_indexes,
             Statistics(message_count=len(times), schema_count=len(schemas), channel_count=len(channels),
                        attachment_count=0, metadata_count=0, chunk_count=len(chunk_indexes),
                        message_start_time=min(times, default=0), message_end_time=max(times, default=0),
                        channel_message_counts=counts))  # fmt: skip


def _finish_chunk(output: _Output, chunk: _Chunk, compressor: zstandard.ZstdCompressor) -> ChunkIndex:
    data: bytes = chunk.builder.end()  # type: ignore[no-untyped-call]
    compressed = compressor.compress(data)
    start = output.record(Chunk(compression="zstd", data=compressed, message_start_time=chunk.start or 0,
                                message_end_time=chunk.end, uncompressed_crc=zlib.crc32(data),
                                uncompressed_size=len(data)))  # fmt: skip
    length = output.position - start
    offsets = {channel_id: output.record(MessageIndex(channel_id=channel_id, records=records))
               for channel_id, records in sorted(chunk.index.items())}  # fmt: skip
    return ChunkIndex(chunk_length=length, chunk_start_offset=start, compression="zstd",
                      compressed_size=len(compressed), message_end_time=chunk.end,
                      message_index_length=output.position - start - length, message_index_offsets=offsets,
                      message_start_time=chunk.start or 0, uncompressed_size=len(data))  # fmt: skip


def _summary(output: _Output, schemas: list[Schema], channels: list[Channel], chunk_indexes: list[ChunkIndex],
             statistics: Statistics) -> None:  # fmt: skip
    summary_start = output.position
    output.crc = 0  # from here the CRC is the footer's, over the summary section
    groups: list[tuple[Opcode, int, int]] = []
    for opcode, records in ((Opcode.SCHEMA, schemas), (Opcode.CHANNEL, channels),
                            (Opcode.CHUNK_INDEX, chunk_indexes), (Opcode.STATISTICS, [statistics])):  # fmt: skip
        if records:
            start = output.position
            for record in records:
                output.record(record)
            groups.append((opcode, start, output.position - start))
    offset_start = output.position
    for group, start, length in groups:
        output.record(SummaryOffset(group_opcode=group, group_start=start, group_length=length))
    # The footer's CRC covers the summary section and the footer's own fields before it.
    output.write(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start))
    output.write(struct.pack("<I", output.crc))
    output.write(MCAP_MAGIC)
