"""The DuckDB audit database against the traces it was built from, read independently with `read_trace`.

Every count is computed in Python from the records and compared with the tables and views: routes
per method, profile and state, candidates and checks, exact-Base restorations, signature-kept
authorizations, episodes and steps; `sr_by_cell` and `paired_outcomes` on two hand-built episode
traces of two methods that share initial states. Then: incremental builds, one transaction per
file, `town db` / `town sql` outputs and exit codes, Parquet export.
"""

from __future__ import annotations

import json
import shutil
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import duckdb
import pytest
from pydantic import ValidationError

from schema.errors import DataError
from schema.hashing import sha256_file, sha256_text
from schema.io import TraceContents, TraceWriter, read_trace
from schema.records import Episode, Step
from tests.verifier.conftest import POLICY, Traces, libero_instructions
from tests.verifier.tamper import truncate
from town_core.interface import TownInterface
from verifier import db, db_cli, db_messages

# The hand-built episode arms: (suite, axis) cells, and initial states per cell.
CELLS = (("libero_spatial", "language"), ("libero_spatial", "camera"), ("libero_object", "language"))
STATES_PER_CELL = 3
Arm = tuple[str, Callable[[int], bool | None]]
# Two methods; their outcomes differ on some shared initial states. `town` also runs one unpaired
# state per cell and leaves one episode unjudged (success None).
ARMS: dict[str, Arm] = {
    "base": ("base", lambda k: k % 2 == 0),
    "town": ("town", lambda k: None if k == 1 else k != 2),
}


def state_hash(suite: str, axis: str, k: int) -> str:
    return sha256_text(f"initial state {suite} {axis} {k}")


def write_arm(interface: TownInterface, path: Path, name: str) -> Path:
    """One episode per (cell, initial state), each after its route and two steps, outcomes by `ARMS[name]`."""
    _, outcome = ARMS[name]
    header = interface.header.model_copy(update={"policy": POLICY})
    texts = libero_instructions()
    states = STATES_PER_CELL + (1 if name == "town" else 0)
    with TraceWriter(path, header, compact=False) as writer:
        n = 0
        for suite, axis in CELLS:
            for k in range(states):
                route = interface.resolve(texts[n % len(texts)], input_id=f"{name}-{n}").route
                writer.write(route)
                episode_id = f"{name}-ep-{n}"
                for t in range(2):
                    writer.write(Step(episode_id=episode_id, route_id=route.route_id, t=t,
                                      prompt_sha256=route.resolved_prompt_sha256, action=(0.5 * t, float(k)),
                                      state_sha256=sha256_text(f"{episode_id} {t}"), generator=POLICY.policy_id,
                                      generator_sha256=POLICY.parameter_sha256))  # fmt: skip
                writer.write(Episode(episode_id=episode_id, route_id=route.route_id, backend="test", suite=suite,
                                     task=f"task-{k % 2}", axis=axis, cell=f"{suite}/{axis}", seed=k,
                                     initial_state_sha256=state_hash(suite, axis, k), steps=2,
                                     success=outcome(k)))  # fmt: skip
                n += 1
        # An episode without an initial-state hash is never paired (one step: a judged episode ran at least one).
        route = interface.resolve(texts[0], input_id=f"{name}-nostate").route
        writer.write(route)
        writer.write(Step(episode_id=f"{name}-nostate", route_id=route.route_id, t=0,
                          prompt_sha256=route.resolved_prompt_sha256, action=(0.0, 0.0),
                          state_sha256=sha256_text(f"{name}-nostate 0"), generator=POLICY.policy_id,
                          generator_sha256=POLICY.parameter_sha256))  # fmt: skip
        writer.write(Episode(episode_id=f"{name}-nostate", route_id=route.route_id, backend="test",
                             suite=CELLS[0][0], axis=CELLS[0][1], cell="x", steps=1, success=True))  # fmt: skip
    return path


