"""Loading one trace file into the audit database, in one transaction (`verifier.db` drives it).

`load_file` verifies the file (`verifier.scan.check_file`) and, in the same pass, loads it from
its message bytes (`verifier.db_messages`: scratch JSON-lines files read by DuckDB's `read_json`),
committed only if the verifier passes the file. Any other file, or one the message path cannot
load as its validated records would load, is loaded from its validated records through DuckDB's
appender, with the report already made. See `verifier.db` for the guarantees.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import duckdb

from schema.io import iter_trace
from schema.records import Episode, Route, RunHeader, Step
from verifier.db_messages import INSERT_ERRORS, VERBATIM_ERRORS, MessageLoad, episode_row, insert_rows
from verifier.db_repeats import checked_counts
from verifier.db_schema import _BODY_TABLES, RUNS, VERIFY_FINDINGS
from verifier.db_types import Counts, LoadError, RejectedTraceError, Row, one_line
from verifier.db_verify import finding_rows, malformed_refusal, refusal, verdict
from verifier.results import EXIT_OK, FileReport
from verifier.route_ids import RouteIds
from verifier.scan import check_file

# ---------------------------------------------------------------------------------------------
# Record -> rows
# ---------------------------------------------------------------------------------------------


def _run_row(header: RunHeader, sha: str, path: str, counts: tuple[int, int, int],
             checked: tuple[bool, int, int]) -> Row:  # fmt: skip
    c, enc, mem, adm, pol = header.coefficients, header.encoder, header.memory, header.admission, header.policy
    return (
        sha, path, header.run_id, header.shard, header.schema_version, header.software_version, header.method,
        header.profile, header.renderer, header.top_k, header.max_checks,
        c.alpha_clip, c.alpha_obj, c.alpha_tgt, c.alpha_ctx, c.lambda_obj, c.lambda_tgt, c.eta,
        enc.encoder_id if enc else None, enc.weights_sha256 if enc else None, enc.dim if enc else None,
        mem.sha256 if mem else None, mem.entries if mem else None, mem.source if mem else None,
        adm.gate, adm.manifest_name, adm.manifest_sha256, pol.policy_id if pol else None,
        pol.parameter_sha256 if pol else None, header.mujoco_version, header.created_unix_ns, *counts, *checked,
    )  # fmt: skip


class _Batch:
    """Rows of the body tables gathered for one bulk insert."""

    def __init__(self, sha: str, run_id: str) -> None:
        self.sha, self.run_id = sha, run_id
        self.rows: dict[str, list[Row]] = {t.name: [] for t in _BODY_TABLES}
        self.size = 0

    def add_route(self, r: Route) -> None:
        key = (self.sha, self.run_id, r.route_id, r.seq)
        cap, ts, rs, b, tm = r.capsule, r.task_signature, r.resolved_signature, r.budget, r.timings
        self.rows["routes"].append((
            *key, r.input_id, r.label, r.method, r.instruction, r.base_prompt, r.base_prompt_sha256,
            r.resolved_instruction, r.resolved_instruction_sha256, r.resolved_prompt, r.resolved_prompt_sha256,
            r.state, r.admitted, r.authorized_rank, r.authorized_entry_id, r.appended_text,
            cap.text if cap else None, cap.fields_from if cap else None, ts.obj, ts.rel, ts.tgt, r.task.template,
            list(r.task.issues), rs.obj, rs.rel, rs.tgt, r.signature_preserved, len(r.candidates),
            b.retrievals, b.scores, b.checks, b.renders, b.resolutions,
            tm.parse_ns, tm.encode_ns, tm.retrieve_ns, tm.score_ns, tm.check_ns, tm.render_ns,
        ))  # fmt: skip
        # order_rank: 1-based position in the inspection order (None: the order does not name it).
        position = {entry_id: i for i, entry_id in enumerate(r.order, start=1)}
        candidates = self.rows["candidates"]
        for c in r.candidates:
            h = c.context
            candidates.append((
                *key, c.clip_rank, position.get(c.entry_id), c.entry_id, c.similarity, h.object, h.relation,
                h.target, c.y_obj, c.y_tgt, c.m_obj, c.m_tgt, c.m_ctx, c.r_obj, c.r_tgt, c.score,
            ))  # fmt: skip
        checks = self.rows["checks"]
        for k in r.checks:
            checks.append((*key, k.rank, k.entry_id, k.eligible, list(k.reasons)))
        self.size += 1 + len(r.candidates) + len(r.checks)

    def add_step(self, s: Step) -> None:
        self.rows["steps"].append((
            self.sha, self.run_id, s.episode_id, s.t, s.seq, s.route_id, s.prompt_sha256, s.state_sha256,
            s.generator, s.generator_sha256, list(s.action), list(s.proprio),
            None if s.action_shape is None else list(s.action_shape),
        ))  # fmt: skip
        self.size += 1

    def add_episode(self, e: Episode) -> None:
        self.rows["episodes"].append(episode_row(self.sha, self.run_id, e))
        self.size += 1

    def flush(self, con: duckdb.DuckDBPyConnection) -> None:
        for table in _BODY_TABLES:
            rows = self.rows[table.name]
            if rows:
                insert_rows(con, table, rows)
                rows.clear()
        self.size = 0


def _load_records(con: duckdb.DuckDBPyConnection, path: Path, sha: str, batch_rows: int, report: FileReport,
                  allow_invalid: bool, on_routes: Callable[[int], object] | None = None) -> Counts:  # fmt: skip
    """Insert every record of one trace, read and validated by `iter_trace`, inside the caller's open
    transaction on `con`, with the verifier's `report` on it (`runs.verified`, `verify_findings`).

    Raises the `TraceError` of `iter_trace` at the first damage, and `LoadError` when the database
    refuses a value; the caller rolls back. A route or episode id logged a second time is not
    loaded again (the verifier's S1 or I2 names it; the loader adds a finding), so that it cannot
    count twice.
    """
    started = time.perf_counter()
    header: RunHeader | None = None
    batch: _Batch | None = None
    routes = steps = episodes = rows = records = pending = 0
    # Ids loaded so far (route ids in near-constant memory) and the repeats left out.
    route_ids, episode_ids = RouteIds(), set()
    dropped: list[tuple[str, str | None, str]] = []
    # Positions (as iter_trace counts records) of the first and last record in the batch.
    first = last = 0

    def flush() -> None:
        nonlocal rows, pending, first
        assert batch is not None
        rows += batch.size
        try:
            batch.flush(con)
        except INSERT_ERRORS as err:
            problem = f"rejected by the database: {one_line(err)}"
            raise LoadError(str(path), f"records {first} to {last}", problem) from err
        if on_routes is not None:
            on_routes(pending)
        pending, first = 0, 0

    for record in iter_trace(path):
        records += 1
        if isinstance(record, RunHeader):
            header, batch = record, _Batch(sha, record.run_id)
            continue
        if not isinstance(record, Route | Step | Episode):
            continue  # the TraceEnd: its counts are the verifier's to check
        assert batch is not None  # iter_trace yields the header first
        last = records - 1
        first = first or last
        if isinstance(record, Route):
            if route_ids.add(record.route_id):
                dropped.append(("S1", record.route_id, f"record {last} repeats route {record.route_id}; not loaded"))
                continue
            batch.add_route(record)
            routes += 1
            pending += 1
        elif isinstance(record, Step):
            batch.add_step(record)
            steps += 1
        else:
            if record.episode_id in episode_ids:
                repeat = f"record {last} repeats episode {record.episode_id}; not loaded"
                dropped.append(("I2", record.route_id, repeat))
                continue
            episode_ids.add(record.episode_id)
            batch.add_episode(record)
            episodes += 1
        if batch.size >= batch_rows:
            flush()
    assert header is not None and batch is not None  # iter_trace raises on a trace without them
    flush()
    refused = None if allow_invalid else malformed_refusal(report)
    if refused is not None:
        raise RejectedTraceError(str(path), *refused)
    return _finish(con, path, sha, header, report, Counts(routes, steps, episodes, rows, records, 0.0), dropped,
                   started)  # fmt: skip


def _finish(con: duckdb.DuckDBPyConnection, path: Path, sha: str, header: RunHeader, report: FileReport,
            body: Counts, dropped: list[tuple[str, str | None, str]], started: float) -> Counts:  # fmt: skip
    """Add the file's `runs`, `loaded_files` and `verify_findings` rows to its loaded `body`."""
    checked = verdict(report)
    findings = finding_rows(sha, report, dropped)
    resolved = str(path.resolve())
    seconds = time.perf_counter() - started
    try:
        con.execute(f"INSERT INTO runs VALUES ({', '.join('?' * len(RUNS.columns))})",
                    _run_row(header, sha, resolved, (body.routes, body.steps, body.episodes), checked))  # fmt: skip
        con.execute("INSERT INTO loaded_files VALUES (?, ?, ?, ?, ?, ?)",
                    (sha, resolved, path.stat().st_size, body.records, time.time_ns(), seconds))  # fmt: skip
        if findings:
            insert_rows(con, VERIFY_FINDINGS, findings)
    except INSERT_ERRORS as err:
        raise LoadError(str(path), "record 0 (run header)", f"rejected by the database: {one_line(err)}") from err
    verified, violations, _ = checked
    return Counts(body.routes, body.steps, body.episodes, body.rows + 2 + len(findings), body.records, seconds,
                   verified, violations, len(dropped))  # fmt: skip


def _rollback(con: duckdb.DuckDBPyConnection) -> None:
    with contextlib.suppress(duckdb.TransactionException):  # a failed COMMIT has ended it already
        con.rollback()


# ---------------------------------------------------------------------------------------------
# One file: verified, and loaded in the same pass
# ---------------------------------------------------------------------------------------------

# Whether verified files are loaded from their message bytes (False: every file from validated
# records, the way bench/db_load.py measures the path before it).
FROM_MESSAGES = True
# DuckDB settings while one process loads, restored afterwards: one thread (the load is one
# read_json of a batch after another; bench/db_load.py measured a second thread costing CPU and
# wall time on 2 cores, quiet or shared; `--jobs` loads files in parallel instead), a checkpoint
# every 64 MiB of write-ahead log rather than 16 (fewer, fuller row groups: less CPU, a smaller
# file), and no progress bar of DuckDB's own on stderr. Empty: DuckDB's defaults, as before.
LOAD_SETTINGS: dict[str, str] = {"threads": "1", "checkpoint_threshold": "64MiB", "enable_progress_bar": "false"}


def _load_messages(con: duckdb.DuckDBPyConnection, path: Path, sha: str, batch_rows: int, scratch: str,
                   on_routes: Callable[[int], object]) -> tuple[FileReport, Counts | None]:  # fmt: skip
    """Verify one trace and, in the same pass, insert it from its message bytes inside the caller's
    open transaction on `con` (`verifier.db_messages`): the verifier's report, and the counts of the
    load when the report passes the file (None otherwise: the caller rolls back).

    Raises one of `VERBATIM_ERRORS` for a verified file it cannot load as the validated records
    would; the caller rolls back and loads the file with `_load_records`, the report made.
    """
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="town-db-load-", dir=scratch) as folder:
        load = MessageLoad(con, sha, folder, batch_rows, on_routes)
        report = check_file(path, sink=load)
        if report.exit_code != EXIT_OK:
            return report, None
        try:
            header = load.finish()
        except VERBATIM_ERRORS as err:
            raise _GiveBack(report) from err
    c = load.counts
    body = Counts(c["routes"], c["steps"], c["episodes"], c["rows"], c["records"], 0.0)
    return report, _finish(con, path, sha, header, report, body, [], started)


