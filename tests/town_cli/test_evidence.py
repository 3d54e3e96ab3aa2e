"""No command destroys or corrupts evidence; odd output paths are one line, never a traceback.

One test per command and output kind (the table in docs/cli.md, "Every output path"): an existing
output is refused without `--force`; an output that is an input is refused, `--force` or not; a
`--force` run that dies before its output is complete leaves the old one byte-identical; of two
concurrent runs to one output exactly one succeeds; odd paths exit 3 with one stderr line;
`town sql` cannot reach the file system; a closed stdout exits quietly; `town eval --force`
swaps a finished run in, and a failed one leaves the old evaluation whole.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from replay.evaluate import EvalConfig, run_eval
from schema.cli_support import EXIT_BROKEN_PIPE, EXIT_DATA, EXIT_OK, EXIT_USAGE
from schema.errors import TraceError, TraceTruncatedError, UsageError
from schema.io import iter_trace, read_trace
from schema.records import Route
from town_cli.main import main
from town_core.encoders import CachedEncoder
from town_core.interface import TownInterface

REPO = Path(__file__).resolve().parents[2]
V3_DATASET = REPO / "tests" / "data" / "lerobot" / "v3_piper"
BIN = Path(sys.executable).parent
OLD = b"old evidence, keep me\n"
EVAL_ARGS = ["--suites", "object", "--axes", "none", "--methods", "base"]
INSTRUCTIONS = ["Place the black bowl on the plate.", "open the top drawer of the cabinet",
                "pick up the ketchup and place it in the basket"]  # fmt: skip


class Boom(Exception):
    """The run's death, right before its output would have been moved into place."""


def _env() -> dict[str, str]:
    return {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "MUJOCO_GL": "egl"}


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """main(argv) in-process: (exit code, stdout, stderr); never a traceback on stderr."""
    try:
        code = main(list(argv))
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else EXIT_USAGE
    out, err = capsys.readouterr()
    assert "Traceback" not in err and 'File "' not in err, err
    return code, out, err


def one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture
def fast_encoder(monkeypatch: pytest.MonkeyPatch, cached_minilm: CachedEncoder) -> None:
    """In-process runs reuse the session's MiniLM instead of loading its weights per run."""
    import town_core.interface

    real = town_core.interface.build_encoder

    def build(spec: str, checkpoint: str | None = None) -> object:
        return cached_minilm if spec == "minilm" else real(spec, checkpoint)

    monkeypatch.setattr(town_core.interface, "build_encoder", build)


