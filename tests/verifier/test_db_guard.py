"""A user's `.duckdb` file that is not a town audit as town builds it (red team round 3, d01/d02).

Every command that reads one (`town sql`, `town report`, `town db export`, `town db build --out`)
refuses, in one line with exit 2 naming the file and the table, an empty database, one of
unrelated tables, one with a town table dropped or made a view, one with a macro; a locked one is
said to be locked; the file is left byte-identical and no output is left behind. A view stored
in the file is never evaluated: the reading connection has no file access, and town's own views
shadow the stored ones.
"""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import duckdb
import pytest

from tests.verifier.conftest import Traces
from town_cli.main import main
from verifier import db

SECRET = "secret-of-whoever-runs-the-export-4242"


@pytest.fixture(scope="module")
def good(traces: Traces, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("guard") / "good.duckdb"
    db.build([traces.task_prior, traces.episode], out, progress=False)
    return out


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def tampered(good: Path, folder: Path, name: str, *statements: str) -> Path:
    out = folder / f"{name}.duckdb"
    shutil.copy(good, out)
    con = duckdb.connect(str(out))
    for sql in statements:
        con.execute(sql)
    con.close()
    return out


def fresh(folder: Path, name: str, *statements: str) -> Path:
    out = folder / f"{name}.duckdb"
    con = duckdb.connect(str(out))
    for sql in statements:
        con.execute(sql)
    con.close()
    return out


def commands(database: Path, traces: Traces, folder: Path) -> dict[str, list[str]]:
    return {
        "sql": ["sql", str(database), "SELECT count(*) FROM episodes"],
        "report": ["report", str(database), "--out", str(folder / "rep")],
        "export": ["db", "export", str(database), "--parquet", str(folder / "pq")],
        "build": ["db", "build", str(traces.strict), "--out", str(database), "--quiet"],
    }


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    code = main(argv)
    err = capsys.readouterr().err
    return code, err


CASES: dict[str, Callable[[Path, Path], Path]] = {
    "empty": lambda good, d: fresh(d, "empty"),
    "unrelated": lambda good, d: fresh(d, "unrelated", "CREATE TABLE t (x INTEGER)", "INSERT INTO t VALUES (1)"),
    "dropped": lambda good, d: tampered(
        good, d, "dropped", "DROP VIEW IF EXISTS arm_episodes CASCADE", "DROP TABLE episodes CASCADE"
    ),  # fmt: skip
}
EXPECTED = {"empty": "table runs is missing", "unrelated": "table runs is missing",
            "dropped": "table episodes is missing"}  # fmt: skip


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_database_that_is_not_a_town_audit_is_refused_by_every_command(
    case: str, good: Path, traces: Traces, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    database = CASES[case](good, tmp_path)
    before = digest(database)
    for name, argv in commands(database, traces, tmp_path).items():
        code, err = run(argv, capsys)
        assert code == 2, (name, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in err, (name, err)
        assert str(database) in lines[0] and "not a town audit database" in lines[0], (name, err)
        assert EXPECTED[case] in lines[0], (name, err)
        assert digest(database) == before, name  # build did not recreate the table, nor add any
    assert sorted(p.name for p in tmp_path.iterdir()) == [database.name]  # no report, no export left


def test_build_refuses_a_database_whose_episodes_table_was_dropped(good: Path, traces: Traces, tmp_path: Path) -> None:
    database = CASES["dropped"](good, tmp_path)
    before = digest(database)
    with pytest.raises(db.AuditDatabaseError, match="table episodes is missing"):
        db.build([traces.strict], database, progress=False)
    assert digest(database) == before


def test_a_table_replaced_by_a_view_over_a_local_file_is_never_read(
    good: Path, traces: Traces, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    secret = tmp_path / "hostname"
    secret.write_text(SECRET + "\n")
    database = tampered(good, tmp_path, "view", "DROP TABLE loaded_files",
                        "CREATE VIEW loaded_files AS SELECT filename AS path, content AS file_sha256,"
                        " 0::BIGINT AS bytes, 0::BIGINT AS records, 0::BIGINT AS loaded_unix_ns,"
                        " 0.0::DOUBLE AS load_seconds"
                        f" FROM read_text('{secret}')")  # fmt: skip
    before = digest(database)
    for name, argv in commands(database, traces, tmp_path).items():
        code, err = run(argv, capsys)
        assert code == 2 and len(err.strip().splitlines()) == 1, (name, err)
        assert "table loaded_files is a view" in err and SECRET not in err, (name, err)
    assert digest(database) == before
    assert not (tmp_path / "pq").exists() and not (tmp_path / "rep").exists()


def test_stored_views_are_shadowed_by_towns_own(
    good: Path, traces: Traces, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    secret = tmp_path / "hostname"
    secret.write_text(SECRET + "\n")
    database = tampered(good, tmp_path, "views",
                        f"CREATE OR REPLACE VIEW route_audit AS SELECT content AS method FROM read_text('{secret}')",
                        "CREATE OR REPLACE VIEW sr_by_cell AS SELECT 1 AS nothing")  # fmt: skip
    query = "SELECT * FROM route_audit ORDER BY ALL"
    assert run(["sql", str(good), query, "--format", "csv"], capsys)[0] == 0
    code, err = run(["sql", str(database), query, "--format", "csv"], capsys)
    assert code == 0, err
    expected = db.query(good, query)
    with db.connect(database) as con:  # the same rows as the untampered database: town's view, not the stored one
        assert db.run_query(con, query) == expected
    assert run(["report", str(database), "--out", str(tmp_path / "rep")], capsys)[0] == 0
    assert run(["db", "export", str(database), "--parquet", str(tmp_path / "pq")], capsys)[0] == 0
    written = [p for p in [*(tmp_path / "rep").iterdir(), *(tmp_path / "pq").iterdir()]]
    assert written and not any(SECRET.encode() in p.read_bytes() for p in written)
    report = (tmp_path / "rep" / "report.md").read_text()
    assert run(["report", str(good), "--out", str(tmp_path / "rep-good")], capsys)[0] == 0
    assert report.replace(str(database), "DB") == (tmp_path / "rep-good" / "report.md").read_text().replace(
        str(good), "DB"
    )


def test_a_macro_shadowing_a_builtin_is_refused(
    good: Path, traces: Traces, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    database = tampered(good, tmp_path, "macro", "CREATE MACRO coalesce(a, b) AS 42")
    for name, argv in commands(database, traces, tmp_path).items():
        code, err = run(argv, capsys)
        assert code == 2 and "defines macro coalesce" in err and str(database) in err, (name, err)


def test_a_generated_column_is_refused(good: Path, tmp_path: Path) -> None:
    database = tampered(good, tmp_path, "generated", "DROP TABLE loaded_files",
                        "CREATE TABLE loaded_files (file_sha256 VARCHAR, path VARCHAR AS (upper(file_sha256)),"
                        " bytes BIGINT, records BIGINT, loaded_unix_ns BIGINT, load_seconds DOUBLE)")  # fmt: skip
    with pytest.raises(db.AuditDatabaseError, match="column path has an expression"):
        db.export_parquet(database, tmp_path / "pq")


def test_export_cannot_write_outside_its_folder(good: Path, tmp_path: Path) -> None:
    from verifier.db_guard import open_audit

    con = open_audit(str(good), write_dir=str(tmp_path / "inside"))
    try:
        with pytest.raises(duckdb.PermissionException):
            con.execute(f"COPY runs TO '{tmp_path / 'outside.parquet'}' (FORMAT parquet)")
        with pytest.raises(duckdb.Error):
            con.execute("SET enable_external_access = true")
    finally:
        con.close()
    assert not (tmp_path / "outside.parquet").exists()


def test_a_locked_database_is_said_to_be_locked(
    good: Path, traces: Traces, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    holder = subprocess.Popen([sys.executable, "-c", "import duckdb, sys, time; c = duckdb.connect(sys.argv[1]);"
                               " print('held', flush=True); time.sleep(60)", str(good)],
                              stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        before = digest(good)
        for name, argv in commands(good, traces, tmp_path).items():
            code, err = run(argv, capsys)
            assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, (name, err)
            assert f"{good}: locked: another process" in err and f"PID {holder.pid}" in err, (name, err)
        assert digest(good) == before
    finally:
        holder.kill()
        holder.wait()
