"""Malformed inputs, by name: each exits 2 with one line that names the file, and keeps what came before."""

from __future__ import annotations

import json
import random
from collections.abc import Callable
from pathlib import Path

import pytest

from schema.constants import TOPIC_END, TOPIC_ROUTE, TOPIC_STEP
from schema.io import TraceWriter, read_trace
from tests.verifier.conftest import Traces
from tests.verifier.tamper import Message, chunk_payloads, read_messages, write_messages
from verifier.cli import main

Build = Callable[[Traces, Path], Path]


def _messages(traces: Traces, dst: Path, edit: Callable[[list[Message]], object]) -> Path:
    """The task_prior trace (10 routes) with its message list edited."""
    messages = read_messages(traces.task_prior)
    edit(messages)
    return write_messages(dst, messages)


def _route_at(messages: list[Message], n: int) -> int:
    return [i for i, m in enumerate(messages) if m.topic == TOPIC_ROUTE][n]


def _edit_data(n: int, change: Callable[[dict[str, object]], object]) -> Callable[[list[Message]], None]:
    """Edit the JSON of route n (n = -1: the header)."""

    def edit(messages: list[Message]) -> None:
        i = 0 if n < 0 else _route_at(messages, n)
        data = json.loads(json.dumps(messages[i].data))
        change(data)
        messages[i] = messages[i]._replace(data=data)

    return edit


def empty(traces: Traces, dst: Path) -> Path:
    dst.write_bytes(b"")
    return dst


def random_bytes(traces: Traces, dst: Path) -> Path:
    dst.write_bytes(random.Random(7).randbytes(4096))
    return dst


def json_renamed(traces: Traces, dst: Path) -> Path:
    dst.write_text(json.dumps({"kind": "run_header", "schema_version": "1.0"}), encoding="utf-8")
    return dst


def inside_the_magic(traces: Traces, dst: Path) -> Path:
    dst.write_bytes(traces.task_prior.read_bytes()[:5])
    return dst


