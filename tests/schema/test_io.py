"""Trace I/O: write-then-read, seq stamping, an independent MCAP reader, kill safety, damaged files."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from schema.constants import (
    KIND_BY_TOPIC,
    MCAP_PROFILE,
    TOPIC_END,
    TOPIC_EPISODE,
    TOPIC_ROUTE,
    TOPIC_RUN,
    TOPIC_STEP,
)
from schema.errors import SchemaVersionError, TraceError, TraceTruncatedError
from schema.export import record_json_schema, schema_name
from schema.io import RawMessage, TraceWriter, iter_trace, read_trace
from schema.records import Route, RunHeader, TraceEnd

from .test_records import make_body, make_episode, make_header, make_route, make_step

REPO_ROOT = Path(__file__).resolve().parents[2]


def write_trace(path: Path, routes: int = 3, *, flush_every: int = 1) -> list[Route]:
    """A complete trace of `routes` routes; returns the stamped routes."""
    with TraceWriter(path, make_header(), flush_every=flush_every, compact=False) as writer:
        return [writer.write(make_route(f"route-{i:04d}")) for i in range(routes)]


def collect(path: Path) -> tuple[list[Any], BaseException | None]:
    """The records iter_trace yields before it raises, and what it raised."""
    seen: list[Any] = []
    try:
        for record in iter_trace(path):
            seen.append(record)
    except TraceError as exc:
        return seen, exc
    return seen, None


# ---------------------------------------------------------------------------------------------
# Write, then read
# ---------------------------------------------------------------------------------------------


def test_every_record_kind_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    header = make_header()
    with TraceWriter(path, header, compact=False) as writer:
        written = [writer.write(record) for record in make_body()]
    contents = read_trace(path)
    assert contents.header == header
    assert [*contents.routes, *contents.steps, *contents.episodes] == [
        *[r for r in written if isinstance(r, Route)],
        *[r for r in written if r.kind == "step"],
        *[r for r in written if r.kind == "episode"],
    ]
    assert list(iter_trace(path))[1:-1] == written


def test_seq_is_stamped_and_trace_end_counts_kinds(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    body = make_body()
    assert all(record.seq == 0 for record in body)
    with TraceWriter(path, make_header(), flush_every=2, compact=False) as writer:
        stamped = [writer.write(record) for record in body]
        assert (writer.routes_written, writer.steps_written, writer.episodes_written) == (2, 2, 1)
        assert writer.records_written == 1 + len(body)
    assert [record.seq for record in stamped] == list(range(1, len(body) + 1))
    assert [record.model_copy(update={"seq": 0}) for record in stamped] == body
    records = list(iter_trace(path))
    assert [record.seq for record in records] == list(range(len(body) + 2))
    assert records[-1] == TraceEnd(seq=len(body) + 1, routes=2, steps=2, episodes=1)


def test_close_returns_the_trace_end_and_is_idempotent(tmp_path: Path) -> None:
    writer = TraceWriter(tmp_path / "run.mcap", make_header(), compact=False)
    writer.write(make_episode())
    assert writer.close() == TraceEnd(seq=2, routes=0, steps=0, episodes=1)
    assert writer.closed and writer.close() is None


def test_independent_mcap_reader_reads_every_message(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with TraceWriter(path, make_header(), compact=False) as writer:
        for record in make_body():
            writer.write(record)
    with open(path, "rb") as handle:
        reader = make_reader(handle)
        assert reader.get_header().profile == MCAP_PROFILE
        messages = list(reader.iter_messages())
        summary = reader.get_summary()
    assert summary is not None
    topics = [channel.topic for _, channel, _ in messages]
    assert topics == [TOPIC_RUN, TOPIC_ROUTE, TOPIC_STEP, TOPIC_STEP, TOPIC_EPISODE, TOPIC_ROUTE, TOPIC_END]
    for schema, channel, message in messages:
        assert schema is not None and schema.encoding == "jsonschema"
        kind = KIND_BY_TOPIC[channel.topic]
        assert schema.name == schema_name(kind)
        assert json.loads(schema.data) == record_json_schema(kind)
        assert channel.message_encoding == "json"
        body = json.loads(message.data)
        assert body["kind"] == kind and body["seq"] == message.sequence
    assert {schema.encoding for schema in summary.schemas.values()} == {"jsonschema"}
    assert len(summary.schemas) == len(summary.channels) == 5


def test_messages_are_compact_utf8_json(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with TraceWriter(path, make_header(), compact=False) as writer:
        route = writer.write(make_route(instruction="lege die Schüssel auf den Teller"))
    with open(path, "rb") as handle:
        data = [message.data for _, _, message in make_reader(handle).iter_messages()][1]
    compact = json.dumps(route.model_dump(mode="json"), ensure_ascii=False, separators=(",", ":"))
    assert data == compact.encode("utf-8") and "Schüssel".encode() in data


# ---------------------------------------------------------------------------------------------
# Writer misuse
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "record",
    [make_header(), TraceEnd(routes=0, steps=0, episodes=0)],
    ids=["run_header", "trace_end"],
)
def test_writer_refuses_header_and_end(tmp_path: Path, record: Any) -> None:
    with (
        TraceWriter(tmp_path / "run.mcap", make_header(), compact=False) as writer,
        pytest.raises(TypeError, match="itself"),
    ):
        writer.write(record)


def test_nan_never_reaches_a_trace(tmp_path: Path) -> None:
    # The records refuse NaN when built; a NaN slipped in without validation is refused by the writer.
    with pytest.raises(ValueError, match="finite number"):
        make_step(action=(math.nan,))
    with TraceWriter(tmp_path / "run.mcap", make_header(), compact=False) as writer:
        sneaked = make_step().model_copy(update={"action": (math.nan,)})
        with pytest.raises(ValueError, match="step seq 1"):
            writer.write(sneaked)
        assert writer.records_written == 1 and writer.steps_written == 0
        assert writer.write(make_step()).seq == 1


def test_writer_refuses_writes_after_close_and_bad_flush_every(tmp_path: Path) -> None:
    writer = TraceWriter(tmp_path / "run.mcap", make_header(), compact=False)
    writer.close()
    with pytest.raises(ValueError, match="closed"):
        writer.write(make_route())
    with pytest.raises(ValueError, match="flush_every"):
        TraceWriter(tmp_path / "other.mcap", make_header(), flush_every=0, compact=False)


def test_exception_in_with_block_leaves_a_truncated_file(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    with pytest.raises(KeyError), TraceWriter(path, make_header(), flush_every=10, compact=False) as writer:
        writer.write(make_route("route-a"))
        writer.write(make_route("route-b"))
        raise KeyError("boom")
    seen, error = collect(path)
    assert [record.kind for record in seen] == ["run_header", "route", "route"]
    assert type(error) is TraceTruncatedError


# ---------------------------------------------------------------------------------------------
# Kill safety
# ---------------------------------------------------------------------------------------------

KILLED_WRITER = """
import os, sys
from schema.io import TraceWriter
from schema.records import Route, RunHeader
path, header, route, count, flush_every = sys.argv[1:]
writer = TraceWriter(path, RunHeader.model_validate_json(header), flush_every=int(flush_every), compact=False)
for i in range(int(count)):
    writer.write(Route.model_validate_json(route).model_copy(update={"route_id": f"route-{i}"}))
