"""The `town` command line: routing files into traces, exit codes, one-line errors, kill safety."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest

from schema.cli_support import EXIT_DATA, EXIT_OK, EXIT_USAGE
from schema.errors import TraceError, TraceTruncatedError
from schema.io import iter_trace, read_trace
from schema.records import Route, RunHeader
from town_cli.main import main
from town_core.encoders import CachedEncoder
from town_core.inputs import MAX_INSTRUCTION_CHARS

TOWN = Path(sys.executable).parent / "town"
STATES = ("bypass", "rejected", "authorized")

JSONL_ROWS = [
    {"id": "t1", "instruction": "Place the black bowl on the plate."},
    {"id": 2, "instruction": "pick up the ketchup and place it in the basket"},
    {"id": "t3", "instruction": "open the top drawer of the cabinet"},
    {"id": "t4", "instruction": "put the black bowl that's on the cookie box onto the plate"},
]
TASK_PRIOR_ROWS = [
    {"id": "a", "instruction": "Place the black bowl on the plate.", "label": "spatial_mug"},
    {"id": "b", "instruction": "Place the black bowl on the plate.", "label": "spatial_standard"},
    {"id": "c", "instruction": "pick up the ketchup and place it in the basket", "label": "object_mug"},
]


@pytest.fixture
def fast_encoder(monkeypatch: pytest.MonkeyPatch, cached_minilm: CachedEncoder) -> None:
    """In-process runs reuse the session's MiniLM (and its cache) instead of loading the weights per run.

    The encoder is the same model the CLI would build; only the load is skipped. The subprocess
    tests below run the real, unpatched command.
    """
    import town_core.encoders
    import town_core.interface

    real = town_core.encoders.build_encoder

    def build(spec: str, checkpoint: str | None = None) -> object:
        return cached_minilm if spec == "minilm" else real(spec, checkpoint)

    monkeypatch.setattr(town_core.interface, "build_encoder", build)


def write_jsonl(path: Path, rows: list[dict[str, object]]) -> Path:
    path.write_text("".join(json.dumps(row) + "\n" for row in rows), encoding="utf-8")
    return path


def printed_counts(stdout: str) -> dict[str, int]:
    """{state: count} from the lines `  <state>  <count>` that `town route` prints."""
    counts = {}
    for line in stdout.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[0] in STATES:
            counts[parts[0]] = int(parts[1])
    return counts


def assert_clean_stderr(stderr: str) -> None:
    assert "Traceback" not in stderr
    assert 'File "' not in stderr


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """main(argv) in-process: (exit code, stdout, stderr); argparse's SystemExit counts as a code."""
    try:
        code = main(list(argv))
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else EXIT_USAGE
    out, err = capsys.readouterr()
    assert_clean_stderr(err)
    return code, out, err


# --------------------------------------------------------------------------------------------
# Routing
# --------------------------------------------------------------------------------------------