@pytest.fixture(scope="module")
def arms(town: Callable[..., TownInterface], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Episode traces of `base` and `town` (strict) that share initial states."""
    folder = tmp_path_factory.mktemp("arms")
    base = write_arm(town(method="base", run_id="arm-base"), folder / "arm_base.mcap", "base")
    ours = write_arm(town(method="town", profile="strict", run_id="arm-town"), folder / "arm_town.mcap", "town")
    return base, ours


@pytest.fixture(scope="module")
def sources(traces: Traces, arms: tuple[Path, Path]) -> list[Path]:
    return [traces.strict, traces.paper, traces.task_prior, traces.episode, *arms]


@pytest.fixture(scope="module")
def contents(sources: list[Path]) -> list[TraceContents]:
    return [read_trace(p) for p in sources]


@pytest.fixture(scope="module")
def audit(sources: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Every source trace in one database (small batches, so that a file spans many inserts)."""
    out = tmp_path_factory.mktemp("audit") / "audit.duckdb"
    result = db.build(sources, out, progress=False, batch_rows=25)
    assert [Path(f.path) for f in result.loaded] == sources and not result.skipped
    return out


def rows(source: Any, sql: str) -> list[tuple[Any, ...]]:
    return db.query(source, sql)[1]


def table_rows(database: Path) -> dict[str, int]:
    return {t.name: rows(database, f"SELECT count(*) FROM {t.name}")[0][0] for t in db.TABLES}


# ---------------------------------------------------------------------------------------------
# Tables against the traces
# ---------------------------------------------------------------------------------------------


def test_runs_one_row_per_file(audit: Path, sources: list[Path], contents: list[TraceContents]) -> None:
    sql = ("SELECT file_sha256, path, run_id, method, profile, renderer, top_k, alpha_obj, eta, encoder_id, policy_id,"
           " routes, steps, episodes FROM runs")  # fmt: skip
    got = {r[0]: r[1:] for r in rows(audit, sql)}
    expected = {}
    for path, c in zip(sources, contents, strict=True):
        h = c.header
        expected[sha256_file(path)] = (
            str(path.resolve()), h.run_id, h.method, h.profile, h.renderer, h.top_k, h.coefficients.alpha_obj,
            h.coefficients.eta, h.encoder.encoder_id if h.encoder else None, h.policy.policy_id if h.policy else None,
            len(c.routes), len(c.steps), len(c.episodes),
        )  # fmt: skip
    assert got == expected


def test_routes_per_method_profile_and_state(audit: Path, contents: list[TraceContents]) -> None:
    expected = Counter((r.method, c.header.profile, r.state) for c in contents for r in c.routes)
    got = rows(audit, "SELECT r.method, u.profile, r.state, count(*) FROM routes r JOIN runs u USING (file_sha256)"
                      " GROUP BY ALL")  # fmt: skip
    assert Counter({(m, p, s): n for m, p, s, n in got}) == expected
    assert {s for _, _, s, _ in got} == {"bypass", "rejected", "authorized"}


def test_route_columns_equal_the_records(audit: Path, contents: list[TraceContents]) -> None:
    got = {(r[0], r[1]): r[2:] for r in rows(audit, """
        SELECT run_id, route_id, seq, input_id, label, instruction, base_prompt_sha256, resolved_instruction,
          resolved_prompt_sha256, state, admitted, authorized_rank, authorized_entry_id, capsule_text,
          capsule_fields_from, task_obj, task_rel, task_tgt, resolved_obj, resolved_rel, resolved_tgt,
          signature_preserved, task_issues, retrievals, scores, checks, renders, resolutions, parse_ns, render_ns
        FROM routes""")}  # fmt: skip
    expected = {}
    for c in contents:
        for r in c.routes:
            cap, ts, rs, b = r.capsule, r.task_signature, r.resolved_signature, r.budget
            expected[(c.header.run_id, r.route_id)] = (
                r.seq, r.input_id, r.label, r.instruction, r.base_prompt_sha256, r.resolved_instruction,
                r.resolved_prompt_sha256, r.state, r.admitted, r.authorized_rank, r.authorized_entry_id,
                cap.text if cap else None, cap.fields_from if cap else None, ts.obj, ts.rel, ts.tgt, rs.obj, rs.rel,
                rs.tgt, r.signature_preserved, list(r.task.issues), b.retrievals, b.scores, b.checks, b.renders,
                b.resolutions, r.timings.parse_ns, r.timings.render_ns,
            )  # fmt: skip
    assert got == expected


def test_candidates_and_checks(audit: Path, contents: list[TraceContents]) -> None:
    candidates: Counter[tuple[Any, ...]] = Counter()
    checks: Counter[tuple[Any, ...]] = Counter()
    for c in contents:
        for r in c.routes:
            for cand in r.candidates:
                candidates[(r.route_id, cand.clip_rank, r.order.index(cand.entry_id) + 1, cand.entry_id,
                            cand.similarity, cand.m_obj, cand.r_tgt, cand.score)] += 1  # fmt: skip
            for k in r.checks:
                checks[(r.route_id, k.rank, k.entry_id, k.eligible, tuple(k.reasons))] += 1
    got_candidates = rows(audit, "SELECT route_id, clip_rank, order_rank, entry_id, similarity, m_obj, r_tgt, score"
                                 " FROM candidates")  # fmt: skip
    got_checks = rows(audit, "SELECT route_id, rank, entry_id, eligible, reasons FROM checks")
    assert Counter(got_candidates) == candidates and sum(candidates.values()) > 0
    assert Counter((*r[:4], tuple(r[4])) for r in got_checks) == checks
    assert any(r[4] for r in got_checks) and any(not r[4] for r in got_checks)  # eligible and rejected checks


def test_route_audit_view(audit: Path, contents: list[TraceContents]) -> None:
    expected: dict[tuple[str, str, str], list[int]] = {}
    for c in contents:
        for r in c.routes:
            cell = expected.setdefault((r.method, c.header.profile, r.state), [0, 0, 0, 0])
            cell[0] += 1
            if r.state != "authorized":
                cell[1] += r.resolved_prompt_sha256 == r.base_prompt_sha256
            else:
                cell[2 if r.signature_preserved else 3] += 1
    got = rows(audit, "SELECT method, profile, state, routes, exact_base_restorations, authorized_signature_kept,"
                      " authorized_signature_changed, base_mismatches FROM route_audit")  # fmt: skip
    assert {(m, p, s): [n, e, k, x] for m, p, s, n, e, k, x, _ in got} == expected
    assert all(mismatch == 0 for *_, mismatch in got)
    # paper authorizes capsules that change the task (W1); strict never does.
    assert any(p == "paper" and x > 0 for _, p, _, _, _, _, x, _ in got)
    assert all(x == 0 for _, p, _, _, _, _, x, _ in got if p == "strict")


def test_episodes_and_steps(audit: Path, contents: list[TraceContents]) -> None:
    episodes = Counter((c.header.run_id, e.episode_id, e.route_id, e.suite, e.axis, e.cell, e.seed,
                        e.initial_state_sha256, e.steps, e.success) for c in contents for e in c.episodes)  # fmt: skip
    steps = Counter((c.header.run_id, s.episode_id, s.t, s.route_id, s.prompt_sha256, s.generator, tuple(s.action))
                    for c in contents for s in c.steps)  # fmt: skip
    got_episodes = rows(audit, "SELECT run_id, episode_id, route_id, suite, axis, cell, seed, initial_state_sha256,"
                               " steps, success FROM episodes")  # fmt: skip
    got_steps = rows(audit, "SELECT run_id, episode_id, t, route_id, prompt_sha256, generator, action FROM steps")
    assert Counter(got_episodes) == episodes and len(got_episodes) == 4 + 2 * (len(CELLS) * STATES_PER_CELL + 1) + 3
    assert Counter((*r[:6], tuple(r[6])) for r in got_steps) == steps


def arm_episodes(contents: list[TraceContents]) -> Iterator[tuple[str, str, Episode]]:
    for c in contents:
        for e in c.episodes:
            yield c.header.method, c.header.profile, e


def test_sr_by_cell(audit: Path, contents: list[TraceContents]) -> None:
    expected: dict[tuple[Any, ...], list[int]] = {}
    for method, profile, e in arm_episodes(contents):
        cell = expected.setdefault((method, profile, e.suite, e.axis, e.cell), [0, 0, 0])
        cell[0] += 1
        cell[1] += e.success is not None
        cell[2] += e.success is True
    got = rows(audit, "SELECT method, profile, suite, axis, cell, episodes, judged, successes, success_rate"
                      " FROM sr_by_cell")  # fmt: skip
    assert {tuple(r[:5]): list(r[5:8]) for r in got} == expected
    for *_, judged, successes, rate in got:
        assert rate == (successes / judged if judged else None)
    assert ("base", "strict", "libero_spatial", "language", "libero_spatial/language", 3, 3, 2, 2 / 3) in got


def test_paired_outcomes(audit: Path, contents: list[TraceContents]) -> None:
    by_state: dict[tuple[Any, ...], list[tuple[str, str, Episode]]] = {}
    for method, profile, e in arm_episodes(contents):
        if e.initial_state_sha256 is not None:
            key = (e.initial_state_sha256, e.suite, e.task, e.axis, e.cell)
            by_state.setdefault(key, []).append((method, profile, e))
    expected: Counter[tuple[Any, ...]] = Counter()
    for (state, suite, _, axis, _), arms in by_state.items():
        for ma, pa, a in arms:
            for mb, pb, b in arms:
                if (ma, pa) < (mb, pb):
                    expected[(ma, mb, a.success, b.success, suite, axis, state)] += 1
    got = rows(audit, "SELECT method_a, method_b, success_a, success_b, suite, axis, initial_state_sha256"
                      " FROM paired_outcomes")  # fmt: skip
    assert Counter(got) == expected
    # Every shared state is paired once (the unpaired and state-less episodes are not).
    assert len(got) == len(CELLS) * STATES_PER_CELL
    assert {(a, b) for a, b, *_ in got} == {("base", "town")}
    assert Counter((sa, sb) for _, _, sa, sb, *_ in got) == Counter({(True, True): 3, (False, None): 3,
                                                                     (True, False): 3})  # fmt: skip


def test_describe_lists_tables_then_views(audit: Path) -> None:
    layout = db.describe(audit)
    assert [name for name, _ in layout] == [t.name for t in db.TABLES] + list(db.VIEWS)
    columns = dict(layout)
    assert columns["routes"] == list(db.ROUTES.columns)
    assert ("task_issues", "VARCHAR[]") in columns["routes"] and ("action", "DOUBLE[]") in columns["steps"]
    assert [c for c, _ in columns["paired_outcomes"]][:4] == ["method_a", "profile_a", "method_b", "profile_b"]


# ---------------------------------------------------------------------------------------------
# Building: incremental, atomic, parallel
# ---------------------------------------------------------------------------------------------


def test_a_second_build_loads_nothing(traces: Traces, tmp_path: Path) -> None:
    out = tmp_path / "a.duckdb"
    first = db.build([traces.strict, traces.paper], out, progress=False)
    before = table_rows(out)
    again = db.build([traces.strict, traces.paper], out, progress=False)
    assert len(first.loaded) == 2 and again.loaded == () and again.routes == 0
    assert [(s.path, s.loaded_as) for s in again.skipped] == [(str(p), str(p.resolve()))
                                                              for p in (traces.strict, traces.paper)]  # fmt: skip
    assert table_rows(out) == before
    # A copy (same bytes, other name) is the same file; a new file is loaded alone.
    shutil.copy(traces.strict, tmp_path / "copy.mcap")
    third = db.build([tmp_path / "copy.mcap", traces.task_prior], out, progress=False)
    assert [Path(f.path) for f in third.loaded] == [traces.task_prior]
    assert [s.sha256 for s in third.skipped] == [sha256_file(traces.strict)]
    assert rows(out, "SELECT count(*) FROM runs")[0][0] == 3


@pytest.mark.parametrize("jobs", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_a_broken_file_rolls_back_and_stops_the_build(traces: Traces, tmp_path: Path, jobs: int) -> None:
    out = tmp_path / "a.duckdb"
    db.build([traces.task_prior], out, progress=False)
    cut = truncate(traces.paper, tmp_path / "cut.mcap").path
    assert 0 < len(list(_readable_routes(cut))) < 60
    with pytest.raises(db.LoadError) as caught:
        db.build([traces.strict, cut, traces.episode], out, progress=False, jobs=jobs, batch_rows=10)
    err = caught.value
    assert isinstance(err, DataError) and str(err).startswith(f"{cut}: byte ") and "\n" not in str(err)
    assert [Path(f.path) for f in err.committed] == [traces.strict]
    files = {Path(p) for (p,) in rows(out, "SELECT path FROM runs")}
    assert files == {traces.task_prior.resolve(), traces.strict.resolve()}
    # No partial rows: every row belongs to one of the two committed files.
    kept = {sha256_file(traces.task_prior), sha256_file(traces.strict)}
    for table in db.TABLES:
        shas = {s for (s,) in rows(out, f"SELECT DISTINCT file_sha256 FROM {table.name}")}
        assert shas <= kept, table.name
    assert rows(out, "SELECT count(*) FROM routes")[0][0] == 10 + 60


def _readable_routes(path: Path) -> Iterator[object]:
    from schema.errors import TraceError
    from schema.io import iter_trace

    try:
        yield from (r for r in iter_trace(path) if r.kind == "route")
    except TraceError:
        return


def test_a_value_the_database_cannot_hold(town: Callable[..., TownInterface], traces: Traces, tmp_path: Path) -> None:
    # The record models bound every integer by its column (schema 1.5): such a seed is no valid record, and a file
    # that carries one is malformed, refused before the database sees it.
    with pytest.raises(ValidationError, match="seed"):
        Episode(episode_id="e", route_id="r", backend="test", seed=2**70, steps=0)
    interface = town(run_id="bigseed")
    path = tmp_path / "bigseed.mcap"
    with TraceWriter(path, interface.header, compact=False) as writer:
        route = writer.write(interface.resolve("put the black bowl on the plate").route)
        writer.write(Episode(episode_id="e", route_id=route.route_id, backend="test", seed=2**63 - 1, steps=0))
    out = tmp_path / "a.duckdb"
    db.build([traces.task_prior, path], out, progress=False)
    assert rows(out, "SELECT max(seed) FROM episodes")[0][0] == 2**63 - 1
    assert rows(out, "SELECT count(*) FROM routes")[0][0] == 11


@pytest.mark.slow
def test_parallel_and_fallback_builds_hold_the_same_rows(sources: list[Path], audit: Path, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    def dump(database: Path) -> dict[str, list[str]]:
        found = {}
        for t in db.TABLES:
            columns = ", ".join(c for c, _ in t.columns if c not in ("path", "loaded_unix_ns", "load_seconds"))
            found[t.name] = sorted(map(repr, rows(database, f"SELECT {columns} FROM {t.name}")))
        return found

    parallel = tmp_path / "parallel.duckdb"
    db.build(sources, parallel, progress=False, jobs=2)
    expected = dump(audit)
    assert dump(parallel) == expected
    # duckdb without the appender API: numpy column scans, typed from every value.
    monkeypatch.setattr(db_messages, "_HAS_APPENDER", False)
    fallback = tmp_path / "fallback.duckdb"
    db.build(sources, fallback, progress=False, batch_rows=5000)
    assert dump(fallback) == expected


def test_query_loads_traces_in_memory(traces: Traces) -> None:
    columns, got = db.query([traces.task_prior, traces.episode], "SELECT state, count(*) n FROM routes GROUP BY 1")
    assert columns == ["state", "n"]
    expected = Counter(r.state for p in (traces.task_prior, traces.episode) for r in read_trace(p).routes)
    assert dict(got) == expected


def test_a_database_of_another_layout_is_refused(traces: Traces, tmp_path: Path) -> None:
    out = tmp_path / "old.duckdb"
    con = duckdb.connect(str(out))
    con.execute("CREATE TABLE routes (route_id VARCHAR)")
    con.close()
    with pytest.raises(db.AuditDatabaseError, match="table routes has columns route_id VARCHAR, expected"):
        db.build([traces.task_prior], out, progress=False)


# ---------------------------------------------------------------------------------------------
# Export and the command line
# ---------------------------------------------------------------------------------------------


def test_export_parquet_reads_back(audit: Path, tmp_path: Path) -> None:
    written = db.export_parquet(audit, tmp_path / "pq")
    assert [p.name for p in written] == [f"{t.name}.parquet" for t in db.TABLES]
    counts = table_rows(audit)
    con = duckdb.connect()
    for path in written:
        assert con.execute(f"SELECT count(*) FROM read_parquet('{path}')").fetchone() == (counts[path.stem],)
    assert con.execute(f"SELECT typeof(task_issues) FROM read_parquet('{tmp_path / 'pq' / 'routes.parquet'}')"
                       " LIMIT 1").fetchone() == ("VARCHAR[]",)  # fmt: skip


def test_db_build_and_export_commands(traces: Traces, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli.duckdb"
    assert db_cli.db_main(["build", str(traces.strict), str(traces.episode), "--out", str(out), "--quiet"]) == 0
    assert "2 file(s) loaded, 0 skipped; 64 routes" in capsys.readouterr().out
    assert db_cli.main(["db", "build", str(traces.strict), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"skipped {traces.strict}: already loaded" in printed and "0 file(s) loaded, 1 skipped" in printed
    assert db_cli.db_main(["export", str(out), "--parquet", str(tmp_path / "pq")]) == 0
    assert capsys.readouterr().out.split() == [str(tmp_path / "pq" / f"{t.name}.parquet") for t in db.TABLES]


def test_sql_formats(audit: Path, capsys: pytest.CaptureFixture[str]) -> None:
    query = "SELECT method, profile, state, routes FROM route_audit WHERE profile = 'strict' AND method = 'town'"
    expected = rows(audit, query)
    assert db_cli.sql_main([str(audit), query]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].split() == ["method", "profile", "state", "routes"] and set(table[1]) == {"-", " "}
    assert [line.split() for line in table[2:-1]] == [[m, p, s, str(n)] for m, p, s, n in expected]
    assert table[-1] == f"({len(expected)} rows)"
    assert db_cli.sql_main([str(audit), query, "--format", "csv"]) == 0
    assert capsys.readouterr().out.splitlines() == ["method,profile,state,routes",
                                                    *(f"{m},{p},{s},{n}" for m, p, s, n in expected)]  # fmt: skip
    assert db_cli.sql_main([str(audit), query, "--format", "json"]) == 0
    assert json.loads(capsys.readouterr().out) == [dict(zip(["method", "profile", "state", "routes"], r, strict=True))
                                                   for r in expected]  # fmt: skip
    # Lists, NULLs and floats.
    assert db_cli.sql_main([str(audit), "SELECT ['a', 'b'] l, NULL n, 0.5 f", "--format", "json"]) == 0
    assert json.loads(capsys.readouterr().out) == [{"l": ["a", "b"], "n": None, "f": 0.5}]
    assert db_cli.sql_main([str(audit), "SELECT ['a'] l, NULL n, 1/3 f", "--format", "csv"]) == 0
    assert capsys.readouterr().out.splitlines()[1] == '"[""a""]",,0.3333333333333333'


def test_sql_on_trace_folders(traces: Traces, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "t"
    (folder / "sub").mkdir(parents=True)
    shutil.copy(traces.strict, folder / "strict.mcap")
    shutil.copy(traces.episode, folder / "sub" / "episodes.mcap")
    assert db_cli.sql_main([str(folder), "SELECT count(*) FROM routes", "--format", "csv"]) == 0
    assert capsys.readouterr().out.splitlines() == ["count_star()", "64"]


def test_sql_without_a_query_describes(traces: Traces, capsys: pytest.CaptureFixture[str]) -> None:
    assert db_cli.sql_main([str(traces.episode)]) == 0
    text = capsys.readouterr().out
    blocks = {block.splitlines()[0]: block.splitlines()[1:] for block in text.split("\n\n")}
    c = read_trace(traces.episode)
    # runs, routes, candidates, checks, episodes, steps, verify_findings (none: the trace is honest), loaded_files
    counts = (1, len(c.routes), sum(len(r.candidates) for r in c.routes), sum(len(r.checks) for r in c.routes),
              len(c.episodes), len(c.steps), 0, 1)  # fmt: skip
    assert list(blocks) == [*(f"table {t.name} ({n:,} rows)" for t, n in zip(db.TABLES, counts, strict=True)),
                            *(f"view {v}" for v in db.VIEWS)]  # fmt: skip
    assert [line.split() for line in blocks["table steps (10 rows)"]] == [[c, k] for c, k in db.STEPS.columns]
    assert db_cli.sql_main([str(traces.episode), "--format", "json"]) == 0
    described = json.loads(capsys.readouterr().out)
    assert [d["name"] for d in described] == [t.name for t in db.TABLES] + list(db.VIEWS)


@pytest.mark.parametrize(("argv", "code", "message"), [
    (["{audit}", "SELECT * FROM nope"], 3, "town sql: usage error: Catalog Error: Table with name nope does not exist"),
    (["{audit}", "SELEC 1"], 3, "town sql: usage error: Parser Error: syntax error at or near \"SELEC\""),
    (["{audit}", "SELECT 'x'::INTEGER"], 3, "town sql: usage error: Conversion Error: Could not convert string 'x'"),
    (["{cut}", "SELECT 1"], 2, "town sql: error: {cut}: byte "),
    (["{missing}"], 3, "town sql: usage error: {missing}: no such file or folder"),
    (["{audit}", "{strict}", "SELECT 1"], 3, "town sql: usage error: give one .duckdb database"),
    (["{audit}", "SELECT 1", "--jobs", "0"], 3, "town sql: usage error: --jobs must be at least 1"),
], ids=["unknown-table", "syntax", "cast", "malformed-trace", "missing-path", "db-and-traces", "jobs"])  # fmt: skip
def test_sql_exit_codes(argv: list[str], code: int, message: str, audit: Path, traces: Traces, tmp_path: Path,
                        capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    names = {"audit": audit, "strict": traces.strict, "missing": tmp_path / "missing.mcap",
             "cut": truncate(traces.paper, tmp_path / "cut.mcap").path}  # fmt: skip
    assert db_cli.sql_main([a.format(**names) for a in argv]) == code
    err = capsys.readouterr().err
    assert err.startswith(message.format(**names)) and err.count("\n") == 1


def test_db_exit_codes(traces: Traces, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cut = truncate(traces.paper, tmp_path / "cut.mcap").path
    out = tmp_path / "a.duckdb"
    assert db_cli.db_main(["build", str(traces.strict), str(cut), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"town db: error: {cut}: byte ") and err.endswith("nothing of this file was loaded\n")
    assert rows(out, "SELECT count(*) FROM runs") == [(1,)]
    assert db_cli.db_main(["build", str(tmp_path / "nowhere"), "--out", str(out)]) == 3
    assert db_cli.db_main(["build", str(traces.strict), "--out", str(out), "--jobs", "0"]) == 3
    assert db_cli.db_main(["export", str(traces.strict), "--parquet", str(tmp_path / "pq")]) == 2
    assert "not a DuckDB database" in capsys.readouterr().err
    with pytest.raises(SystemExit) as usage:
        db_cli.db_main(["frobnicate"])
    assert usage.value.code == 3
    assert db_cli.main(["nothing"]) == 3