def truncated(traces: Traces, dst: Path) -> Path:
    span = chunk_payloads(traces.task_prior)[6]
    dst.write_bytes(traces.task_prior.read_bytes()[: (span.start + span.end) // 2])
    return dst


def foreign_profile(traces: Traces, dst: Path) -> Path:
    return write_messages(dst, read_messages(traces.task_prior), profile="ros2")


def writer_aborted(traces: Traces, dst: Path) -> Path:
    contents = read_trace(traces.task_prior)
    writer = TraceWriter(dst, contents.header, compact=False)
    for route in contents.routes[:4]:
        writer.write(route)
    writer.abort()
    return dst


def schema_version_2(traces: Traces, dst: Path) -> Path:
    return _messages(traces, dst, _edit_data(-1, lambda d: d.update(schema_version="2.0")))


def schema_version_garbled(traces: Traces, dst: Path) -> Path:
    return _messages(traces, dst, _edit_data(-1, lambda d: d.update(schema_version="one")))


def unknown_topic(traces: Traces, dst: Path) -> Path:
    def edit(messages: list[Message]) -> None:
        i = _route_at(messages, 5)
        messages[i] = messages[i]._replace(topic="/town/plan")

    return _messages(traces, dst, edit)


def kind_does_not_match_topic(traces: Traces, dst: Path) -> Path:
    def edit(messages: list[Message]) -> None:
        i = _route_at(messages, 5)
        messages[i] = messages[i]._replace(topic=TOPIC_STEP)

    return _messages(traces, dst, edit)


def string_for_a_float(traces: Traces, dst: Path) -> Path:
    def change(d: dict[str, object]) -> None:
        candidates = d["candidates"]
        assert isinstance(candidates, list) and candidates
        candidates[0]["similarity"] = "very similar"

    # Route 5 of the task_prior trace (label spatial_red_stick) is admitted: it has candidates.
    return _messages(traces, dst, _edit_data(5, change))


def missing_field(traces: Traces, dst: Path) -> Path:
    return _messages(traces, dst, _edit_data(5, lambda d: d.pop("resolved_prompt")))


def extra_field(traces: Traces, dst: Path) -> Path:
    return _messages(traces, dst, _edit_data(5, lambda d: d.update(note="added later")))


def not_json(traces: Traces, dst: Path) -> Path:
    def edit(messages: list[Message]) -> None:
        i = _route_at(messages, 5)
        messages[i] = messages[i]._replace(data=b'{"kind": "route", ')

    return _messages(traces, dst, edit)


def json_array(traces: Traces, dst: Path) -> Path:
    def edit(messages: list[Message]) -> None:
        i = _route_at(messages, 5)
        messages[i] = messages[i]._replace(data=b"[1, 2, 3]")

    return _messages(traces, dst, edit)


def nan_score(traces: Traces, dst: Path) -> Path:
    def edit(messages: list[Message]) -> None:
        i = _route_at(messages, 5)
        text = json.dumps(messages[i].data, separators=(",", ":"))
        data = json.loads(text)
        score = data["candidates"][0]["score"]
        messages[i] = messages[i]._replace(data=text.replace(json.dumps(score), "NaN", 1).encode("utf-8"))

    return _messages(traces, dst, edit)


def second_header(traces: Traces, dst: Path) -> Path:
    def edit(messages: list[Message]) -> None:
        i = _route_at(messages, 5)
        messages.insert(i, messages[0]._replace(seq=messages[i].seq))

    return _messages(traces, dst, edit)


def header_missing(traces: Traces, dst: Path) -> Path:
    return _messages(traces, dst, lambda messages: messages.pop(0))


def header_last(traces: Traces, dst: Path) -> Path:
    def edit(messages: list[Message]) -> None:
        messages.insert(len(messages) - 1, messages.pop(0))

    return _messages(traces, dst, edit)


def no_trace_end(traces: Traces, dst: Path) -> Path:
    def edit(messages: list[Message]) -> None:
        assert messages[-1].topic == TOPIC_END
        messages.pop()

    return _messages(traces, dst, edit)


# name -> (builder, whether routes before the damage are still counted).
MALFORMED: dict[str, tuple[Build, bool]] = {
    "empty file": (empty, False),
    "random bytes": (random_bytes, False),
    "json renamed .mcap": (json_renamed, False),
    "ends inside the magic": (inside_the_magic, False),
    "cut in the middle": (truncated, True),
    "foreign mcap profile": (foreign_profile, False),
    "writer aborted": (writer_aborted, True),
    "schema version 2.0": (schema_version_2, False),
    "schema version garbled": (schema_version_garbled, False),
    "unknown topic": (unknown_topic, True),
    "kind does not match topic": (kind_does_not_match_topic, True),
    "string where a float belongs": (string_for_a_float, True),
    "required field missing": (missing_field, True),
    "field not in the schema": (extra_field, True),
    "message not json": (not_json, True),
    "message a json array": (json_array, True),
    "NaN score": (nan_score, True),
    "second run header": (second_header, True),
    "run header missing": (header_missing, False),
    "run header last": (header_last, False),
    "no trace_end": (no_trace_end, True),
}
# Known bugs: every test of these inputs is a strict xfail, so that a fix shows up as XPASS.
BUGS: dict[str, str] = {}
# The scanner's own S1 findings print their reason without the file: with several files, the reader of
# the table cannot tell which one is malformed.
NAMELESS: frozenset[str] = frozenset()
NAMELESS_REASON = (
    "verifier/scan.py: S1 findings reported as malformed (report.add(..., malformed=True)) do not name the "
    "file: the table's 'unreadable or malformed:' line then says which record, not which trace"
)


def cases(names: list[str], extra: dict[str, str] | None = None) -> list[object]:
    """`names` as parameters, the known bugs (and `extra`) marked as strict xfails."""
    known = {**BUGS, **(extra or {})}
    return [pytest.param(n, id=n, marks=[pytest.mark.xfail(strict=True, reason=known[n])] if n in known else [])
            for n in names]  # fmt: skip


def build(traces: Traces, tmp_path: Path, name: str) -> Path:
    return MALFORMED[name][0](traces, tmp_path / "bad.mcap")


@pytest.mark.parametrize("name", cases(list(MALFORMED)))
def test_malformed_input_exits_2(traces: Traces, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                 name: str) -> None:  # fmt: skip
    path = build(traces, tmp_path, name)
    assert main([str(path)]) == 2
    out, err = capsys.readouterr()
    problems = [line for line in (out + err).splitlines() if line.startswith("unreadable or malformed: ")]
    assert len(problems) == 1


@pytest.mark.parametrize("name", cases(list(MALFORMED), dict.fromkeys(NAMELESS, NAMELESS_REASON)))
def test_exactly_one_line_names_the_malformed_file(traces: Traces, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str], name: str) -> None:  # fmt: skip
    path = build(traces, tmp_path, name)
    assert main([str(path)]) == 2
    out, err = capsys.readouterr()
    assert len([line for line in (out + err).splitlines() if str(path) in line]) == 1


@pytest.mark.parametrize("name", cases([n for n, (_, keeps) in MALFORMED.items() if keeps]))
def test_routes_before_the_damage_are_counted(traces: Traces, tmp_path: Path, name: str) -> None:
    path = build(traces, tmp_path, name)
    report_path = tmp_path / "report.json"
    assert main([str(path), "--json", str(report_path)]) == 2
    report = json.loads(report_path.read_text(encoding="utf-8"))
    assert report["exit_code"] == 2
    (entry,) = report["files"]
    assert entry["exit_code"] == 2 and entry["error"]
    assert entry["routes"] >= 4
    assert entry["properties"]["S1"]["violations"] >= 1
    assert entry["properties"]["I1"]["checked"] == entry["routes"]
