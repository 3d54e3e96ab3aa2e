"""`schema.outputs`: outputs moved into place when complete, never over an input, never twice.

Each rule of DESIGN.md's "Evidence rules" that the module keeps has a test here: refusing an
existing output without `force`; an output that is an input (by name, through a link); a `force`
run killed mid-write (a writer that raises, and a real SIGKILL) leaving the old file
byte-identical; two concurrent runs to one output, exactly one of which succeeds; odd paths, each
one `OutputError`; the streamed (trace) variant and folder outputs.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import pytest

from schema.cli_support import EXIT_BROKEN_PIPE, run_guarded
from schema.errors import TraceTruncatedError, UsageError
from schema.io import TraceWriter, iter_trace, read_trace
from schema.outputs import (
    OutputError,
    OutputExistsError,
    StagedFile,
    StagedFolder,
    StreamedFile,
    check_file_output,
    check_folder_output,
    distinct_outputs,
    locked,
    write_text,
)
from schema.paths import trace_files
from tests.schema.test_records import make_header, make_route

OLD = b"the old evidence\n"


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".partial"))


class Boom(Exception):
    """The writer's failure, mid-write."""


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------


def test_a_new_file_is_written_and_nothing_else_is_left(tmp_path: Path) -> None:
    out = write_text(tmp_path / "report.json", "{}\n")
    assert out.read_text() == "{}\n" and os.listdir(tmp_path) == ["report.json"]
    assert out.stat().st_mode & 0o777 == 0o666 & ~_umask()  # as open() would make it, not mkstemp's 0600


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def test_an_existing_file_is_refused_without_force_and_replaced_with_it(tmp_path: Path) -> None:
    out = tmp_path / "report.json"
    out.write_bytes(OLD)
    with pytest.raises(OutputExistsError, match="exists; pass --force to overwrite it"):
        write_text(out, "new")
    assert out.read_bytes() == OLD
    write_text(out, "new", force=True)
    assert out.read_text() == "new" and _leftovers(tmp_path) == []


def test_a_force_run_that_fails_mid_write_leaves_the_old_file_byte_identical(tmp_path: Path) -> None:
    out = tmp_path / "report.json"
    out.write_bytes(OLD)
    with pytest.raises(Boom), StagedFile(out, force=True) as staged:
        staged.path.write_bytes(b"half of the new one")
        raise Boom
    assert out.read_bytes() == OLD and _leftovers(tmp_path) == []


