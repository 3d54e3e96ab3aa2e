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
import tempfile
from pathlib import Path
from typing import BinaryIO

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from schema.constants import MCAP_PROFILE
from schema.container import Container

# Uncompressed bytes per chunk of a compacted trace: large enough that zstd sees many records,
# small enough that a reader holds one chunk at a time in a few MiB.
CHUNK_BYTES = 4 * 1024 * 1024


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


def _rewrite(source: Path, out: BinaryIO, library: str) -> None:
    container = Container(source)
    writer = Writer(out, compression=CompressionType.ZSTD, chunk_size=CHUNK_BYTES, enable_data_crcs=True)
    writer.start(profile=MCAP_PROFILE, library=f"{library} ({LIBRARY_IDENTIFIER})")
    channels: dict[str, int] = {}
    schemas: dict[bytes, int] = {}
    for message in container.messages():
        channel = channels.get(message.topic)
        if channel is None:
            schema = schemas.get(message.schema_data)
            if schema is None:
                schema = schemas[message.schema_data] = writer.register_schema(
                    message.schema_name, message.schema_encoding, message.schema_data
                )
            channel = channels[message.topic] = writer.register_channel(message.topic, message.message_encoding, schema)
        writer.add_message(channel, log_time=message.log_time, data=message.data, publish_time=message.publish_time,
                           sequence=message.sequence)  # fmt: skip
    writer.finish()  # type: ignore[no-untyped-call]
