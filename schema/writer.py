"""Writing `town` trace files: MCAP, one compact JSON message per record.

`TraceWriter` stamps `seq` (header 0, then consecutive) and flushes a complete zstd chunk every
`flush_every` records, so a process killed even by SIGKILL leaves a file whose flushed records
all read back; such a file lacks the `TraceEnd` and the MCAP footer. A flush reaches the
operating system, not the disk: it survives a killed process, not a power cut; `close` fsyncs.

On a clean `close` the journal (one chunk per `flush_every` records) is compacted into large
chunks in one atomic rename (`schema.compact`): ~1.3 KB a route while live, a few hundred bytes
once closed. Where the file goes (`schema.outputs.StreamedFile`): a new trace is created exclusively at its
path (an existing file is refused), so a killed writer's records are where readers look; with
`force`, an existing file is replaced only by a complete trace, renamed over it on `close`.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterable
from types import TracebackType
from typing import Any, TypeAlias, TypeVar, cast

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from schema.compact import compact
from schema.constants import (
    FOXGLOVE_SCHEMAS,
    KIND_EPISODE,
    KIND_ROUTE,
    KIND_STEP,
    MCAP_PROFILE,
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    TOPIC_BY_KIND,
)
from schema.export import record_json_schema, schema_name
from schema.foxglove import MODEL_BY_TOPIC, FoxgloveMessage, foxglove_json_schema
from schema.outputs import StreamedFile
from schema.records import Episode, Route, RunHeader, Step, TraceEnd

Record: TypeAlias = RunHeader | Route | Step | Episode | TraceEnd
BodyRecord = TypeVar("BodyRecord", bound=Route | Step | Episode)
StrPath: TypeAlias = str | os.PathLike[str]


def _json_bytes(value: Any) -> bytes:
    return json.dumps(value, ensure_ascii=False, separators=(",", ":"), allow_nan=False).encode("utf-8")


class TraceWriter:
    """Writes one trace file: the header at construction, records by `write`, `TraceEnd` at `close`.

    As a context manager it closes the trace on a normal exit; on an exception it calls `abort`,
    so that a run that failed can never pass for a complete one.

    `path` must not exist (`OutputExistsError`) unless `force`; it must not be one of `inputs`;
    an odd path (no such folder, a folder) is an `OutputError`. All three are usage errors.
    """

    def __init__(self, path: StrPath, header: RunHeader, *, flush_every: int = 1, force: bool = False,
                 inputs: Iterable[StrPath | None] = (), compact: bool = True) -> None:  # fmt: skip
        if flush_every < 1:
            raise ValueError(f"flush_every must be >= 1, got {flush_every}")
        self._path = os.fspath(path)
        self._flush_every = flush_every
        self._counts = {KIND_ROUTE: 0, KIND_STEP: 0, KIND_EPISODE: 0}
        self._next_seq = 0
        self._unflushed = 0
        self._closed = False
        self._compact = compact
        # The latest MCAP log time written: a record written without one never goes before it.
        self._latest_ns = 0
        self._library = f"town {header.software_version}"
        # Open for the writer's lifetime, not a block: closed by close() or abort().
        self._output = StreamedFile(self._path, force=force, inputs=inputs)
        self._file = self._output.file
        try:
            # The data-section CRC also covers chunk headers and indexes, which chunk CRCs do not.
            self._mcap = Writer(self._file, compression=CompressionType.ZSTD, enable_data_crcs=True)
            library = f"town {header.software_version} ({LIBRARY_IDENTIFIER})"
            self._mcap.start(profile=MCAP_PROFILE, library=library)
            self._channels: dict[str, int] = {}
            # Optional Foxglove channels, registered on first use (a trace without them is unchanged),
            # with their own MCAP sequence: they take no `seq` from the records.
            self._foxglove: dict[str, int] = {}
            self._foxglove_seq: dict[str, int] = {}
            for kind, topic in TOPIC_BY_KIND.items():
                schema_data = _json_bytes(record_json_schema(kind))
                schema_id = self._mcap.register_schema(schema_name(kind), SCHEMA_ENCODING, schema_data)
                self._channels[kind] = self._mcap.register_channel(topic, MESSAGE_ENCODING, schema_id)
            self._emit(header)
            self.flush()
        except BaseException:
            self._output.discard()  # not even the header was written: leave nothing behind
            raise

    @property
    def path(self) -> str:
        """The file being written."""
        return self._path

    @property
    def closed(self) -> bool:
        """True after `close` or `abort`."""
        return self._closed

    def now(self) -> int:
        """The writer's clock (ns): the wall clock, never before the latest log time written."""
        return max(time.time_ns(), self._latest_ns)

    @property
    def records_written(self) -> int:
        """Records written so far, the header included: the `seq` the next record gets."""
        return self._next_seq

    @property
    def routes_written(self) -> int:
        """`Route` records written so far."""
        return self._counts[KIND_ROUTE]

    @property
    def steps_written(self) -> int:
        """`Step` records written so far."""
        return self._counts[KIND_STEP]

    @property
    def episodes_written(self) -> int:
        """`Episode` records written so far."""
        return self._counts[KIND_EPISODE]

    def write(self, record: BodyRecord, *, log_time_ns: int | None = None) -> BodyRecord:
        """Append `record` with the next `seq`; returns the stamped copy that was written.

        `log_time_ns` is its MCAP log and publish time: the episode's own clock for an episode's
        records (`schema.clock`); None: the moment it is written, or the latest log time written so
        far if that is later (the records of a simulated episode may run ahead of the wall clock).
        Raises TypeError for a `RunHeader` or `TraceEnd` (the writer writes those itself),
        ValueError when closed or when the record holds NaN or an infinity (not JSON).
        """
        if not isinstance(record, Route | Step | Episode):
            raise TypeError(
                f"TraceWriter.write takes Route, Step or Episode, not {type(record).__name__};"
                " the writer writes the run header and the trace end itself"
            )
        self._require_open()
        # model_copy keeps the class; mypy resolves its Self on the TypeVar's bound, hence the cast.
        stamped = cast(BodyRecord, record.model_copy(update={"seq": self._next_seq}))
        if log_time_ns is not None and log_time_ns < 0:
            raise ValueError(f"log_time_ns must be >= 0, got {log_time_ns}")
        self._emit(stamped, log_time_ns)
        self._counts[stamped.kind] += 1
        self._unflushed += 1
        if self._unflushed >= self._flush_every:
            self.flush()
        return stamped

    def write_foxglove(self, topic: str, message: FoxgloveMessage, log_time_ns: int) -> None:
        """Append `message` on the optional Foxglove channel `topic` at `log_time_ns` (also its publish time).

        Not a record: it takes no `seq` and no count in the `TraceEnd`. It is flushed with the next
        record (or `flush`). Raises ValueError for an unknown topic, a message of another type than
        the topic's, a negative time, or when closed.
        """
        self._require_open()
        model = MODEL_BY_TOPIC.get(topic)
        if model is None:
            raise ValueError(f"{topic!r} is not a Foxglove channel; expected one of {', '.join(FOXGLOVE_SCHEMAS)}")
        if not isinstance(message, model):
            raise ValueError(f"{topic} carries {model.__name__}, not {type(message).__name__}")
        if log_time_ns < 0:
            raise ValueError(f"log_time_ns must be >= 0, got {log_time_ns}")
        channel = self._foxglove.get(topic)
        if channel is None:
            schema_data = _json_bytes(foxglove_json_schema(topic))
            schema_id = self._mcap.register_schema(FOXGLOVE_SCHEMAS[topic], SCHEMA_ENCODING, schema_data)
            channel = self._foxglove[topic] = self._mcap.register_channel(topic, MESSAGE_ENCODING, schema_id)
        try:
            data = _json_bytes(message.model_dump(mode="json"))
        except ValueError as exc:
            raise ValueError(f"{self._path}: cannot write a {FOXGLOVE_SCHEMAS[topic]} on {topic}: {exc}") from exc
        sequence = self._foxglove_seq.get(topic, 0)
        self._mcap.add_message(channel, log_time=log_time_ns, data=data, publish_time=log_time_ns, sequence=sequence)
        self._latest_ns = max(self._latest_ns, log_time_ns)
        self._foxglove_seq[topic] = sequence + 1

    def flush(self) -> None:
        """End the current chunk and hand every record written so far to the operating system."""
        self._require_open()
        self._mcap.flush()  # type: ignore[no-untyped-call]
        self._unflushed = 0

    def close(self, **end_fields: object) -> TraceEnd | None:
        """Write the `TraceEnd` with the per-kind counts and the MCAP footer, compact (unless the
        writer was made with `compact=False`), fsync, and (with `force` over an existing file)
        rename the trace into place; returns the TraceEnd.

        Idempotent: closing a closed (or aborted) writer does nothing and returns None.
        """
        if self._closed:
            return None
        counts = self._counts
        routes, steps, episodes = counts[KIND_ROUTE], counts[KIND_STEP], counts[KIND_EPISODE]
        # `end_fields`: further TraceEnd fields (`town trace recover` marks what it rewrote).
        end = TraceEnd.model_validate({**end_fields, "seq": self._next_seq, "routes": routes, "steps": steps,
                                       "episodes": episodes})  # fmt: skip
        try:
            self._emit(end)
            self._mcap.finish()  # type: ignore[no-untyped-call]
            if self._compact:
                self._file.flush()
                compact(self._output.path, library=self._library)
        except BaseException:
            self._closed = True
            self._output.abort()
            raise
        self._closed = True
        if self._output.staged is not None:  # replacing a trace: its signature signs the old bytes
            from schema.signing import drop_signature

            try:
                drop_signature(self._output.dest)
            except BaseException:
                self._output.abort()
                raise
        self._output.commit()
        return end

    def abort(self) -> None:
        """Flush what was written and close the file without `TraceEnd` or MCAP footer.

        The file then reads as truncated: every record written before is yielded, then
        `TraceTruncatedError`. It stays at `path`, or, when it was to replace an existing file,
        beside it as `.<name>.<random>.partial` (the old file intact). Idempotent.
        """
        if self._closed:
            return
        try:
            self._mcap.flush()  # type: ignore[no-untyped-call]
        finally:
            self._closed = True
            self._output.abort()

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def _require_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self._path}: the trace writer is closed")

    def _emit(self, record: Record, log_time_ns: int | None = None) -> None:
        try:
            data = _json_bytes(record.model_dump(mode="json"))
        except ValueError as exc:
            raise ValueError(f"{self._path}: cannot write {record.kind} seq {self._next_seq}: {exc}") from exc
        now = self.now() if log_time_ns is None else log_time_ns
        self._latest_ns = max(self._latest_ns, now)
        channel = self._channels[record.kind]
        self._mcap.add_message(channel, log_time=now, data=data, publish_time=now, sequence=self._next_seq)
        self._next_seq += 1


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------