@dataclass(frozen=True)
class Inputs:
    """The inputs the commands read, made once per module."""

    jsonl: Path
    trace: Path
    cut: Path
    db: Path


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory, make_town: Callable[..., TownInterface]) -> Inputs:
    folder = tmp_path_factory.mktemp("inputs")
    jsonl = folder / "in.jsonl"
    jsonl.write_text("".join(json.dumps({"id": str(i), "instruction": t}) + "\n" for i, t in enumerate(INSTRUCTIONS)))
    interface = make_town(run_id="evidence")
    trace = folder / "routes.mcap"
    with interface.open_trace(trace) as writer:
        for i, text in enumerate(INSTRUCTIONS * 4):
            writer.write(interface.resolve(text, input_id=str(i)).route)
    cut = folder / "cut.mcap"
    cut.write_bytes(trace.read_bytes()[: trace.stat().st_size * 2 // 3])
    db = folder / "audit.duckdb"
    assert main(["db", "build", str(trace), "--out", str(db), "--quiet"]) == EXIT_OK
    return Inputs(jsonl, trace, cut, db)


# ---------------------------------------------------------------------------------------------
# The outputs: (id, argv for output OUT, kind). "file" outputs are one file; "folder" outputs are
# folders; "named" outputs are named files inside a folder (eval, fuzz, demo).
# ---------------------------------------------------------------------------------------------

Argv = Callable[[Inputs, Path], list[str]]
POLICY = ["--policy", "pi05-piper", "--policy-sha256", "ab" * 32]

FILE_OUTPUTS: list[tuple[str, Argv]] = [
    ("route --out", lambda i, out: ["route", str(i.jsonl), "--out", str(out)]),
    ("verify --json", lambda i, out: ["verify", str(i.trace), "--json", str(out)]),
    ("verify --junit", lambda i, out: ["verify", str(i.trace), "--junit", str(out)]),
    ("replay --json", lambda i, out: ["replay", str(i.trace), "--json", str(out)]),
    ("trace recover --out", lambda i, out: ["trace", "recover", str(i.cut), "--out", str(out)]),
    ("import lerobot --out", lambda i, out: ["import", "lerobot", str(V3_DATASET), "--out", str(out), *POLICY]),
]
FOLDER_OUTPUTS: list[tuple[str, Argv]] = [
    ("report --out", lambda i, out: ["report", str(i.trace), "--out", str(out)]),
    ("db export --parquet", lambda i, out: ["db", "export", str(i.db), "--parquet", str(out)]),
    ("replay --plots", lambda i, out: ["replay", str(i.trace), "--plots", str(out)]),
]
# (id, argv, the file inside OUT that a previous run left)
NAMED_OUTPUTS: list[tuple[str, Argv, str]] = [
    ("eval --out", lambda i, out: ["eval", *EVAL_ARGS, "--out", str(out)], "summary.json"),
    ("fuzz --out", lambda i, out: ["fuzz", "--examples", "1", "--out", str(out)], "counterexample.mcap"),
    ("demo --out-dir", lambda i, out: ["demo", "--out-dir", str(out)], "libero/libero_town_strict.mcap"),
]
# (id, argv, what a previous run left: "" the output itself, else that file inside it)
EXISTING = [(n, a, "") for n, a in FILE_OUTPUTS] + [(n, a, "kept.txt") for n, a in FOLDER_OUTPUTS] + NAMED_OUTPUTS


def _ids(table: list[tuple[object, ...]]) -> list[str]:
    return [str(row[0]) for row in table]


@pytest.mark.usefixtures("fast_encoder")
@pytest.mark.parametrize(("argv", "left"), [c[1:] for c in EXISTING], ids=_ids(EXISTING))  # type: ignore[arg-type]
def test_an_existing_output_is_refused_without_force(
    inputs: Inputs, tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: Argv, left: str
) -> None:
    out = tmp_path / "out"
    kept = out / left if left else out
    kept.parent.mkdir(parents=True, exist_ok=True)
    kept.write_bytes(OLD)
    code, _, err = run(capsys, *argv(inputs, out))
    assert code == EXIT_USAGE
    line = one_line(err)
    assert "exists" in line or "already holds" in line, line
    assert kept.read_bytes() == OLD
    assert not [p for p in tmp_path.rglob("*") if p.name.endswith(".partial")]


# An output that is an input: (id, argv given the inputs and a scratch folder, the input that must survive).
# Each runs without and with --force (`db build` has none: it extends, never replaces).
SAME: list[tuple[str, Callable[[Inputs, Path], list[str]], Callable[[Inputs, Path], Path]]] = [
    ("route x --out x", lambda i, t: ["route", str(_copy(i.jsonl, t)), "--out", str(t / "in.jsonl")],
     lambda i, t: t / "in.jsonl"),
    ("verify t --json t", lambda i, t: ["verify", str(_copy(i.trace, t)), "--json", str(t / "routes.mcap")],
     lambda i, t: t / "routes.mcap"),
    ("verify t --junit t", lambda i, t: ["verify", str(_copy(i.trace, t)), "--junit", str(t / "routes.mcap")],
     lambda i, t: t / "routes.mcap"),
    ("verify folder --json a trace in it", lambda i, t: ["verify", str(_copy(i.trace, t).parent), "--json",
                                                        str(t / "routes.mcap")], lambda i, t: t / "routes.mcap"),
    ("replay t --json t", lambda i, t: ["replay", str(_copy(i.trace, t)), "--json", str(t / "routes.mcap")],
     lambda i, t: t / "routes.mcap"),
    ("trace recover t --out a hard link to t", lambda i, t: ["trace", "recover", str(_copy(i.cut, t)), "--out",
                                                             str(_link(t / "cut.mcap", t / "l.mcap"))],
     lambda i, t: t / "cut.mcap"),
    ("import --routes r --out r", lambda i, t: ["import", "lerobot", str(V3_DATASET), "--routes",
                                                str(_copy(i.trace, t)), "--out", str(t / "routes.mcap")],
     lambda i, t: t / "routes.mcap"),
    ("db build t --out t", lambda i, t: ["db", "build", str(_copy(i.trace, t)), "--out", str(t / "routes.mcap")],
     lambda i, t: t / "routes.mcap"),
    ("report --out the folder of its trace", lambda i, t: ["report", str(_copy(i.trace, t)), "--out", str(t)],
     lambda i, t: t / "routes.mcap"),
    ("db export --parquet the folder of its database", lambda i, t: ["db", "export", str(_copy(i.db, t)),
                                                                     "--parquet", str(t)],
     lambda i, t: t / "audit.duckdb"),
]  # fmt: skip


def _copy(src: Path, folder: Path) -> Path:
    dst = folder / src.name
    if not dst.exists():
        dst.write_bytes(src.read_bytes())
    return dst


def _link(src: Path, dst: Path) -> Path:
    os.link(src, dst)
    return dst


SAME_FORCED = [(f"{name} {flag}".strip(), argv, survivor, flag == "--force")
               for name, argv, survivor in SAME for flag in ("", "--force")
               if not (flag and name.startswith("db build"))]  # fmt: skip


@pytest.mark.usefixtures("fast_encoder")
@pytest.mark.parametrize(("argv", "survivor", "force"), [c[1:] for c in SAME_FORCED], ids=_ids(SAME_FORCED))  # type: ignore[arg-type]
def test_an_output_that_is_an_input_is_refused(
    inputs: Inputs, tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: Argv,
    survivor: Callable[[Inputs, Path], Path], force: bool,
) -> None:  # fmt: skip
    args = argv(inputs, tmp_path)
    kept = survivor(inputs, tmp_path)
    before = kept.read_bytes()
    code, _, err = run(capsys, *args, *(["--force"] if force else []))
    assert code == EXIT_USAGE
    assert "input" in one_line(err)
    assert kept.read_bytes() == before


# ---------------------------------------------------------------------------------------------
# A --force run that dies before its output is complete
# ---------------------------------------------------------------------------------------------


def _die_before_the_move(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every output is fsynced right before it is moved into place: fail there, as a kill would."""
    import schema.outputs

    def boom(path: object, *, folder: bool = False) -> None:
        raise Boom(path)

    monkeypatch.setattr(schema.outputs, "_fsync_path", boom)


FORCED: list[tuple[str, Argv, str]] = [
    *[(n, a, "file") for n, a in FILE_OUTPUTS],
    ("report --out", FOLDER_OUTPUTS[0][1], "folder"),
    ("db export --parquet", FOLDER_OUTPUTS[1][1], "folder"),
    ("db build --out (extending)", lambda i, out: [], "database"),  # argv made in the test
]


@pytest.mark.usefixtures("fast_encoder")
@pytest.mark.parametrize(("argv", "kind"), [c[1:] for c in FORCED], ids=_ids(FORCED))  # type: ignore[arg-type]
def test_a_force_run_that_dies_before_its_output_is_complete_leaves_the_old_one(
    inputs: Inputs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, argv: Argv, kind: str
) -> None:
    out = tmp_path / "out"
    if kind == "folder":
        out.mkdir()
        (out / "old.txt").write_bytes(OLD)
        kept = out / "old.txt"
    else:
        kept = out
        out.write_bytes(inputs.db.read_bytes() if kind == "database" else OLD)
    before = kept.read_bytes()
    args = [*argv(inputs, out), "--force"]
    if kind == "database":  # db build extends an existing database; give it a trace it does not hold
        other = tmp_path / "other.mcap"
        assert main(["route", str(inputs.jsonl), "--out", str(other)]) == EXIT_OK
        args = ["db", "build", str(other), "--out", str(out), "--quiet"]
    _die_before_the_move(monkeypatch)
    with pytest.raises(Boom):
        main(args)
    assert kept.read_bytes() == before
    if kind == "folder":
        assert sorted(os.listdir(out)) == ["old.txt"]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [3])
def test_a_force_route_killed_by_sigkill_leaves_the_old_trace_byte_identical(inputs: Inputs, tmp_path: Path,
                                                                            seed: int) -> None:  # fmt: skip
    rows = [{"id": str(i), "instruction": f"put the bowl on the plate number {i}"} for i in range(400)]
    source = tmp_path / "in.jsonl"
    source.write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "run.mcap"
    out.write_bytes(inputs.trace.read_bytes())
    before = out.read_bytes()
    argv = [sys.executable, "-m", "town_cli.main", "route", str(source), "--out", str(out), "--force"]
    proc = subprocess.Popen(argv, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline, partial = time.monotonic() + 240, None
        while time.monotonic() < deadline and proc.poll() is None:
            found = [p for p in tmp_path.iterdir() if p.name.startswith(".run.mcap.") and p.name.endswith(".partial")]
            if found and _routes(found[0]) >= 5:
                partial = found[0]
                break
            time.sleep(0.02)
        assert partial is not None and proc.poll() is None, "no partial trace appeared before the deadline"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert out.read_bytes() == before
    # The killed run's own routes are under the partial name, readable up to the cut.
    with pytest.raises(TraceTruncatedError):
        list(iter_trace(partial))
    assert _routes(partial) >= 5


def _routes(path: Path) -> int:
    count = 0
    try:
        for record in iter_trace(path):
            count += isinstance(record, Route)
    except TraceError:
        pass
    return count


# ---------------------------------------------------------------------------------------------
# Two runs to one output at once: exactly one succeeds
# ---------------------------------------------------------------------------------------------


def _race(argv: list[str], runs: int = 2) -> list[tuple[int, str]]:
    """Start `runs` `town` processes with `argv` at once; (exit code, stderr) of each."""
    procs = [subprocess.Popen([str(BIN / "town"), *argv], env=_env(), stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True) for _ in range(runs)]  # fmt: skip
    return [(p.wait(timeout=300), p.stderr.read() if p.stderr else "") for p in procs]


CONCURRENT: list[tuple[str, Argv]] = [
    ("route --out", FILE_OUTPUTS[0][1]),
    ("verify --json", FILE_OUTPUTS[1][1]),
    ("verify --junit", FILE_OUTPUTS[2][1]),
    ("replay --json", FILE_OUTPUTS[3][1]),
    ("trace recover --out", FILE_OUTPUTS[4][1]),
    ("import lerobot --out", FILE_OUTPUTS[5][1]),
    ("report --out", FOLDER_OUTPUTS[0][1]),
    ("db export --parquet", FOLDER_OUTPUTS[1][1]),
    ("eval --out", NAMED_OUTPUTS[0][1]),
]


@pytest.mark.slow
@pytest.mark.parametrize("argv", [c[1] for c in CONCURRENT], ids=_ids(CONCURRENT))  # type: ignore[arg-type]
def test_of_two_concurrent_runs_to_one_output_exactly_one_succeeds(inputs: Inputs, tmp_path: Path,
                                                                   argv: Argv) -> None:  # fmt: skip
    out = tmp_path / "out"
    results = _race(argv(inputs, out))
    assert sorted(code for code, _ in results) == [EXIT_OK, EXIT_USAGE], results
    loser = next(err for code, err in results if code == EXIT_USAGE)
    assert "exists" in loser or "already holds" in loser or "another run" in loser, loser
    assert len([line for line in loser.splitlines() if "error" in line]) == 1 and "Traceback" not in loser
    assert out.exists() and not [p for p in tmp_path.rglob("*") if p.name.endswith(".partial")]
    if argv(inputs, out)[0] == "eval":  # the summary describes the traces beside it
        summary = json.loads((out / "summary.json").read_text())
        assert sorted(p.name for p in out.glob("eval-*.mcap")) == summary["traces"]


def test_concurrent_db_builds_of_one_database_load_each_file_once(
    inputs: Inputs, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "audit.duckdb"
    # A database is extended, never replaced: a build that waited for another one finds its files loaded.
    results = _race(["db", "build", str(inputs.trace), "--out", str(out), "--quiet"])
    assert EXIT_OK in [code for code, _ in results], results
    for code, err in results:
        assert code == EXIT_OK or (code == EXIT_USAGE and "another" in err), results
    _, stdout, _ = run(capsys, "sql", str(out), "SELECT count(*) AS n FROM runs", "--format", "csv")
    assert stdout.split() == ["n", "1"]


# ---------------------------------------------------------------------------------------------
# Odd paths: one stderr line, exit 3
# ---------------------------------------------------------------------------------------------


def _odd_file(kind: str, tmp: Path) -> Path:
    if kind == "missing parent folder":
        return tmp / "missing" / "out"
    if kind == "a folder where a file is expected":
        (tmp / "out").mkdir()
        return tmp / "out"
    if kind == "a file where a folder is expected":
        (tmp / "file").write_bytes(OLD)
        return tmp / "file" / "out"
    return Path("/proc/town-evidence-out")


def _odd_folder(kind: str, tmp: Path) -> Path:
    if kind == "a folder where a file is expected":  # for a folder output: a file where the folder goes
        (tmp / "out").write_bytes(OLD)
        return tmp / "out"
    return _odd_file(kind, tmp)


ODD_KINDS = ["missing parent folder", "a folder where a file is expected", "a file where a folder is expected",
             "unwritable place (/proc)"]  # fmt: skip
ODD = [(f"{name}: {kind}", argv, make, kind)
       for name, argv, make in [*[(n, a, _odd_file) for n, a in FILE_OUTPUTS],
                                ("db build --out", lambda i, out: ["db", "build", str(i.trace), "--out", str(out)],
                                 _odd_file),
                                *[(n, a, _odd_folder) for n, a in FOLDER_OUTPUTS],
                                *[(n, a, _odd_folder) for n, a, _ in NAMED_OUTPUTS]]
       for kind in ODD_KINDS]  # fmt: skip


@pytest.mark.usefixtures("fast_encoder")
@pytest.mark.parametrize(("argv", "make", "kind"), [c[1:] for c in ODD], ids=_ids(ODD))  # type: ignore[arg-type]
def test_an_odd_output_path_is_one_line_and_exit_3(
    inputs: Inputs, tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: Argv,
    make: Callable[[str, Path], Path], kind: str,
) -> None:  # fmt: skip
    out = make(kind, tmp_path)
    has_force = argv(inputs, out)[:2] != ["db", "build"]  # it extends, never replaces
    for force in ([], ["--force"]) if has_force else ([],):
        code, stdout, err = run(capsys, *argv(inputs, out), *force)
        assert code == EXIT_USAGE, (code, err)
        line = one_line(err)
        assert str(out) in line and "usage error" in line, line
    assert not Path("/proc/town-evidence-out").exists()


# ---------------------------------------------------------------------------------------------
# town sql cannot reach the file system
# ---------------------------------------------------------------------------------------------

ESCAPES = [
    ("COPY TO", "COPY routes TO '{tmp}/leak.csv'"),
    ("COPY query TO", "COPY (SELECT 1) TO '{tmp}/leak.parquet' (FORMAT parquet)"),
    ("read_csv", "SELECT * FROM read_csv('/etc/passwd')"),
    ("read_text", "SELECT * FROM read_text('/etc/hostname')"),
    ("glob", "SELECT * FROM glob('/*')"),
    ("ATTACH READ_WRITE", "ATTACH '{tmp}/leak.duckdb' AS leak (READ_WRITE)"),
    ("EXPORT DATABASE", "EXPORT DATABASE '{tmp}/leak'"),
    ("INSTALL", "INSTALL httpfs"),
    ("LOAD", "LOAD httpfs"),
    ("turn access back on", "SET enable_external_access = true"),
    ("unlock the configuration", "SET lock_configuration = false"),
]


@pytest.mark.parametrize("source", ["database", "traces"])
@pytest.mark.parametrize("sql", [c[1] for c in ESCAPES], ids=_ids(ESCAPES))  # type: ignore[arg-type]
def test_sql_cannot_touch_the_file_system(
    inputs: Inputs, tmp_path: Path, capsys: pytest.CaptureFixture[str], sql: str, source: str
) -> None:
    path = inputs.db if source == "database" else inputs.trace
    code, stdout, err = run(capsys, "sql", str(path), sql.format(tmp=tmp_path))
    assert code == EXIT_USAGE and stdout == ""
    assert one_line(err).startswith("town sql: usage error: ")
    assert os.listdir(tmp_path) == []


def test_sql_still_answers_queries(inputs: Inputs, capsys: pytest.CaptureFixture[str]) -> None:
    for path in (inputs.db, inputs.trace):
        code, stdout, _ = run(capsys, "sql", str(path), "SELECT count(*) AS n FROM routes", "--format", "csv")
        assert (code, stdout.split()) == (EXIT_OK, ["n", str(len(INSTRUCTIONS) * 4)])


# ---------------------------------------------------------------------------------------------
# Failed commands leave nothing behind
# ---------------------------------------------------------------------------------------------


def test_a_failed_first_db_build_leaves_no_database(inputs: Inputs, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    out = tmp_path / "audit.duckdb"
    code, _, err = run(capsys, "db", "build", str(inputs.cut), "--out", str(out))
    assert code == EXIT_DATA and "cut.mcap" in one_line(err)
    code, _, _ = run(capsys, "db", "build", str(tmp_path / "none"), "--out", str(out))
    assert code == EXIT_USAGE and os.listdir(tmp_path) == []


def test_a_failed_report_leaves_no_folder(inputs: Inputs, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, _ = run(capsys, "report", str(inputs.cut), "--out", str(tmp_path / "report"))
    assert code == EXIT_DATA and os.listdir(tmp_path) == []


def test_db_build_extends_an_existing_database_in_one_swap(inputs: Inputs, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    out = tmp_path / "audit.duckdb"
    out.write_bytes(inputs.db.read_bytes())
    other = tmp_path / "other.mcap"
    other.write_bytes(inputs.cut.read_bytes())
    code, _, _ = run(capsys, "db", "build", str(other), "--out", str(out))
    assert code == EXIT_DATA and out.read_bytes() == inputs.db.read_bytes()  # nothing new committed: untouched
    assert run(capsys, "sql", str(out), "SELECT count(*) FROM runs", "--format", "csv")[1].split() == ["count_star()",
                                                                                                     "1"]  # fmt: skip
    (tmp_path / "x.duckdb").write_bytes(OLD)
    code, _, err = run(capsys, "db", "build", str(inputs.trace), "--out", str(tmp_path / "x.duckdb"))
    assert code == EXIT_USAGE and "not a DuckDB database" in one_line(err)
    assert (tmp_path / "x.duckdb").read_bytes() == OLD


# ---------------------------------------------------------------------------------------------
# A closed stdout
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("argv", [["town-verify", "{trace}"], ["town", "sql", "{db}", "SELECT * FROM routes"],
                                  ["town", "verify", "{trace}", "--json", "-"]],
                         ids=["town-verify", "town sql", "town verify --json -"])  # fmt: skip
def test_a_closed_stdout_exits_quietly_with_141(inputs: Inputs, argv: list[str]) -> None:
    command = [str(BIN / argv[0]), *(a.format(trace=inputs.trace, db=inputs.db) for a in argv[1:])]
    read, write = os.pipe()
    os.close(read)  # `| head` that has already gone
    try:
        done = subprocess.run(command, stdout=write, stderr=subprocess.PIPE, text=True, env=_env(), timeout=120,
                              check=False)  # fmt: skip
    finally:
        os.close(write)
    assert (done.returncode, done.stderr) == (EXIT_BROKEN_PIPE, "")


# ---------------------------------------------------------------------------------------------
# town eval --force, town eval --policy, town demo
# ---------------------------------------------------------------------------------------------

TINY = EvalConfig(suites=("object",), axes=("none",), methods=("base",))


def _summary_matches_traces(out: Path) -> list[str]:
    summary = json.loads((out / "summary.json").read_text())
    names = sorted(p.name for p in out.glob("eval-*.mcap"))
    assert names == sorted(summary["traces"])
    assert {read_trace(out / n).header.run_id.rsplit("-", 1)[0] for n in names} == {summary["run_id"]}
    return names


@pytest.mark.slow
def test_eval_force_swaps_in_a_finished_run_and_a_failed_one_leaves_the_old(tmp_path: Path) -> None:
    out = tmp_path / "eval"
    out.mkdir()
    (out / "notes.txt").write_bytes(OLD)  # not the evaluation's: never touched
    run_eval(TINY, out, progress=False)
    assert _summary_matches_traces(out) == ["eval-base-s0.mcap"]
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    with pytest.raises(UsageError, match="already holds"):
        run_eval(TINY, out, progress=False)
    failing = EvalConfig(suites=("object",), axes=("none",), methods=("base",),
                         policy="tests.replay.test_eval_worker_error:NanPolicy")  # fmt: skip
    with pytest.raises(Exception, match="expected a finite number"):
        run_eval(failing, out, force=True, progress=False)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    (partial,) = [p for p in out.iterdir() if p.name.endswith(".partial")]  # the failed run's evidence
    assert [p.name for p in partial.iterdir()] == ["eval-base-s0.mcap"]
    # A run of another method: the new trace replaces the old run's, summary.json describes it.
    run_eval(EvalConfig(suites=("object",), axes=("none",), methods=("town",)), out, force=True, progress=False)
    assert _summary_matches_traces(out) == ["eval-town-s0.mcap"]
    assert (out / "notes.txt").read_bytes() == OLD


def test_eval_with_a_policy_spec_naming_no_policy_is_one_line(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    code, _, err = run(capsys, "eval", *EVAL_ARGS, "--policy", "json:dumps", "--out", str(tmp_path / "eval"))
    assert code == EXIT_USAGE and "json:dumps" in one_line(err)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("earlier", ["libero/libero_base.mcap", "eval/summary.json", "eval/eval-town-s0.mcap",
                                     "report/report.md"])  # fmt: skip
def test_demo_refuses_to_start_over_an_earlier_demo_and_touches_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], earlier: str
) -> None:
    planted = [tmp_path / earlier, tmp_path / "libero" / "mine.txt"]  # a file of the user's beside it
    for path in planted:
        path.parent.mkdir(exist_ok=True)
        path.write_bytes(OLD)
    code, stdout, err = run(capsys, "demo", "--out-dir", str(tmp_path))
    assert code == EXIT_USAGE and stdout == "", err
    assert "--force" in one_line(err)
    assert all(path.read_bytes() == OLD for path in planted)
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_file()) == sorted(
        str(p.relative_to(tmp_path)) for p in planted)
