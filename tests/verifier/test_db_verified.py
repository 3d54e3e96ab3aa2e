"""The audit database loads only what `town verify` accepts, and a repeated route never counts twice.

A real trace with one route edited (tests/verifier/tamper.py) is refused by `db.build`, `town db
build`, `town sql` and `town report` (exit 2, the message naming the file, the route and the first
property); with allow_invalid it loads flagged (`runs.verified`, `verify_findings`, the views'
unverified counts, `unverified_traces`). A route written twice loads once, with a finding.
"""

from __future__ import annotations

from pathlib import Path

import duckdb
import pytest

from schema.errors import DataError
from schema.hashing import sha256_file
from schema.io import read_trace
from tests.verifier.conftest import Traces
from tests.verifier.tamper import Tamper, duplicate_route, duplicate_route_renumbered, rejected_prompt_byte_rehashed
from verifier import db, db_cli


def rows(source: Path, sql: str) -> list[tuple[object, ...]]:
    return db.query(source, sql)[1]


@pytest.fixture(scope="module")
def edited(traces: Traces, tmp_path_factory: pytest.TempPathFactory) -> Tamper:
    """The strict trace with one rejected route's p* changed and rehashed: I1 fires on that route."""
    return rejected_prompt_byte_rehashed(traces.strict, tmp_path_factory.mktemp("edited") / "edited.mcap", 3)


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_trace_the_verifier_rejects_is_refused(traces: Traces, edited: Tamper, tmp_path: Path, jobs: int) -> None:
    out = tmp_path / "a.duckdb"
    with pytest.raises(db.RejectedTraceError) as caught:
        db.build([traces.task_prior, edited.path, traces.episode], out, progress=False, jobs=jobs)
    err = caught.value
    assert isinstance(err, db.LoadError) and isinstance(err, DataError)
    message = str(err)
    assert message.startswith(f"{edited.path}: route {edited.route_id}: I1 violated: ")
    assert "--allow-invalid" in message and "\n" not in message
    assert [Path(f.path) for f in err.committed] == [traces.task_prior]
    assert rows(out, "SELECT count(*) FROM runs") == [(1,)]
    assert rows(out, f"SELECT count(*) FROM routes WHERE file_sha256 = '{sha256_file(edited.path)}'") == [(0,)]


def test_allow_invalid_loads_it_flagged_in_every_view(traces: Traces, edited: Tamper, tmp_path: Path) -> None:
    out = tmp_path / "a.duckdb"
    result = db.build([traces.strict, edited.path], out, progress=False, allow_invalid=True)
    assert [Path(f.path) for f in result.unverified] == [edited.path]
    assert result.unverified[0].violations >= 1
    edited_sha, strict_sha = sha256_file(edited.path), sha256_file(traces.strict)
    flags = dict(rows(out, "SELECT file_sha256, verified FROM runs"))
    assert flags == {edited_sha: False, strict_sha: True}
    findings = rows(out, "SELECT property_id, route_id, warning FROM verify_findings WHERE file_sha256 = "
                         f"'{edited_sha}' ORDER BY position")  # fmt: skip
    assert ("I1", edited.route_id, False) in findings
    assert rows(out, f"SELECT count(*) FROM verify_findings WHERE file_sha256 = '{strict_sha}'") == [(0,)]
    # route_audit counts the unverified routes beside every total.
    routes = len(read_trace(traces.strict).routes)
    assert rows(out, "SELECT sum(routes), sum(unverified_routes), max(unverified_files) FROM route_audit") == [
        (2 * routes, routes, 1)
    ]
    listed = rows(out, "SELECT path, first_property, first_route_id FROM unverified_traces")
    assert listed == [(str(edited.path.resolve()), "I1", edited.route_id)]
    with db.connect(out) as con:
        found = db.unverified_files(con)
    assert found is not None and [(path, prop) for path, prop, _ in found] == [(str(edited.path.resolve()), "I1")]
    assert found[0][2] is not None and "resolved_prompt differs" in found[0][2]


def test_warnings_do_not_make_a_trace_unverified(traces: Traces, tmp_path: Path) -> None:
    out = tmp_path / "a.duckdb"
    db.build([traces.paper], out, progress=False)  # paper: W1 findings are warnings
    [(verified, violations, warnings)] = rows(out, "SELECT verified, violations, warnings FROM runs")
    assert verified is True and violations == 0 and warnings > 0
    assert rows(out, "SELECT DISTINCT property_id, warning FROM verify_findings") == [("W1", True)]
    assert rows(out, "SELECT count(*) FROM unverified_traces") == [(0,)]


