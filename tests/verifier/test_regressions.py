"""Regressions for verifier findings: each was a tampered or damaged trace that once slipped through."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.writer import CompressionType, Writer

from schema.constants import MCAP_PROFILE, SCHEMA_ENCODING, TOPIC_BY_KIND
from schema.export import record_json_schema, schema_name
from tests.verifier.conftest import Traces
from tests.verifier.tamper import read_messages, write_messages
from verifier import cli as verify_cli
from verifier.scan import check_file

LAX_VALUES = [
    ("bool as string", "admitted", "true"),
    ("int as string", "candidates.0.clip_rank", "1"),
    ("bool as int", "checks.0.eligible", 0),
]  # fmt: skip


def _set(data: dict[str, object], dotted: str, value: object) -> None:
    *path, last = dotted.split(".")
    node: object = data
    for part in path:
        node = node[int(part)] if isinstance(node, list) else node[part]  # type: ignore[index]
    node[int(last) if isinstance(node, list) else last] = value  # type: ignore[index]


@pytest.mark.parametrize(("field", "value"), [c[1:] for c in LAX_VALUES], ids=[c[0] for c in LAX_VALUES])
def test_values_the_json_schema_rejects_are_malformed(traces: Traces, tmp_path: Path, field: str,
                                                      value: object) -> None:  # fmt: skip
    messages = read_messages(traces.strict)
    i = next(i for i, m in enumerate(messages) if m.topic == "/town/route" and isinstance(m.data, dict)
             and m.data["checks"] and m.data["candidates"])  # fmt: skip
    data = json.loads(json.dumps(messages[i].data))
    _set(data, field, value)
    messages[i] = messages[i]._replace(data=data)
    report = check_file(write_messages(tmp_path / "lax.mcap", messages))
    assert report.exit_code == 2
    assert report.tallies["S1"].offenders[0].route_id == data["route_id"]


def test_a_channel_declaring_another_encoding_is_malformed(traces: Traces, tmp_path: Path) -> None:
    messages = read_messages(traces.strict)
    dst = tmp_path / "cbor.mcap"
    with open(dst, "wb") as handle:
        writer = Writer(handle, compression=CompressionType.ZSTD)
        writer.start(profile=MCAP_PROFILE, library="test")
        channels = {}
        for kind, topic in TOPIC_BY_KIND.items():
            schema = json.dumps(record_json_schema(kind)).encode()
            sid = writer.register_schema(schema_name(kind), SCHEMA_ENCODING, schema)
            channels[topic] = writer.register_channel(topic, "cbor" if topic == "/town/route" else "json", sid)
        for n, m in enumerate(messages):
            writer.add_message(channels[m.topic], log_time=n, publish_time=n, sequence=m.seq,
                               data=json.dumps(m.data, separators=(",", ":")).encode())  # fmt: skip
        writer.finish()  # type: ignore[no-untyped-call]
    report = check_file(dst)
    assert report.exit_code == 2
    assert report.error is not None and "cbor" in report.error and str(dst) in report.error


def test_an_unreadable_header_is_one_finding_not_one_per_record(traces: Traces, tmp_path: Path) -> None:
    messages = read_messages(traces.strict)
    header = dict(messages[0].data)  # type: ignore[arg-type]
    header["schema_version"] = "2.0"
    messages[0] = messages[0]._replace(data=header)
    report = check_file(write_messages(tmp_path / "v2.mcap", messages))
    assert report.exit_code == 2
    assert report.tallies["S1"].violations == 2  # the version, and the first record it leaves headless


def test_s1_counts_every_record_checked(traces: Traces) -> None:
    report = check_file(traces.strict)
    assert report.tallies["S1"].checked == report.routes + 2  # header and trace_end


@pytest.mark.slow
def test_a_worker_error_with_jobs_two_exits_instead_of_hanging(traces: Traces, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    bad = tmp_path / "bad_memory.json"
    bad.write_text('{"format": "x"}', encoding="utf-8")
    args = [str(traces.strict), str(traces.paper), "--recompute", "--memory", str(bad), "--jobs", "2"]
    assert verify_cli.main(args) == 2
    assert str(bad) in capsys.readouterr().err