@pytest.mark.usefixtures("fast_encoder")
def test_route_jsonl(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = write_jsonl(tmp_path / "in.jsonl", JSONL_ROWS)
    out = tmp_path / "traces" / "out.mcap"
    out.parent.mkdir()  # an output's folder must exist (tests/town_cli/test_evidence.py)
    code, stdout, stderr = run(capsys, "route", str(source), "--out", str(out))
    assert (code, stderr) == (EXIT_OK, "")
    trace = read_trace(out)
    assert isinstance(trace.header, RunHeader)
    assert (trace.header.method, trace.header.profile, trace.header.renderer) == ("town", "strict", "openvla-oft")
    assert trace.header.memory is not None and trace.header.memory.entries == 48
    assert [r.input_id for r in trace.routes] == [str(row["id"]) for row in JSONL_ROWS]
    assert [r.instruction for r in trace.routes] == [row["instruction"] for row in JSONL_ROWS]
    assert trace.end.routes == len(JSONL_ROWS)
    assert stdout.splitlines()[0] == f"{len(JSONL_ROWS)} routes -> {out}"
    states = Counter(r.state for r in trace.routes)
    assert printed_counts(stdout) == {s: states.get(s, 0) for s in STATES}
    assert states["authorized"] >= 1 and states["rejected"] >= 1


@pytest.mark.usefixtures("fast_encoder")
def test_route_text_file_with_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lines = [str(row["instruction"]) for row in JSONL_ROWS]
    source = tmp_path / "in.txt"
    source.write_text("\n".join(lines[:2]) + "\n\n" + "\n".join(lines[2:]) + "\n", encoding="utf-8")
    out = tmp_path / "out.mcap"
    argv = ["route", str(source), "--out", str(out), "--profile", "paper", "--renderer", "pi05", "--method", "town"]
    code, stdout, _ = run(capsys, *argv)
    assert code == EXIT_OK
    trace = read_trace(out)
    assert (trace.header.profile, trace.header.renderer) == ("paper", "pi05")
    assert [r.instruction for r in trace.routes] == lines
    assert all(r.input_id is None for r in trace.routes)
    assert all(r.resolved_prompt == r.resolved_instruction for r in trace.routes)  # pi05 sends u* as is
    assert sum(printed_counts(stdout).values()) == len(lines)


@pytest.mark.usefixtures("fast_encoder")
def test_route_task_prior_bypasses_skipped_labels(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = write_jsonl(tmp_path / "in.jsonl", TASK_PRIOR_ROWS)
    out = tmp_path / "out.mcap"
    code, stdout, _ = run(capsys, "route", str(source), "--out", str(out), "--admission", "task_prior")
    assert code == EXIT_OK
    trace = read_trace(out)
    assert trace.header.admission.manifest_name == "five-suite"
    assert [(r.label, r.state == "bypass") for r in trace.routes] == [
        ("spatial_mug", False),
        ("spatial_standard", True),
        ("object_mug", True),
    ]
    assert printed_counts(stdout)["bypass"] == 2


@pytest.mark.usefixtures("fast_encoder")
def test_force_overwrites(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = write_jsonl(tmp_path / "in.jsonl", JSONL_ROWS[:1])
    out = tmp_path / "out.mcap"
    out.write_bytes(b"old")
    code, _, _ = run(capsys, "route", str(source), "--out", str(out), "--force")
    assert code == EXIT_OK
    assert len(read_trace(out).routes) == 1


# --------------------------------------------------------------------------------------------
# Bad data: exit 2, one line naming file, line and field, nothing written
# --------------------------------------------------------------------------------------------

# (name, file name, bytes or None for a missing file, extra options, line, field)
BAD_DATA: list[tuple[str, str, bytes | None, tuple[str, ...], int, str]] = [
    ("invalid json line", "in.jsonl", b'{"instruction": "a on b"}\n{"instruction": "c on d"\n', (), 2, "<json>"),
    ("json array", "in.jsonl", b'["put the bowl on the plate"]\n', (), 1, "<json>"),
    ("missing instruction", "in.jsonl", b'{"id": "a"}\n', (), 1, "instruction"),
    ("instruction not a string", "in.jsonl", b'{"instruction": ["put"]}\n', (), 1, "instruction"),
    ("empty instruction", "in.jsonl", b'{"instruction": "a on b"}\n{"instruction": ""}\n', (), 2, "instruction"),
    ("over-long instruction", "in.txt", b"a" * (MAX_INSTRUCTION_CHARS + 1) + b"\n", (), 1, "instruction"),
    ("control character", "in.txt", b"put the bowl on the plate\nput the\x00 bowl\n", (), 2, "instruction"),
    ("invalid utf-8", "in.txt", b"\n\nput the \xe9 bowl on the plate\n", (), 3, "<line>"),
    ("empty file", "in.jsonl", b"", (), 0, "<file>"),
    ("missing file", "absent.jsonl", None, (), 0, "<file>"),
    ("text without labels under task_prior", "in.txt", b"put the bowl on the plate\n", ("--admission", "task_prior"),
     1, "label"),
    ("unknown label under task_prior", "in.jsonl",
     b'{"instruction": "a on b", "label": "spatial_mug"}\n{"instruction": "a on b", "label": "libero_goal"}\n',
     ("--admission", "task_prior"), 2, "label"),
]  # fmt: skip


@pytest.mark.usefixtures("fast_encoder")
@pytest.mark.parametrize(
    ("filename", "data", "options", "line", "field"), [c[1:] for c in BAD_DATA], ids=[c[0] for c in BAD_DATA]
)
def test_bad_input_exits_2_with_one_line(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    filename: str,
    data: bytes | None,
    options: tuple[str, ...],
    line: int,
    field: str,
) -> None:
    source = tmp_path / filename
    if data is not None:
        source.write_bytes(data)
    out = tmp_path / "out" / "trace.mcap"
    out.parent.mkdir()
    code, stdout, stderr = run(capsys, "route", str(source), "--out", str(out), *options)
    assert code == EXIT_DATA
    assert stdout == ""
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("town route: error: ")
    where = f"{source}:{line}" if line else str(source)  # line 0 is the file as a whole
    assert f"{where}: field '{field}': " in lines[0]
    assert not any(out.parent.iterdir()), "bad data writes nothing, not even a temporary file"


def _memory_doc(entries: list[dict[str, object]]) -> str:
    return json.dumps({"format": "town-memory", "version": 1, "entries": entries})


def _entry(entry_id: str) -> dict[str, object]:
    return {
        "id": entry_id,
        "description": "put the bowl on the plate",
        "context": {"object": "bowl", "relation": "on", "target": "plate"},
        "raw_plan": "",
        "hint": "",
    }


BAD_MEMORY_FILES = [
    ("bad json", '{"format": "town-memory", ', "<json>"),
    ("missing field", _memory_doc([{k: v for k, v in _entry("a").items() if k != "hint"}]), "entries.0.hint"),
    ("duplicate id", _memory_doc([_entry("a"), _entry("a")]), "entries.1.id"),
]


@pytest.mark.parametrize(("text", "field"), [c[1:] for c in BAD_MEMORY_FILES], ids=[c[0] for c in BAD_MEMORY_FILES])
def test_malformed_memory_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, field: str) -> None:
    memory = tmp_path / "memory.json"
    memory.write_text(text, encoding="utf-8")
    source = write_jsonl(tmp_path / "in.jsonl", JSONL_ROWS[:1])
    out = tmp_path / "out.mcap"
    code, _, stderr = run(capsys, "route", str(source), "--out", str(out), "--memory", str(memory))
    assert code == EXIT_DATA
    lines = stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("town route: error: ")
    assert f"{memory}: field '{field}': " in lines[0]
    assert not out.exists()


def test_missing_memory_file_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = write_jsonl(tmp_path / "in.jsonl", JSONL_ROWS[:1])
    memory = tmp_path / "absent.json"
    code, _, stderr = run(capsys, "route", str(source), "--out", str(tmp_path / "o.mcap"), "--memory", str(memory))
    assert code == EXIT_DATA and f"{memory}: field '<file>': cannot read" in stderr
    assert len(stderr.splitlines()) == 1


# --------------------------------------------------------------------------------------------
# Usage errors: exit 3
# --------------------------------------------------------------------------------------------

# (name, options, text the error must contain)
USAGE_ERRORS: list[tuple[str, tuple[str, ...], str]] = [
    ("unknown method", ("--method", "tonw"), "unknown method 'tonw'"),
    ("unknown profile", ("--profile", "strikt"), "unknown profile 'strikt'"),
    ("unknown renderer", ("--renderer", "openvla_oft"), "unknown renderer 'openvla_oft'"),
    ("unknown admission", ("--admission", "always-on"), "unknown admission gate 'always-on'"),
    ("manifest without task_prior", ("--manifest", "five-suite"), "--admission task_prior"),
    ("unknown manifest", ("--admission", "task_prior", "--manifest", "six-suite"), "unknown manifest 'six-suite'"),
]
# The closest known name each of those messages must suggest.
SUGGESTIONS = {
    "unknown method": "town",
    "unknown profile": "strict",
    "unknown renderer": "openvla-oft",
    "unknown admission": "always_on",
    "unknown manifest": "five-suite",
}


@pytest.mark.parametrize(("name", "options", "expected"), USAGE_ERRORS, ids=[c[0] for c in USAGE_ERRORS])
def test_usage_errors_exit_3(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, options: tuple[str, ...], expected: str
) -> None:
    source = write_jsonl(tmp_path / "in.jsonl", TASK_PRIOR_ROWS)
    out = tmp_path / "out.mcap"
    code, stdout, stderr = run(capsys, "route", str(source), "--out", str(out), *options)
    assert code == EXIT_USAGE and stdout == ""
    lines = stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("town route: usage error: ")
    assert expected in lines[0]
    if name in SUGGESTIONS:
        assert f"did you mean '{SUGGESTIONS[name]}'?" in lines[0]
    assert not out.exists()


def test_missing_out_exits_3(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = write_jsonl(tmp_path / "in.jsonl", JSONL_ROWS[:1])
    code, _, stderr = run(capsys, "route", str(source))
    assert code == EXIT_USAGE
    assert "the following arguments are required: --out" in stderr


@pytest.mark.parametrize("argv", [[], ["rout"], ["route"]], ids=["no command", "unknown command", "no input"])
def test_argparse_errors_exit_3(capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    code, _, stderr = run(capsys, *argv)
    assert code == EXIT_USAGE and "error:" in stderr


def test_existing_output_without_force_exits_3(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = write_jsonl(tmp_path / "in.jsonl", JSONL_ROWS[:1])
    out = tmp_path / "out.mcap"
    out.write_bytes(b"keep me")
    code, _, stderr = run(capsys, "route", str(source), "--out", str(out))
    assert code == EXIT_USAGE
    assert len(stderr.splitlines()) == 1 and f"{out} exists; pass --force" in stderr
    assert out.read_bytes() == b"keep me"


@pytest.mark.usefixtures("fast_encoder")
def test_data_error_with_force_keeps_the_existing_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = tmp_path / "in.jsonl"
    source.write_bytes(b'{"instruction": 1}\n')
    out = tmp_path / "out.mcap"
    out.write_bytes(b"keep me")
    code, _, _ = run(capsys, "route", str(source), "--out", str(out), "--force")
    assert code == EXIT_DATA and out.read_bytes() == b"keep me"


@pytest.mark.usefixtures("fast_encoder")
@pytest.mark.parametrize("kind", ["directory", "parent is a file"])
def test_unwritable_output_is_reported_not_raised(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str
) -> None:
    source = write_jsonl(tmp_path / "in.jsonl", JSONL_ROWS[:1])
    if kind == "directory":
        out = tmp_path / "out.mcap"
        out.mkdir()
    else:
        (tmp_path / "file").write_text("x", encoding="utf-8")
        out = tmp_path / "file" / "out.mcap"
    code, _, stderr = run(capsys, "route", str(source), "--out", str(out), "--force")
    assert code in (EXIT_DATA, EXIT_USAGE) and str(out) in stderr


# --------------------------------------------------------------------------------------------
# The installed console script, and a run killed with SIGKILL
# --------------------------------------------------------------------------------------------


def _env() -> dict[str, str]:
    return {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}


@pytest.mark.slow
def test_console_script_routes_a_file(tmp_path: Path) -> None:
    assert TOWN.is_file(), f"console script not installed at {TOWN}"
    source = write_jsonl(tmp_path / "in.jsonl", JSONL_ROWS)
    out = tmp_path / "out.mcap"
    argv = [str(TOWN), "route", str(source), "--out", str(out)]
    done = subprocess.run(argv, capture_output=True, text=True, env=_env(), timeout=300, check=False)
    assert done.returncode == EXIT_OK, done.stderr
    assert_clean_stderr(done.stderr)
    trace = read_trace(out)
    assert [r.input_id for r in trace.routes] == [str(row["id"]) for row in JSONL_ROWS]
    states = Counter(r.state for r in trace.routes)
    assert printed_counts(done.stdout) == {s: states.get(s, 0) for s in STATES}


def _routes_so_far(path: Path) -> int:
    """Routes readable from a file another process is writing (0 if not yet readable)."""
    count = 0
    try:
        for record in iter_trace(path):
            count += isinstance(record, Route)
    except TraceError:
        pass
    return count


def _valid_prefix(path: Path) -> Iterator[Route]:
    records = iter_trace(path)
    assert isinstance(next(records), RunHeader)
    for record in records:
        assert isinstance(record, Route)
        yield record


@pytest.mark.slow
def test_sigkill_leaves_every_complete_route_readable(tmp_path: Path) -> None:
    objects = ("black bowl", "ketchup", "milk", "butter", "mug", "plate", "book", "wine bottle")
    targets = ("plate", "basket", "stove", "tray", "cabinet")
    rows = [
        {"id": str(i), "instruction": f"put the {objects[i % 8]} on the {targets[i % 5]} number {i}"}
        for i in range(400)
    ]
    source = write_jsonl(tmp_path / "in.jsonl", rows)
    out = tmp_path / "killed.mcap"
    argv = [sys.executable, "-m", "town_cli.main", "route", str(source), "--out", str(out)]
    proc = subprocess.Popen(argv, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 240
        seen = 0
        while time.monotonic() < deadline and proc.poll() is None:
            if out.exists() and (seen := _routes_so_far(out)) >= 5:
                break
            time.sleep(0.02)
        assert proc.poll() is None, f"town route ended (code {proc.returncode}) before it could be killed"
        assert seen >= 5, "no routes appeared before the deadline"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert proc.stderr is not None
    proc.stderr.close()

    routes: list[Route] = []
    with pytest.raises(TraceTruncatedError):
        for route in _valid_prefix(out):
            routes.append(route)
    assert seen <= len(routes) < len(rows)
    assert [r.input_id for r in routes] == [str(i) for i in range(len(routes))]
    assert [r.seq for r in routes] == list(range(1, len(routes) + 1))
    assert all(Route.model_validate_json(r.model_dump_json()) == r for r in routes)