@pytest.mark.parametrize("mutation", [duplicate_route, duplicate_route_renumbered], ids=["same-seq", "renumbered"])
def test_a_route_logged_twice_loads_once(traces: Traces, tmp_path: Path, mutation: object) -> None:
    assert callable(mutation)
    doubled: Tamper = mutation(traces.strict, tmp_path / "doubled.mcap", 5)
    with pytest.raises(db.RejectedTraceError, match=rf"^{doubled.path}: route {doubled.route_id}: S1 violated: "):
        db.build([doubled.path], tmp_path / "refused.duckdb", progress=False)
    out = tmp_path / "a.duckdb"
    result = db.build([doubled.path], out, progress=False, allow_invalid=True)
    honest = tmp_path / "honest.duckdb"
    db.build([traces.strict], honest, progress=False)
    counted = "SELECT (SELECT count(*) FROM routes), (SELECT count(*) FROM candidates), (SELECT count(*) FROM checks)"
    assert rows(out, counted) == rows(honest, counted)
    assert rows(out, f"SELECT count(*) FROM routes WHERE route_id = '{doubled.route_id}'") == [(1,)]
    assert result.loaded[0].dropped == 1 and result.loaded[0].routes == len(read_trace(traces.strict).routes)
    assert rows(out, "SELECT sum(routes) FROM route_audit") == rows(honest, "SELECT sum(routes) FROM route_audit")
    loader = rows(out, "SELECT property_id, route_id, reason FROM verify_findings WHERE reason LIKE 'loader:%'")
    assert [(p, r) for p, r, _ in loader] == [("S1", doubled.route_id)]
    assert "repeats route" in str(loader[0][2])


def test_the_route_key_is_enforced(traces: Traces, tmp_path: Path) -> None:
    out = tmp_path / "a.duckdb"
    db.build([traces.task_prior], out, progress=False)
    con = duckdb.connect(str(out))
    try:
        with pytest.raises(duckdb.ConstraintException):
            con.execute("INSERT INTO routes SELECT * FROM routes LIMIT 1")
    finally:
        con.close()


def test_the_commands_refuse_or_flag(traces: Traces, edited: Tamper, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    out = tmp_path / "cli.duckdb"
    assert db_cli.db_main(["build", str(edited.path), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"town db: error: {edited.path}: route {edited.route_id}: I1 violated: ")
    assert err.count("\n") == 1
    assert db_cli.db_main(["build", str(edited.path), "--out", str(out), "--allow-invalid"]) == 0
    assert "UNVERIFIED" in capsys.readouterr().out
    query = "SELECT count(*) FROM routes"
    assert db_cli.sql_main([str(edited.path), query]) == 2
    assert capsys.readouterr().err.startswith(f"town sql: error: {edited.path}: route {edited.route_id}: I1")
    for source in (str(edited.path), str(out)):
        extra = ["--allow-invalid"] if source.endswith(".mcap") else []
        assert db_cli.sql_main([source, query, "--format", "csv", *extra]) == 0
        captured = capsys.readouterr()
        assert captured.out.splitlines()[1] == str(len(read_trace(traces.strict).routes))
        assert captured.err.startswith("town sql: warning: 1 trace file(s) failed verification")


def test_the_report_refuses_or_names_the_unverified_files(traces: Traces, edited: Tamper, tmp_path: Path) -> None:
    from verifier.audit_report import write_report

    with pytest.raises(db.RejectedTraceError):
        write_report([str(traces.task_prior), str(edited.path)], tmp_path / "refused")
    assert not (tmp_path / "refused").exists()
    write_report([str(traces.task_prior), str(edited.path)], tmp_path / "report", allow_invalid=True)
    text = (tmp_path / "report" / "report.md").read_text(encoding="utf-8")
    assert "WARNING: 1 trace file(s) failed town verify" in text
    assert str(edited.path.resolve()) in text and f"| I1 | {edited.route_id} |" in text
    write_report([str(traces.task_prior)], tmp_path / "clean")
    assert "Every trace file passed town verify" in (tmp_path / "clean" / "report.md").read_text(encoding="utf-8")
