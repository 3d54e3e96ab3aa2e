"""Deeply nested JSON anywhere a command reads it exits 2 with one line, never a RecursionError (exit 1).

Inputs of `town route` (an input line, a memory file, a manifest) and trace records read by
`town verify`, `town db build` and `town sql` (a route message that is `[[[[...]]]]` 100,000
levels deep, or holds such a field).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest

from schema.cli_support import EXIT_DATA
from schema.constants import TOPIC_ROUTE
from tests.town_cli.test_cli import fast_encoder, run  # noqa: F401 (a fixture, and the in-process runner)
from tests.verifier.tamper import Message, read_messages, write_messages
from town_core.interface import TownInterface

DEPTH = 100_000
DEEP = b"[" * DEPTH + b"]" * DEPTH


def _one_error_line(stderr: str, prog: str) -> str:
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith(f"{prog}: error: ")
    return lines[0]


@pytest.mark.usefixtures("fast_encoder")
@pytest.mark.parametrize("what", ["input-line", "memory", "manifest"])
def test_route_inputs(what: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = tmp_path / "in.jsonl"
    source.write_text(json.dumps({"instruction": "open the drawer", "label": "spatial_mug"}) + "\n", encoding="utf-8")
    options: list[str] = []
    if what == "input-line":
        source.write_bytes(source.read_bytes() + b'{"instruction": ' + DEEP + b"}\n")
        where = f"{source}:2: field '<json>'"
    elif what == "memory":
        (tmp_path / "memory.json").write_bytes(DEEP)
        options, where = ["--memory", str(tmp_path / "memory.json")], f"{tmp_path / 'memory.json'}: field '<json>'"
    else:
        (tmp_path / "manifest.json").write_bytes(DEEP)
        options = ["--admission", "task_prior", "--manifest", str(tmp_path / "manifest.json")]
        where = f"{tmp_path / 'manifest.json'}: field '<json>'"
    out = tmp_path / "out.mcap"
    code, stdout, stderr = run(capsys, "route", str(source), "--out", str(out), *options)
    assert code == EXIT_DATA and stdout == ""
    line = _one_error_line(stderr, "town route")
    assert f"{where}: JSON nested " in line and "levels deep, expected at most 100" in line
    assert not out.exists()


def _deep_traces(folder: Path, interface: TownInterface) -> dict[str, Path]:
    """A small real trace, then copies with one message made deep in four ways."""
    source = folder / "source.mcap"
    with interface.open_trace(source) as writer:
        for i, text in enumerate(["put the black bowl on the plate", "open the top drawer"]):
            writer.write(interface.resolve(text, input_id=f"in-{i}").route)
    messages = read_messages(source)
    route = next(i for i, m in enumerate(messages) if m.topic == TOPIC_ROUTE)

    def variant(name: str, index: int, edit: Callable[[bytes], bytes]) -> Path:
        edited = list(messages)
        data = messages[index].data
        assert isinstance(data, dict)
        edited[index] = Message(messages[index].topic, messages[index].seq, edit(json.dumps(data).encode()))
        return write_messages(folder / f"{name}.mcap", edited)

    def field(value: bytes) -> Callable[[bytes], bytes]:
        return lambda record: record[:-1] + b', "label": ' + value + b"}"

    return {
        "route-is-an-array": variant("route-array", route, lambda _: DEEP),
        "route-field": variant("route-field", route, field(DEEP)),
        "route-field-with-nan": variant("route-nan", route, field(b"[" * DEPTH + b"NaN" + b"]" * DEPTH)),
        "header-field": variant("header-field", 0, lambda record: record[:-1] + b', "extra": ' + DEEP + b"}"),
    }


@pytest.fixture(scope="module")
def deep_traces(make_town: Callable[..., TownInterface], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return _deep_traces(tmp_path_factory.mktemp("deep"), make_town(method="base", run_id="deep"))


TRACE_CASES = [
    pytest.param("route-is-an-array", id="route-is-an-array"),
    pytest.param("route-field", id="route-field"),
    pytest.param("route-field-with-nan", id="route-field-with-nan"),
    pytest.param("header-field", id="header-field"),
]


@pytest.mark.parametrize("name", TRACE_CASES)
def test_trace_commands(name: str, deep_traces: dict[str, Path], tmp_path: Path,
                        capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    trace = deep_traces[name]
    code, _, _ = run(capsys, "verify", str(trace))
    assert code == EXIT_DATA
    for prog, argv in (("town db", ["db", "build", str(trace), "--out", str(tmp_path / "a.duckdb"), "--quiet"]),
                       ("town sql", ["sql", str(trace), "SELECT 1"])):  # fmt: skip
        code, _, stderr = run(capsys, *argv)
        assert code == EXIT_DATA, stderr
        assert str(trace) in _one_error_line(stderr, prog)