def test_a_force_run_killed_mid_write_leaves_the_old_file_byte_identical(tmp_path: Path) -> None:
    out = tmp_path / "report.json"
    out.write_bytes(OLD)
    child = textwrap.dedent(f"""
        import os, signal
        from schema.outputs import StagedFile
        staged = StagedFile({str(out)!r}, force=True)
        staged.path.write_bytes(b"half of the new one")
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    done = subprocess.run([sys.executable, "-c", child], capture_output=True, check=False, timeout=60)
    assert done.returncode == -signal.SIGKILL, done.stderr
    assert out.read_bytes() == OLD
    assert len(_leftovers(tmp_path)) == 1  # the killed run's file, named partial


def _race(target: Callable[[str, int], None], dest: Path, runs: int = 4) -> list[str]:
    """Start `runs` processes that call target(dest, i) at once; what each reported."""
    ctx = mp.get_context("fork")
    results = ctx.Queue()
    barrier = ctx.Barrier(runs)

    def one(i: int) -> None:
        barrier.wait()
        try:
            target(str(dest), i)
            results.put("ok")
        except UsageError as err:
            results.put(f"usage: {err}")

    procs = [ctx.Process(target=one, args=(i,)) for i in range(runs)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    return sorted(results.get(timeout=5) for _ in procs)


def _write(dest: str, i: int) -> None:
    write_text(dest, f"run {i}\n" * 10_000)


def test_of_concurrent_runs_to_one_output_exactly_one_succeeds(tmp_path: Path) -> None:
    out = tmp_path / "report.json"
    outcomes = _race(_write, out)
    assert outcomes.count("ok") == 1, outcomes
    assert all("exists" in o for o in outcomes if o != "ok")
    lines = set(out.read_text().splitlines())
    assert len(lines) == 1 and _leftovers(tmp_path) == []  # one run's file, whole


def test_a_commit_loses_to_a_file_that_appeared_meanwhile(tmp_path: Path) -> None:
    first, second = StagedFile(tmp_path / "out.json"), StagedFile(tmp_path / "out.json")
    first.path.write_text("first")
    second.path.write_text("second")
    first.commit()
    with pytest.raises(OutputExistsError):
        second.commit()
    assert (tmp_path / "out.json").read_text() == "first" and _leftovers(tmp_path) == []


@pytest.mark.parametrize("how", ["same name", "relative name", "symbolic link", "hard link"])
def test_an_output_that_is_an_input_is_refused(tmp_path: Path, how: str, monkeypatch: pytest.MonkeyPatch) -> None:
    trace = tmp_path / "t.mcap"
    trace.write_bytes(OLD)
    out = {"same name": trace, "relative name": Path("sub/../t.mcap"), "symbolic link": tmp_path / "link.mcap",
           "hard link": tmp_path / "hard.mcap"}[how]  # fmt: skip
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sub").mkdir()
    if how == "symbolic link":
        out.symlink_to(trace)
    if how == "hard link":
        os.link(trace, out)
    with pytest.raises(OutputError, match="is also an input"):
        write_text(out, "x", force=True, inputs=[str(trace)])
    assert trace.read_bytes() == OLD


def test_two_outputs_to_one_file_are_refused(tmp_path: Path) -> None:
    with pytest.raises(OutputError, match="named for two outputs"):
        distinct_outputs(tmp_path / "r.json", None, tmp_path / "." / "r.json")


# Odd destinations: (id, how to make the path from tmp_path, the message's words).
ODD_FILE_PATHS = [
    ("missing parent folder", lambda t: t / "missing" / "out.json", "no such folder"),
    ("folder where a file is expected", lambda t: _folder(t / "out.json"), "is a folder, expected a file"),
    ("file where a folder is expected", lambda t: _file(t / "file") / "out.json", "is not a folder"),
    ("unwritable place", lambda t: Path("/proc/town-output"), "cannot write"),
    ("device", lambda t: Path("/dev/null"), "not a regular file"),
]


def _folder(path: Path) -> Path:
    path.mkdir()
    return path


def _file(path: Path) -> Path:
    path.write_text("x")
    return path


@pytest.mark.parametrize(("make", "words"), [c[1:] for c in ODD_FILE_PATHS], ids=[c[0] for c in ODD_FILE_PATHS])
def test_odd_file_paths_are_one_output_error(tmp_path: Path, make: Callable[[Path], Path], words: str) -> None:
    out = make(tmp_path)
    with pytest.raises(OutputError, match=words) as caught:
        write_text(out, "x", force=True)
    assert len(str(caught.value).splitlines()) == 1 and str(out) in str(caught.value)
    with pytest.raises(OutputError, match=words):
        StreamedFile(out, force=True)


# ---------------------------------------------------------------------------------------------
# Traces (streamed)
# ---------------------------------------------------------------------------------------------


def _trace(path: Path, routes: int, *, force: bool = False) -> None:
    with TraceWriter(path, make_header(), force=force) as writer:
        for i in range(routes):
            writer.write(make_route(f"r{i}"))


def test_a_new_trace_is_written_in_place_and_exclusively(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    writer = TraceWriter(out, make_header())
    writer.write(make_route("r0"))
    assert out.exists()  # a killed writer's records are where readers look (tests/town_cli/test_cli.py)
    with pytest.raises(OutputExistsError):
        TraceWriter(out, make_header())
    writer.close()
    assert len(read_trace(out).routes) == 1 and os.listdir(tmp_path) == ["run.mcap"]


def test_a_forced_trace_replaces_the_old_one_only_when_complete(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    _trace(out, 2)
    old = out.read_bytes()
    writer = TraceWriter(out, make_header(), force=True)
    writer.write(make_route("new"))
    assert out.read_bytes() == old  # still the old trace while the new one is written
    writer.close()
    assert [r.route_id for r in read_trace(out).routes] == ["new"] and _leftovers(tmp_path) == []


def test_an_aborted_forced_trace_keeps_the_old_one_and_its_own_records_beside_it(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    _trace(out, 2)
    old = out.read_bytes()
    with pytest.raises(Boom), TraceWriter(out, make_header(), force=True) as writer:
        writer.write(make_route("new"))
        raise Boom
    assert out.read_bytes() == old
    (partial,) = _leftovers(tmp_path)
    assert partial.startswith(".run.mcap.")
    records = iter_trace(tmp_path / partial)
    with pytest.raises(TraceTruncatedError):  # recoverable: `town trace recover` reads it
        list(records)
    assert trace_files([str(tmp_path)]) == [out]  # folder searches skip it


def test_a_writer_that_fails_on_its_header_leaves_no_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def fail(self: TraceWriter, record: object) -> None:
        raise Boom

    monkeypatch.setattr(TraceWriter, "_emit", fail)
    with pytest.raises(Boom):
        TraceWriter(tmp_path / "run.mcap", make_header())
    assert os.listdir(tmp_path) == []


# ---------------------------------------------------------------------------------------------
# Folders
# ---------------------------------------------------------------------------------------------


def test_a_folder_is_built_beside_and_renamed_into_place(tmp_path: Path) -> None:
    out = tmp_path / "report"
    with StagedFolder(out) as staged:
        (staged.path / "report.md").write_text("# new")
        assert not out.exists()
    assert os.listdir(out) == ["report.md"] and _leftovers(tmp_path) == []


def test_a_non_empty_folder_is_refused_without_force_and_swapped_with_it(tmp_path: Path) -> None:
    out = tmp_path / "report"
    out.mkdir()
    (out / "old.md").write_bytes(OLD)
    with pytest.raises(OutputExistsError, match="pass --force to replace it"):
        StagedFolder(out)
    with pytest.raises(Boom), StagedFolder(out, force=True) as staged:
        (staged.path / "report.md").write_text("half")
        raise Boom
    assert os.listdir(out) == ["old.md"] and _leftovers(tmp_path) == []
    with StagedFolder(out, force=True) as staged:
        (staged.path / "report.md").write_text("# new")
    assert os.listdir(out) == ["report.md"] and _leftovers(tmp_path) == []


def test_an_empty_folder_is_taken_over(tmp_path: Path) -> None:
    out = tmp_path / "report"
    out.mkdir()
    with StagedFolder(out) as staged:
        (staged.path / "a").write_text("a")
    assert os.listdir(out) == ["a"]


def test_a_folder_output_never_holds_an_input(tmp_path: Path) -> None:
    (tmp_path / "traces").mkdir()
    trace = tmp_path / "traces" / "t.mcap"
    trace.write_bytes(OLD)
    with pytest.raises(OutputError, match="holds the input"):
        StagedFolder(tmp_path, force=True, inputs=[str(trace)])
    with pytest.raises(OutputError, match="is a file, expected a folder"):
        check_folder_output(trace, force=True)
    assert trace.read_bytes() == OLD


def _write_folder(dest: str, i: int) -> None:
    with StagedFolder(dest) as staged:
        (staged.path / "who").write_text(str(i))


def test_of_concurrent_runs_to_one_folder_exactly_one_succeeds(tmp_path: Path) -> None:
    outcomes = _race(_write_folder, tmp_path / "report")
    assert outcomes.count("ok") == 1, outcomes
    assert os.listdir(tmp_path / "report") == ["who"] and _leftovers(tmp_path) == []


# ---------------------------------------------------------------------------------------------
# Locks, and the file checks on their own
# ---------------------------------------------------------------------------------------------


def test_a_second_lock_fails_at_once_and_a_released_one_is_free(tmp_path: Path) -> None:
    with locked(tmp_path), pytest.raises(OutputError, match="being written by another run"), locked(tmp_path):
        pass
    with locked(tmp_path):
        pass


def test_check_file_output_accepts_an_absent_file_in_a_folder(tmp_path: Path) -> None:
    assert check_file_output(tmp_path / "new.json") == tmp_path / "new.json"


def test_broken_pipe_exits_quietly_with_141(capsys: pytest.CaptureFixture[str]) -> None:
    def command(_: object) -> int:
        raise BrokenPipeError

    assert run_guarded(command, None, "town x") == EXIT_BROKEN_PIPE  # type: ignore[arg-type]
    assert capsys.readouterr().err == ""