os._exit(0)
"""


@pytest.mark.parametrize(
    ("count", "flush_every", "readable"),
    [(5, 1, 5), (7, 3, 6), (2, 5, 0)],
    ids=["flush_every_record", "flush_every_3", "killed_before_first_flush"],
)
def test_killed_writer_leaves_every_flushed_record(
    tmp_path: Path, count: int, flush_every: int, readable: int
) -> None:
    path = tmp_path / "killed.mcap"
    args = [
        str(path),
        make_header().model_dump_json(),
        make_route().model_dump_json(),
        str(count),
        str(flush_every),
    ]
    subprocess.run([sys.executable, "-c", KILLED_WRITER, *args], cwd=REPO_ROOT, check=True, timeout=60)
    seen, error = collect(path)
    assert seen[0].kind == "run_header"
    assert [record.route_id for record in seen[1:]] == [f"route-{i}" for i in range(readable)]
    assert [record.seq for record in seen] == list(range(readable + 1))
    assert type(error) is TraceTruncatedError
    assert str(path) in str(error) and "\n" not in str(error)


def test_copy_of_an_open_trace_reads_as_truncated(tmp_path: Path) -> None:
    path, copy = tmp_path / "live.mcap", tmp_path / "copy.mcap"
    with TraceWriter(path, make_header(), compact=False) as writer:
        written = [writer.write(make_route(f"route-{i}")) for i in range(4)]
        shutil.copyfile(path, copy)
    seen, error = collect(copy)
    assert seen[1:] == written
    assert type(error) is TraceTruncatedError and "without the MCAP footer" in str(error)


# ---------------------------------------------------------------------------------------------
# Damaged and malformed files
# ---------------------------------------------------------------------------------------------


def write_raw(
    path: Path,
    messages: list[tuple[str, Any]],
    *,
    finish: bool = True,
    profile: str = MCAP_PROFILE,
    message_encoding: str = "json",
    schema_encoding: str = "jsonschema",
) -> None:
    """An MCAP file written with the bare mcap Writer: (topic, JSON value or raw bytes) per message."""
    with open(path, "wb") as handle:
        writer = Writer(handle)
        writer.start(profile=profile)
        channels: dict[str, int] = {}
        for sequence, (topic, value) in enumerate(messages):
            if topic not in channels:
                kind = KIND_BY_TOPIC.get(topic, "route")
                # The schema this version ships: a bare `{}` is itself a finding (see schema.embedded).
                embedded = json.dumps(record_json_schema(kind)).encode()
                schema_id = writer.register_schema(schema_name(kind), schema_encoding, embedded)
                channels[topic] = writer.register_channel(topic, message_encoding, schema_id)
            data = value if isinstance(value, bytes) else json.dumps(value).encode()
            writer.add_message(
                channels[topic], log_time=sequence, data=data, publish_time=sequence, sequence=sequence
            )
        if finish:
            writer.finish()  # type: ignore[no-untyped-call]


def header_json(**changes: Any) -> dict[str, Any]:
    return {**make_header().model_dump(mode="json"), **changes}


def route_json(seq: int = 1, **changes: Any) -> dict[str, Any]:
    return {**make_route().model_dump(mode="json"), "seq": seq, **changes}


def end_json(seq: int, routes: int = 0) -> dict[str, Any]:
    return TraceEnd(seq=seq, routes=routes, steps=0, episodes=0).model_dump(mode="json")


def chunk_bounds(path: Path, index: int) -> tuple[int, int, int]:
    """(start, length, compressed size) of the index-th chunk of a complete trace."""
    with open(path, "rb") as handle:
        summary = make_reader(handle).get_summary()
    assert summary is not None
    chunk = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[index]
    return chunk.chunk_start_offset, chunk.chunk_length, chunk.compressed_size


def empty_file(path: Path) -> None:
    path.write_bytes(b"")


def not_mcap(path: Path) -> None:
    path.write_text('{"kind": "run_header"}\n', encoding="utf-8")


def truncated_in_magic(path: Path) -> None:
    path.write_bytes(b"\x89MCA")


def truncated_mid_chunk(path: Path) -> None:
    write_trace(path, routes=3)
    start, length, _ = chunk_bounds(path, 2)
    path.write_bytes(path.read_bytes()[: start + length // 2])


def truncated_in_summary(path: Path) -> None:
    write_trace(path, routes=3)
    path.write_bytes(path.read_bytes()[:-40])


def flipped_byte_in_chunk(path: Path) -> None:
    write_trace(path, routes=3)
    start, length, compressed = chunk_bounds(path, 2)
    data = bytearray(path.read_bytes())
    data[start + length - compressed // 2] ^= 0x01
    path.write_bytes(bytes(data))


def flipped_byte_in_chunk_header(path: Path) -> None:
    write_trace(path, routes=3)
    start, _, _ = chunk_bounds(path, 2)
    data = bytearray(path.read_bytes())
    data[start + 9] ^= 0x01  # message_start_time: outside the chunk CRC, inside the data-section CRC
    path.write_bytes(bytes(data))


def trailing_bytes(path: Path) -> None:
    write_trace(path, routes=1)
    path.write_bytes(path.read_bytes() + b"junk")


def no_trace_end(path: Path) -> None:
    write_raw(path, [(TOPIC_RUN, header_json()), (TOPIC_ROUTE, route_json())])


def no_records(path: Path) -> None:
    write_raw(path, [])


def wrong_profile(path: Path) -> None:
    write_raw(path, [(TOPIC_RUN, header_json()), (TOPIC_END, end_json(1))], profile="ros2")


def wrong_schema_version(path: Path) -> None:
    with TraceWriter(path, make_header(schema_version="2.0"), compact=False):
        pass


def unparsable_schema_version(path: Path) -> None:
    write_raw(path, [(TOPIC_RUN, header_json(schema_version="one")), (TOPIC_END, end_json(1))])


def unknown_topic(path: Path) -> None:
    write_raw(path, [(TOPIC_RUN, header_json()), ("/town/bogus", route_json()), (TOPIC_END, end_json(2))])


def wrong_message_encoding(path: Path) -> None:
    write_raw(path, [(TOPIC_RUN, header_json()), (TOPIC_END, end_json(1))], message_encoding="cbor")


def wrong_schema_encoding(path: Path) -> None:
    write_raw(path, [(TOPIC_RUN, header_json()), (TOPIC_END, end_json(1))], schema_encoding="protobuf")


def string_where_float_belongs(path: Path) -> None:
    route = route_json()
    route["candidates"][0]["similarity"] = "high"
    write_raw(path, [(TOPIC_RUN, header_json()), (TOPIC_ROUTE, route), (TOPIC_END, end_json(2, routes=1))])


def kind_differs_from_topic(path: Path) -> None:
    step = {**make_step().model_dump(mode="json"), "seq": 1}
    write_raw(path, [(TOPIC_RUN, header_json()), (TOPIC_ROUTE, step), (TOPIC_END, end_json(2))])


def invalid_json(path: Path) -> None:
    write_raw(
        path, [(TOPIC_RUN, header_json()), (TOPIC_ROUTE, b'{"kind": "route", '), (TOPIC_END, end_json(2))]
    )


def nan_in_json(path: Path) -> None:
    route = route_json()
    route["candidates"][0]["similarity"] = math.nan
    write_raw(path, [(TOPIC_RUN, header_json()), (TOPIC_ROUTE, route), (TOPIC_END, end_json(2, routes=1))])


def second_run_header(path: Path) -> None:
    write_raw(path, [(TOPIC_RUN, header_json()), (TOPIC_RUN, header_json()), (TOPIC_END, end_json(2))])


def missing_run_header(path: Path) -> None:
    write_raw(path, [(TOPIC_ROUTE, route_json(0)), (TOPIC_END, end_json(1, routes=1))])


def record_after_trace_end(path: Path) -> None:
    write_raw(path, [(TOPIC_RUN, header_json()), (TOPIC_END, end_json(1)), (TOPIC_ROUTE, route_json(2))])


def missing_file(path: Path) -> None:
    pass


# (name, make the file, error class, records yielded before it, text in the message)
MALFORMED: list[tuple[str, Callable[[Path], None], type[TraceError], int, str]] = [
    ("empty_file", empty_file, TraceError, 0, "byte 0: empty file"),
    ("not_mcap", not_mcap, TraceError, 0, "byte 0: not an MCAP file"),
    ("missing_file", missing_file, TraceError, 0, "file: cannot read: No such file"),
    ("truncated_in_magic", truncated_in_magic, TraceTruncatedError, 0, "inside the MCAP magic"),
    (
        "truncated_mid_chunk",
        truncated_mid_chunk,
        TraceTruncatedError,
        2,
        "inside an MCAP record after 2 records",
    ),
    ("truncated_in_summary", truncated_in_summary, TraceTruncatedError, 5, "after 5 records"),
    ("flipped_byte_in_chunk", flipped_byte_in_chunk, TraceError, 2, "corrupted chunk"),
    (
        "flipped_byte_in_chunk_header",
        flipped_byte_in_chunk_header,
        TraceError,
        5,
        "crc validation failed in DataEnd",
    ),
    ("trailing_bytes", trailing_bytes, TraceError, 3, "4 unexpected bytes after the MCAP footer"),
    (
        "no_trace_end",
        no_trace_end,
        TraceTruncatedError,
        2,
        "end of file: no trace_end record after 2 records",
    ),
    ("no_records", no_records, TraceError, 0, "end of file: no records"),
    ("wrong_profile", wrong_profile, TraceError, 0, "MCAP profile is 'ros2'"),
    (
        "wrong_schema_version",
        wrong_schema_version,
        SchemaVersionError,
        0,
        "record 0 (/town/run, seq 0): field 'schema_version': '2.0' has major 2, this reader reads 1",
    ),
    (
        "unparsable_schema_version",
        unparsable_schema_version,
        SchemaVersionError,
        0,
        "'one' is not 'major.minor'",
    ),
    ("unknown_topic", unknown_topic, TraceError, 1, "record 1 (/town/bogus, seq 1): unknown topic"),
    ("wrong_message_encoding", wrong_message_encoding, TraceError, 0, "message encoding is 'cbor'"),
    ("wrong_schema_encoding", wrong_schema_encoding, TraceError, 0, "schema encoding is 'protobuf'"),
    (
        "string_where_float_belongs",
        string_where_float_belongs,
        TraceError,
        1,
        "record 1 (/town/route, seq 1): field 'candidates.0.similarity': Input should be a valid number",
    ),
    ("kind_differs_from_topic", kind_differs_from_topic, TraceError, 1, "kind 'step', expected 'route'"),
    ("invalid_json", invalid_json, TraceError, 1, "record 1 (/town/route, seq 1): Invalid JSON"),
    ("nan_in_json", nan_in_json, TraceError, 1, "not JSON: contains NaN"),
    ("second_run_header", second_run_header, TraceError, 1, "record 1 (/town/run, seq 1): second run header"),
    (
        "missing_run_header",
        missing_run_header,
        TraceError,
        0,
        "record 0 (/town/route, seq 0): missing run header",
    ),
    ("record_after_trace_end", record_after_trace_end, TraceError, 2, "record after the trace_end record"),
]


@pytest.mark.parametrize(
    ("make", "error", "yielded", "text"),
    [case[1:] for case in MALFORMED],
    ids=[case[0] for case in MALFORMED],
)
def test_malformed_trace_raises_a_precise_one_line_error(
    tmp_path: Path, make: Callable[[Path], None], error: type[TraceError], yielded: int, text: str
) -> None:
    path = tmp_path / "bad.mcap"
    make(path)
    seen, raised = collect(path)
    assert type(raised) is error, raised
    message = str(raised)
    assert message.startswith(f"{path}: ") and text in message
    assert len(message.splitlines()) == 1
    assert len(seen) == yielded


def test_truncated_in_summary_has_yielded_the_whole_trace(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    truncated_in_summary(path)
    seen, error = collect(path)
    assert [record.kind for record in seen] == ["run_header", "route", "route", "route", "trace_end"]
    assert type(error) is TraceTruncatedError


def test_newlines_in_problems_are_escaped(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    write_raw(path, [(TOPIC_RUN, header_json()), ("/town/a\nb", route_json())])
    _, error = collect(path)
    assert error is not None and "\n" not in str(error) and "/town/a\\nb" in str(error)


# ---------------------------------------------------------------------------------------------
# Lenient streaming
# ---------------------------------------------------------------------------------------------


def test_lenient_mode_yields_raw_objects_that_fail_validation(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    string_where_float_belongs(path)
    raw = list(iter_trace(path, validate=False))
    assert [(m.topic, m.seq) for m in raw] == [(TOPIC_RUN, 0), (TOPIC_ROUTE, 1), (TOPIC_END, 2)]
    assert isinstance(raw[1], RawMessage) and raw[1].data["candidates"][0]["similarity"] == "high"
    assert RunHeader.model_validate(raw[0].data) == make_header()


def test_lenient_mode_still_reports_container_damage(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    truncated_mid_chunk(path)
    seen = []
    with pytest.raises(TraceTruncatedError):
        for message in iter_trace(path, validate=False):
            seen.append(message)
    assert [m.topic for m in seen] == [TOPIC_RUN, TOPIC_ROUTE]


def test_lenient_mode_refuses_a_message_that_is_not_an_object(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    write_raw(path, [(TOPIC_RUN, header_json()), (TOPIC_ROUTE, [1, 2])])
    with pytest.raises(TraceError, match=r"record 1 \(/town/route, seq 1\): message is a JSON list"):
        list(iter_trace(path, validate=False))