class _GiveBack(Exception):
    """The message path gives a verified file back to the records path, with the verifier's report."""

    def __init__(self, report: FileReport) -> None:
        super().__init__(report.path)
        self.report = report


def load_file(con: duckdb.DuckDBPyConnection, path: Path, sha: str, batch_rows: int, allow_invalid: bool,
              scratch: str | None, on_routes: Callable[[int], object] | None = None) -> Counts:  # fmt: skip
    """Verify one trace (`verifier.scan.check_file`) and load it in one transaction of its own on `con`.

    A file with a violation raises `RejectedTraceError` unless `allow_invalid`. A verified file is
    loaded from its message bytes in the verifier's own pass; should that fail, or for any other
    file, from its validated records (`_load_records`, whose errors this raises). Nothing of the
    file stays in the database when this raises.
    """
    report: FileReport | None = None
    if FROM_MESSAGES:
        shown = 0

        def progress(n: int) -> None:
            nonlocal shown
            shown += n
            if on_routes is not None:
                on_routes(n)

        con.begin()
        try:
            report, counts = _load_messages(con, path, sha, batch_rows, scratch or tempfile.gettempdir(), progress)
            if counts is not None:
                counts = checked_counts(con, str(path), sha, counts, allow_invalid)  # one identity, loaded once
                con.commit()
                return counts
            _rollback(con)  # not verified: whatever went in during the pass goes
        except _GiveBack as err:
            _rollback(con)
            report = err.report
        except VERBATIM_ERRORS:  # before the report was made (a scratch folder it cannot write)
            _rollback(con)
        except BaseException:
            _rollback(con)
            raise
        if on_routes is not None and shown:
            on_routes(-shown)
    if report is None:
        report = check_file(path)
    refused = None if allow_invalid else refusal(report)
    if refused is not None:
        raise RejectedTraceError(str(path), *refused)
    con.begin()
    try:
        counts = _load_records(con, path, sha, batch_rows, report, allow_invalid, on_routes)
        counts = checked_counts(con, str(path), sha, counts, allow_invalid)  # one identity, loaded once
        con.commit()
    except BaseException:
        _rollback(con)
        raise
    return counts
