"""The DuckDB audit database: trace files loaded into typed tables, with views that answer the audit.

    result = build(["traces/"], Path("audit.duckdb"))       # incremental: known files are skipped
    columns, rows = query(Path("audit.duckdb"), "SELECT * FROM route_audit")

Tables (`TABLES`, laid out in `verifier.db_schema`): `runs` (one row per trace file, keyed by
the SHA-256 of its bytes, with its verification verdict), `routes` (keyed by file_sha256 and
route_id, enforced), `candidates`, `checks` (keyed by the route key file_sha256, run_id, route_id,
seq), `episodes` and `steps` (keyed by file_sha256, run_id, episode_id), `verify_findings`, and
`loaded_files` (when and how fast each file was loaded). Views (`VIEWS`): `route_audit`,
`sr_by_cell`, `paired_outcomes`, `unverified_traces`.

Before a file is loaded, `verifier.scan.check_file` checks it (`verifier.db_verify`): a file with a
violation is refused with `RejectedTraceError` unless `allow_invalid`, which loads it flagged
(`runs.verified = false`, its findings in `verify_findings`). A route or episode id repeated in a
file is loaded once. Verifying is its own streaming pass and costs more than the load (1.7 times
its CPU in bench/db_load.py): `town db build` is bound by the verifier.

A file the verifier passes (every message validated against its model, no violation) is loaded
from its message bytes: `schema.container.Container` walks it, its route and step messages go, one
JSON object a line, to a scratch file, and DuckDB's `read_json` reads each batch (up to
`BATCH_BYTES` of JSON, or `batch_rows` messages) with explicit column types
(`verifier.db_schema.ROUTE_JSON`); `unnest` gives candidates and checks. No record is built in
Python but the header's and the episodes'. Anything that path cannot load as the validated records
would (a value DuckDB refuses, a repeated JSON key, a message that no longer reads) rolls the file
back and loads it again from its validated records. Files the verifier does not pass (loaded
with `allow_invalid`, or malformed) are always loaded from validated records: `schema.io.iter_trace`
streams them (its reader names the damage), rows are gathered in batches of about `BATCH_ROWS` and
go through DuckDB's appender. bench/db_load.py compares the two paths.

A file is loaded in one transaction: a file that breaks mid-stream leaves no row behind, and `build`
stops with a `LoadError` naming it, with every earlier file committed. With `jobs > 1`, worker
processes load files into private staging databases in parallel, and the main process copies each
staged file in one transaction, in the order the files were given.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any, TypeAlias

import duckdb
import numpy as np
from pydantic import ValidationError
from tqdm import tqdm

from schema.constants import TOPIC_END, TOPIC_EPISODE, TOPIC_ROUTE, TOPIC_RUN, TOPIC_STEP
from schema.container import DEFAULT_LIMITS, Container, ContainerMessage
from schema.errors import DataError, TraceError, UsageError
from schema.hashing import sha256_file
from schema.io import iter_trace
from schema.outputs import OutputError, OutputExistsError, StagedFile, StagedFolder, check_file_output, locked
from schema.records import Episode, Route, RunHeader, Step

# The layout is part of this module's API (db.TABLES, db.VIEWS, db.ROUTES, ...).
from verifier.db_schema import (  # noqa: F401
    _BODY_TABLES,
    CANDIDATES,
    CHECKS,
    EPISODES,
    LOADED_FILES,
    MESSAGE_COLUMNS,
    ROUTE_JSON,
    ROUTES,
    RUNS,
    STEP_JSON,
    STEPS,
    TABLES,
    VERIFY_FINDINGS,
    VIEWS,
    Table,
)
from verifier.db_verify import finding_rows, malformed_refusal, refusal, verdict
from verifier.results import EXIT_OK, FileReport
from verifier.route_ids import RouteIds
from verifier.scan import check_file

StrPath: TypeAlias = str | os.PathLike[str]
Source: TypeAlias = StrPath | Sequence[StrPath]
Row: TypeAlias = tuple[Any, ...]

# Rows (all tables together) gathered before one bulk insert: large enough that the per-insert
# cost vanishes, small enough that a batch stays a few tens of MB.
BATCH_ROWS = 50_000
# JSON bytes of the route (or step) messages of a verified file read by one read_json (a route is
# about 4 kB): large enough that the per-batch cost vanishes, small enough to stay a few tens of MB.
BATCH_BYTES = 32 << 20
# DuckDB files start with an 8-byte checksum, then this magic.
_DUCKDB_MAGIC = b"DUCK"
# The catalog alias a staged file is attached under while it is copied.
_STAGE = "town_staged"

# ---------------------------------------------------------------------------------------------
# Errors and results
# ---------------------------------------------------------------------------------------------


class AuditDatabaseError(DataError):
    """A database file that cannot be opened as a `town` audit database."""

    def __init__(self, path: str, problem: str) -> None:
        self.path, self.problem = path, problem
        super().__init__(f"{path}: {problem}")


class LoadError(DataError):
    """A trace file that could not be loaded; nothing of it was kept, earlier files stay committed."""

    def __init__(self, path: str, where: str, problem: str, committed: tuple[LoadedFile, ...] = ()) -> None:
        self.path, self.where, self.problem, self.committed = path, where, problem, committed
        super().__init__(f"{path}: {where}: {problem}; nothing of this file was loaded")


class RejectedTraceError(LoadError):
    """A trace `town verify` rejects, refused by the database unless invalid traces are allowed."""


class SqlError(UsageError):
    """A query DuckDB refused (syntax, unknown table or column, a failed cast)."""


@dataclass(frozen=True)
class LoadedFile:
    """One trace file loaded by `build`."""

    path: str
    sha256: str
    routes: int
    steps: int
    episodes: int
    # Rows added to every table together (runs and loaded_files included).
    rows: int
    seconds: float
    # Whether `town verify` found no violation in the file (False only with allow_invalid).
    verified: bool = True
    # Violations found, and repeated route or episode records the loader dropped.
    violations: int = 0
    dropped: int = 0


@dataclass(frozen=True)
class SkippedFile:
    """A trace file `build` did not load because its content is already in the database."""

    path: str
    sha256: str
    # Path under which the same bytes were loaded (earlier, or earlier in this build).
    loaded_as: str


@dataclass(frozen=True)
class BuildResult:
    """What one `build` did."""

    database: str
    loaded: tuple[LoadedFile, ...]
    skipped: tuple[SkippedFile, ...]
    seconds: float

    @property
    def routes(self) -> int:
        """Routes loaded by this build."""
        return sum(f.routes for f in self.loaded)

    @property
    def rows(self) -> int:
        """Rows added by this build, all tables together."""
        return sum(f.rows for f in self.loaded)

    @property
    def unverified(self) -> tuple[LoadedFile, ...]:
        """Files this build loaded although the verifier rejects them (allow_invalid)."""
        return tuple(f for f in self.loaded if not f.verified)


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
        ))  # fmt: skip
        self.size += 1

    def add_episode(self, e: Episode) -> None:
        self.rows["episodes"].append((
            self.sha, self.run_id, e.episode_id, e.seq, e.route_id, e.backend, e.suite, e.task, e.axis, e.cell,
            e.seed, e.initial_state_sha256, e.steps, e.success, e.model_sha256,
            json.dumps(e.backend_config, sort_keys=True), json.dumps(e.perturbation, sort_keys=True),
        ))  # fmt: skip
        self.size += 1

    def flush(self, con: duckdb.DuckDBPyConnection) -> None:
        for table in _BODY_TABLES:
            rows = self.rows[table.name]
            if rows:
                _insert(con, table, rows)
                rows.clear()
        self.size = 0


# DuckDB's appender converts each value to its column's type as it buffers it; measured faster
# here than a numpy column scan typed from every value (the scan is the fallback for duckdb < 2).
_HAS_APPENDER = hasattr(duckdb.DuckDBPyConnection, "appender")


def _insert(con: duckdb.DuckDBPyConnection, table: Table, rows: list[Row]) -> None:
    """One bulk insert of `rows` into `table`, each value cast to its column's type."""
    if _HAS_APPENDER:
        with con.appender(table.name) as appender:
            appender.append_rows(rows)
        return
    n = len(rows)
    # fromiter keeps each list value (task_issues, reasons, action) as one element, where np.array
    # would turn equal-length lists into a second dimension.
    columns = {
        name: np.fromiter(values, dtype=object, count=n)
        for (name, _), values in zip(table.columns, zip(*rows, strict=True), strict=True)
    }
    con.register("town_batch", columns)
    try:
        names = ", ".join(name for name, _ in table.columns)
        con.execute(f"INSERT INTO {table.name} ({names}) SELECT {names} FROM town_batch")
    finally:
        con.unregister("town_batch")


# What a value the database cannot hold raises (an integer beyond BIGINT, a lone surrogate).
_INSERT_ERRORS = (duckdb.Error, OverflowError, UnicodeError)


@dataclass(frozen=True)
class _Counts:
    routes: int
    steps: int
    episodes: int
    rows: int
    records: int
    seconds: float
    verified: bool = True
    violations: int = 0
    dropped: int = 0

    def loaded(self, path: str, sha: str) -> LoadedFile:
        """The `LoadedFile` these counts describe."""
        return LoadedFile(path, sha, self.routes, self.steps, self.episodes, self.rows, self.seconds,
                          verified=self.verified, violations=self.violations, dropped=self.dropped)  # fmt: skip


def _verify(path: Path, allow_invalid: bool) -> FileReport:
    """`town verify`'s report on `path`; `RejectedTraceError` for a violation unless `allow_invalid`.

    A malformed file is left to the loader, whose reader names the damage precisely.
    """
    report = check_file(path)
    refused = None if allow_invalid else refusal(report)
    if refused is not None:
        raise RejectedTraceError(str(path), *refused)
    return report


def _load_records(con: duckdb.DuckDBPyConnection, path: Path, sha: str, batch_rows: int, report: FileReport,
                  allow_invalid: bool, on_routes: Callable[[int], object] | None = None) -> _Counts:  # fmt: skip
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
        except _INSERT_ERRORS as err:
            problem = f"rejected by the database: {_one_line(err)}"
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
    return _finish(con, path, sha, header, report, _Counts(routes, steps, episodes, rows, records, 0.0), dropped,
                   started)  # fmt: skip


def _finish(con: duckdb.DuckDBPyConnection, path: Path, sha: str, header: RunHeader, report: FileReport,
            body: _Counts, dropped: list[tuple[str, str | None, str]], started: float) -> _Counts:  # fmt: skip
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
            _insert(con, VERIFY_FINDINGS, findings)
    except _INSERT_ERRORS as err:
        raise LoadError(str(path), "record 0 (run header)", f"rejected by the database: {_one_line(err)}") from err
    verified, violations, _ = checked
    return _Counts(body.routes, body.steps, body.episodes, body.rows + 2 + len(findings), body.records, seconds,
                   verified, violations, len(dropped))  # fmt: skip


# ---------------------------------------------------------------------------------------------
# A verified file, from its message bytes
# ---------------------------------------------------------------------------------------------


class _NotVerbatim(Exception):
    """The message path cannot load this file as its validated records would load."""


# What makes the message path give the file back to the validated path (which then loads it, or
# raises the error that names the problem).
_VERBATIM_ERRORS = (*_INSERT_ERRORS, OSError, TraceError, ValidationError, _NotVerbatim)
# Whether verified files are loaded from their message bytes (False: every file from validated
# records, the way bench/db_load.py measures the path before it).
_FROM_MESSAGES = True
# DuckDB settings while one process loads, restored afterwards: one thread (the load is one
# read_json of a batch after another; bench/db_load.py measured a second thread costing CPU and
# wall time on 2 cores, quiet or shared; `--jobs` loads files in parallel instead), a checkpoint
# every 64 MiB of write-ahead log rather than 16 (fewer, fuller row groups: less CPU, a smaller
# file), and no progress bar of DuckDB's own on stderr. Empty: DuckDB's defaults, as before.
_LOAD_SETTINGS: dict[str, str] = {"threads": "1", "checkpoint_threshold": "64MiB", "enable_progress_bar": "false"}


def _read_json(path: str, columns: tuple[tuple[str, str], ...]) -> str:
    spec = ", ".join(f"{_sql_string(name)}: {_sql_string(kind)}" for name, kind in columns)
    return (f"read_json({_sql_string(path)}, format='newline_delimited', auto_detect=false,"
            f" maximum_object_size={2 * DEFAULT_LIMITS.max_message_bytes}, columns={{{spec}}})")  # fmt: skip


def _insert_select(table: str, source: str) -> str:
    return f"INSERT INTO {table} SELECT {', '.join(MESSAGE_COLUMNS[table])} FROM {source}"


class _JsonLines:
    """Messages of one topic, gathered for read_json as newline-delimited JSON in a scratch file."""

    def __init__(self, path: str) -> None:
        self.path = path
        # Each message, then a line feed (written as they are: no joined copy).
        self.parts: list[bytes] = []

    def add(self, data: bytes) -> None:
        # A raw line feed in valid JSON can only be whitespace between tokens (one in a string is
        # escaped): a space keeps the message on one line.
        self.parts.append(data.replace(b"\n", b" ") if b"\n" in data else data)
        self.parts.append(b"\n")

    def __len__(self) -> int:
        return len(self.parts) // 2

    def write(self) -> str:
        """Write the messages gathered to the file, one a line, and forget them; returns its path."""
        with open(self.path, "wb", buffering=1 << 20) as handle:
            handle.writelines(self.parts)
        self.parts = []
        return self.path


# The source of each table a batch of route messages fills (`town_routes`, read once by read_json).
_FROM_ROUTES = (
    ("routes", "town_routes"),
    ("candidates", '(SELECT route_id, seq, "order", town_reversed_order, unnest(candidates) AS c FROM town_routes)'),
    ("checks", "(SELECT route_id, seq, unnest(checks) AS k FROM town_routes)"),
)


class _MessageLoad:
    """One verified file loaded from its message bytes (`_load_messages`)."""

    def __init__(self, con: duckdb.DuckDBPyConnection, sha: str, folder: str,
                 on_routes: Callable[[int], object]) -> None:  # fmt: skip
        self.con, self.sha, self.on_routes = con, sha, on_routes
        self.header: RunHeader | None = None
        self.routes = _JsonLines(os.path.join(folder, "routes.ndjson"))
        self.steps = _JsonLines(os.path.join(folder, "steps.ndjson"))
        self.episodes = _Batch(sha, "")
        self.episode_ids: set[str] = set()
        self.counts = {"routes": 0, "steps": 0, "episodes": 0, "rows": 0, "records": 0}
        # Messages and JSON bytes gathered since the last flush.
        self.pending = self.size = 0

    def add(self, message: ContainerMessage) -> None:
        topic, data = message.topic, message.data
        if topic == TOPIC_ROUTE:
            self.routes.add(data)
        elif topic == TOPIC_STEP:
            self.steps.add(data)
        elif topic == TOPIC_EPISODE:
            episode = Episode.model_validate_json(data, strict=True)
            if episode.episode_id in self.episode_ids:
                raise _NotVerbatim(f"episode {episode.episode_id} repeats")
            self.episode_ids.add(episode.episode_id)
            self.episodes.add_episode(episode)
        elif topic == TOPIC_RUN and message.position == 0:
            self.header = RunHeader.model_validate_json(data, strict=True)
            self.episodes.run_id = self.header.run_id
        elif topic != TOPIC_END or self.header is None:
            raise _NotVerbatim(f"record {message.position} on {topic}")
        if self.header is None:
            raise _NotVerbatim("no run header first")
        self.pending += 1
        self.size += len(data)

    def flush(self) -> None:
        """Insert the messages gathered."""
        con, counts, routes, steps = self.con, self.counts, self.routes, self.steps
        assert self.header is not None
        key = (self.sha, self.header.run_id)
        if routes.parts:
            n = len(routes)
            con.execute('CREATE TEMP TABLE town_routes AS SELECT *, list_reverse("order") AS town_reversed_order'
                        f" FROM {_read_json(routes.write(), ROUTE_JSON)}")  # fmt: skip
            try:
                for table, source in _FROM_ROUTES:
                    counts["rows"] += _inserted(con.execute(_insert_select(table, source), key))
            finally:
                con.execute("DROP TABLE IF EXISTS town_routes")
            counts["routes"] += n
            self.on_routes(n)
        if steps.parts:
            n = len(steps)
            source = _read_json(steps.write(), STEP_JSON)
            counts["rows"] += _inserted(con.execute(_insert_select("steps", source), key))
            counts["steps"] += n
        rows = self.episodes.rows["episodes"]
        if rows:
            _insert(con, EPISODES, rows)
            counts["rows"] += len(rows)
            counts["episodes"] += len(rows)
            rows.clear()
            self.episodes.size = 0
        counts["records"] += self.pending
        self.pending = self.size = 0


def _load_messages(con: duckdb.DuckDBPyConnection, path: Path, sha: str, batch_rows: int, report: FileReport,
                   scratch: str, on_routes: Callable[[int], object]) -> _Counts:  # fmt: skip
    """Insert one verified trace from its message bytes inside the caller's open transaction on `con`.

    Raises one of `_VERBATIM_ERRORS` for anything it cannot load as the validated records would;
    the caller rolls back and loads the file with `_load_records`.
    """
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="town-db-load-", dir=scratch) as folder:
        load = _MessageLoad(con, sha, folder, on_routes)
        for message in Container(path).messages():
            load.add(message)
            if load.pending >= batch_rows or load.size >= BATCH_BYTES:
                load.flush()
        if load.header is not None:
            load.flush()
    if load.header is None:
        raise _NotVerbatim("no run header")
    c = load.counts
    body = _Counts(c["routes"], c["steps"], c["episodes"], c["rows"], c["records"], 0.0)
    return _finish(con, path, sha, load.header, report, body, [], started)


def _inserted(cursor: duckdb.DuckDBPyConnection) -> int:
    """The row count an INSERT reports."""
    found = cursor.fetchone()
    return int(found[0]) if found else 0


def _rollback(con: duckdb.DuckDBPyConnection) -> None:
    with contextlib.suppress(duckdb.TransactionException):  # a failed COMMIT has ended it already
        con.rollback()


def _load_file(con: duckdb.DuckDBPyConnection, path: Path, sha: str, batch_rows: int, report: FileReport,
               allow_invalid: bool, scratch: str | None,
               on_routes: Callable[[int], object] | None = None) -> _Counts:  # fmt: skip
    """Load one trace, with the verifier's `report` on it, in one transaction of its own on `con`.

    A verified file is loaded from its message bytes; should that fail, or for any other file,
    from its validated records (`_load_records`, whose errors this raises). Nothing of the file
    stays in the database when this raises.
    """
    if _FROM_MESSAGES and report.exit_code == EXIT_OK:
        shown = 0

        def progress(n: int) -> None:
            nonlocal shown
            shown += n
            if on_routes is not None:
                on_routes(n)

        con.begin()
        try:
            counts = _load_messages(con, path, sha, batch_rows, report, scratch or tempfile.gettempdir(), progress)
            con.commit()
            return counts
        except _VERBATIM_ERRORS:
            _rollback(con)
            if on_routes is not None and shown:
                on_routes(-shown)
        except BaseException:
            _rollback(con)
            raise
    con.begin()
    try:
        counts = _load_records(con, path, sha, batch_rows, report, allow_invalid, on_routes)
        con.commit()
    except BaseException:
        _rollback(con)
        raise
    return counts


# ---------------------------------------------------------------------------------------------
# Opening a database
# ---------------------------------------------------------------------------------------------


def _ddl(table: Table, enforce: bool) -> str:
    columns = [f"{name} {kind}" for name, kind in table.columns]
    if table.enforced and enforce:
        columns.append(f"PRIMARY KEY ({', '.join(table.key)})")
    return f"CREATE TABLE IF NOT EXISTS {table.name} ({', '.join(columns)})"


def _one_line(err: BaseException) -> str:
    """DuckDB's message without its source-context lines ("LINE 1: ..." and the caret)."""
    head = str(err).split("\n\n", 1)[0]
    return " ".join(line.strip() for line in head.splitlines() if line.strip())


# A connection that runs a user's SQL: no file system (COPY TO, read_csv, ATTACH, EXPORT,
# INSTALL/LOAD) and no way to turn that back on.
_Config: TypeAlias = dict[str, str | bool | int | float | list[str]]
_LOCKED_DOWN: _Config = {"enable_external_access": False, "lock_configuration": True}


def _connect(path: str, *, read_only: bool = False, config: _Config | None = None) -> duckdb.DuckDBPyConnection:
    try:
        return duckdb.connect(path, read_only=read_only, config=config or {})
    except duckdb.Error as err:
        raise AuditDatabaseError(path, f"cannot open as a DuckDB database: {_one_line(err)}") from err


def _prepare(con: duckdb.DuckDBPyConnection, where: str, *, views: bool = True, enforce: bool = True) -> None:
    """Create the tables and views, or check that an existing database has exactly this layout."""
    existing: dict[str, list[tuple[str, str]]] = {}
    for table, column, kind in con.execute(
        "SELECT table_name, column_name, data_type FROM information_schema.columns"
        " WHERE table_catalog = current_database() AND table_schema = 'main' ORDER BY table_name, ordinal_position"
    ).fetchall():
        existing.setdefault(table, []).append((column, kind))
    for table in TABLES:
        found = existing.get(table.name)
        if found is not None and found != list(table.columns):
            shown, expected = (", ".join(f"{c} {k}" for c, k in cols) for cols in (found, table.columns))
            problem = f"table {table.name} has columns {shown}, expected {expected}: made by another version"
            raise AuditDatabaseError(where, problem)
        con.execute(_ddl(table, enforce))
    if views:
        for name, sql in VIEWS.items():
            con.execute(f"CREATE OR REPLACE VIEW {name} AS {sql}")
    _typed_from_all_values(con)


def _typed_from_all_values(con: duckdb.DuckDBPyConnection) -> None:
    # DuckDB types a numpy object column from a sample of its values by default: a column whose
    # first thousand values are NULL would fail to load the strings after them.
    con.execute(f"SET pandas_analyze_sample = {2**40}")


def is_database(path: StrPath) -> bool:
    """Whether `path` is a DuckDB database file (by its magic bytes, whatever its name)."""
    try:
        with open(path, "rb") as handle:
            return handle.read(12)[8:12] == _DUCKDB_MAGIC
    except OSError:
        return False


# ---------------------------------------------------------------------------------------------
# Building
# ---------------------------------------------------------------------------------------------


def _sql_string(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def _hash(path: Path) -> str:
    try:
        return sha256_file(path)
    except OSError as err:
        raise LoadError(str(path), "file", f"unreadable: {err.strerror or err}") from err


def _load_error(err: TraceError | LoadError | OSError, path: str, committed: tuple[LoadedFile, ...]) -> LoadError:
    """The `LoadError` that stops a build at file `path`, naming the files committed before it."""
    if isinstance(err, OSError):
        return LoadError(path, "file", f"unreadable: {err.strerror or err}", committed)
    kind = type(err) if isinstance(err, LoadError) else LoadError  # a RejectedTraceError stays one
    return kind(err.path, err.where, err.problem, committed)


def _load_direct(con: duckdb.DuckDBPyConnection, path: Path, sha: str, batch_rows: int,
                 on_routes: Callable[[int], object], committed: tuple[LoadedFile, ...],
                 allow_invalid: bool, scratch: str | None) -> LoadedFile:  # fmt: skip
    """Verify one file, then load it in its own transaction on `con`."""
    try:
        report = _verify(path, allow_invalid)
        counts = _load_file(con, path, sha, batch_rows, report, allow_invalid, scratch, on_routes)
    except (TraceError, LoadError, OSError) as err:
        raise _load_error(err, str(path), committed) from err
    return counts.loaded(str(path), sha)


@dataclass(frozen=True)
class _StageJob:
    path: str
    sha: str
    stage: str
    batch_rows: int
    allow_invalid: bool = False


def _stage(job: _StageJob) -> _Counts:
    """Worker: load one file into a fresh staging database of its own.

    Its errors (`TraceError`, `LoadError`, `OSError`) pickle: the pool re-raises them in the parent.
    """
    report = _verify(Path(job.path), job.allow_invalid)
    con = duckdb.connect(job.stage, config={"threads": 1})
    con.execute("SET enable_progress_bar = false")
    try:
        _prepare(con, job.stage, views=False, enforce=False)
        return _load_file(con, Path(job.path), job.sha, job.batch_rows, report, job.allow_invalid,
                          os.path.dirname(job.stage))  # fmt: skip
    finally:
        con.close()


def _merge(con: duckdb.DuckDBPyConnection, job: _StageJob, counts: _Counts,
           committed: tuple[LoadedFile, ...]) -> LoadedFile:  # fmt: skip
    """Copy one staged file into `con` in one transaction."""
    con.execute(f"ATTACH {_sql_string(job.stage)} AS {_STAGE} (READ_ONLY)")
    try:
        con.begin()
        try:
            for table in TABLES:
                con.execute(f"INSERT INTO {table.name} SELECT * FROM {_STAGE}.{table.name}")
            con.commit()
        except duckdb.Error as err:
            con.rollback()
            problem = f"rejected by the database: {_one_line(err)}"
            raise LoadError(job.path, "copying the staged file", problem, committed) from err
        except BaseException:
            con.rollback()
            raise
    finally:
        con.execute(f"DETACH {_STAGE}")
        Path(job.stage).unlink(missing_ok=True)
    return counts.loaded(job.path, job.sha)


def _load_parallel(con: duckdb.DuckDBPyConnection, todo: list[tuple[Path, str]], jobs: int, batch_rows: int,
                   bar: tqdm[Any], loaded: list[LoadedFile], stage_dir: str | None,
                   allow_invalid: bool) -> None:  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="town-db-stage-", dir=stage_dir) as folder:
        work = [
            _StageJob(str(p), sha, os.path.join(folder, f"{i}.duckdb"), batch_rows, allow_invalid)
            for i, (p, sha) in enumerate(todo)
        ]
        # The pool's exit terminates the workers, so a failure stops the files still staging.
        with get_context("spawn").Pool(min(jobs, len(work))) as pool:
            results = pool.imap(_stage, work)
            for job in work:
                try:
                    counts = next(results)
                except (TraceError, LoadError, OSError) as err:
                    raise _load_error(err, job.path, tuple(loaded)) from err
                loaded.append(_merge(con, job, counts, tuple(loaded)))
                bar.update(counts.routes)


def _build_into(con: duckdb.DuckDBPyConnection, where: str, paths: Source, *, progress: bool, jobs: int,
                batch_rows: int, stage_dir: str | None, allow_invalid: bool = False,
                scratch: str | None = None) -> BuildResult:  # fmt: skip
    """Load `paths` into `con`; the message path's scratch files go to `scratch` (None: the system's
    temporary folder), the parallel workers' staging databases to `stage_dir`."""
    from schema.paths import trace_files

    if jobs < 1:
        raise UsageError(f"jobs must be at least 1, got {jobs}")
    started = time.perf_counter()
    files = trace_files([os.fspath(p) for p in _as_list(paths)])
    _prepare(con, where)
    known: dict[str, str] = dict(con.execute("SELECT file_sha256, path FROM runs").fetchall())
    todo: list[tuple[Path, str]] = []
    skipped: list[SkippedFile] = []
    for path in files:
        sha = _hash(path)
        if sha in known:
            skipped.append(SkippedFile(str(path), sha, known[sha]))
        else:
            known[sha] = str(path.resolve())
            todo.append((path, sha))
    loaded: list[LoadedFile] = []
    with tqdm(desc="loading traces", unit=" routes", disable=None if progress else True, file=sys.stderr) as bar:
        if jobs == 1 or len(todo) < 2:
            with _settings(con, _LOAD_SETTINGS):
                for path, sha in todo:
                    loaded.append(_load_direct(con, path, sha, batch_rows, bar.update, tuple(loaded), allow_invalid,
                                               scratch))  # fmt: skip
        else:
            _load_parallel(con, todo, jobs, batch_rows, bar, loaded, stage_dir, allow_invalid)
    return BuildResult(where, tuple(loaded), tuple(skipped), time.perf_counter() - started)


@contextmanager
def _settings(con: duckdb.DuckDBPyConnection, settings: dict[str, str]) -> Iterator[None]:
    """`settings` on `con` for the duration of the block, then the values they replaced."""
    before = {name: con.execute("SELECT current_setting(?)", [name]).fetchone() for name in settings}
    for name, value in settings.items():
        con.execute(f"SET {name} = {_sql_string(value)}")
    try:
        yield
    finally:
        for name, found in before.items():
            if found is not None:
                con.execute(f"SET {name} = {_sql_string(str(found[0]))}")


def _as_list(source: Source) -> list[StrPath]:
    if isinstance(source, str | os.PathLike):
        return [source]
    return list(source)


def build(paths: Source, out: Path, *, progress: bool = True, jobs: int = 1,
          batch_rows: int = BATCH_ROWS, allow_invalid: bool = False) -> BuildResult:  # fmt: skip
    """Load trace files (and folders, searched recursively for *.mcap) into the database file `out`.

    Creates `out` if needed. A file whose SHA-256 is already in `runs` is skipped (`result.skipped`).
    Each file is loaded in one transaction: on a malformed or truncated file the build stops with
    `LoadError` (a `DataError`) naming it and where it broke; nothing of that file is kept, and the
    files loaded before it (in this build or earlier) stay committed. `jobs > 1` loads files in
    parallel worker processes (committed in the given order all the same). Progress goes to stderr
    when `progress` and stderr is a terminal. Raises `UsageError` for a missing path or no traces.

    Every file is checked by the verifier first (`verifier.scan.check_file`): one with a violation
    stops the build with `RejectedTraceError` (a `LoadError`) naming its first property, unless
    `allow_invalid`, which loads it with `runs.verified = false` and its findings in
    `verify_findings` (`result.unverified` lists such files). A route or episode logged twice is
    loaded once.

    Evidence: the build runs on a copy beside `out` (`schema.outputs.StagedFile`), moved into
    place when it ends, so a killed build leaves `out` byte-identical and a failed first build
    leaves no file. An existing `out` must be a DuckDB database (it is extended, never replaced);
    `out` must not be one of `paths`; a second build of the same `out` while one runs stops at
    once. All three are `OutputError`s (usage errors).
    """
    out = Path(out)
    check_file_output(out, force=True, inputs=[os.fspath(p) for p in _as_list(paths)])
    existed = out.exists()
    if existed and not is_database(out):
        raise OutputError(out, "exists and is not a DuckDB database; will not replace it")
    with locked(out) if existed else nullcontext():
        staged = StagedFile(out, force=existed, fresh_name=True)
        try:
            if existed:
                _copy_database(out, staged.path)
            result = _build_staged(staged.path, str(out), paths, progress=progress, jobs=jobs, batch_rows=batch_rows,
                                   allow_invalid=allow_invalid)  # fmt: skip
        except LoadError as err:
            # The files committed before the bad one stay loaded, as the error says.
            if err.committed:
                _publish_database(staged, existed)
            else:
                staged.discard()
            raise
        except BaseException:
            staged.discard()
            raise
        _publish_database(staged, existed)
    return result


def _build_staged(path: Path, where: str, paths: Source, *, progress: bool, jobs: int,
                  batch_rows: int, allow_invalid: bool) -> BuildResult:  # fmt: skip
    con = _connect(str(path))
    try:
        try:
            # Scratch files go to the staged database's private folder, removed with it whatever happens.
            result = _build_into(con, where, paths, progress=progress, jobs=jobs, batch_rows=batch_rows,
                                 stage_dir=str(Path(where).resolve().parent), allow_invalid=allow_invalid,
                                 scratch=str(path.parent))  # fmt: skip
        except LoadError:
            con.execute("CHECKPOINT")  # the files before the bad one are committed and kept
            raise
        # Fold the write-ahead log into the file: only the file is moved into place.
        con.execute("CHECKPOINT")
        return result
    finally:
        con.close()


def _copy_database(src: Path, dst: Path) -> None:
    """Copy the audit database `src` to `dst`, its write-ahead log folded in first (by DuckDB itself)."""
    if Path(f"{src}.wal").exists():
        _connect(str(src)).close()  # opening replays the log; closing checkpoints it into the file
    try:
        shutil.copyfile(src, dst)
    except OSError as err:
        raise AuditDatabaseError(str(src), f"cannot copy it to extend it: {err.strerror or err}") from err


def _publish_database(staged: StagedFile, existed: bool) -> None:
    if Path(f"{staged.path}.wal").exists():  # never: CHECKPOINT folded it in; moving the file alone would lose it
        staged.discard()
        raise AuditDatabaseError(str(staged.dest), "the new database kept a write-ahead log; nothing was changed")
    try:
        staged.commit()
    except OutputExistsError:
        raise OutputError(staged.dest, "was created by another build meanwhile; run again to extend it") from None


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


@contextmanager
def connect(source: Source, *, progress: bool = False, jobs: int = 1,
            allow_invalid: bool = False) -> Iterator[duckdb.DuckDBPyConnection]:  # fmt: skip
    """A connection to `source`: one audit database (opened read-only), or trace files and folders
    (loaded into a fresh in-memory database, with the errors of `build`: a trace the verifier
    rejects is refused unless `allow_invalid`; a database says in `runs.verified` what it holds).

    Either way the connection has no file-system access (`enable_external_access = false`: no
    COPY TO, read_csv, ATTACH of a file, EXPORT, INSTALL or LOAD) and its configuration is locked,
    so a query over an audit cannot touch the file system; such a query fails with `SqlError`."""
    items = _as_list(source)
    named_db = [p for p in items if is_database(p) or (Path(p).suffix == ".duckdb" and Path(p).is_file())]
    if named_db:
        if len(items) > 1:
            raise UsageError("give one .duckdb database, or trace files and folders, not both")
        db = os.fspath(named_db[0])
        if not is_database(db):
            raise AuditDatabaseError(db, "not a DuckDB database")
        con = _connect(db, read_only=True, config=_LOCKED_DOWN)
    else:
        con = duckdb.connect(":memory:")
        try:
            _build_into(con, ":memory:", items, progress=progress, jobs=jobs, batch_rows=BATCH_ROWS, stage_dir=None,
                        allow_invalid=allow_invalid)  # fmt: skip
            # Loaded by our own code; from here on the connection runs the caller's SQL.
            for name, value in _LOCKED_DOWN.items():
                con.execute(f"SET {name} = {str(value).lower()}")
        except BaseException:
            con.close()
            raise
    try:
        yield con
    finally:
        con.close()


def run_query(con: duckdb.DuckDBPyConnection, sql: str) -> tuple[list[str], list[Row]]:
    """Run `sql` on `con`: (column names, rows); a query DuckDB refuses raises `SqlError` (one line)."""
    try:
        cursor = con.execute(sql)
        if cursor.description is None:
            return [], []
        return [d[0] for d in cursor.description], cursor.fetchall()
    except duckdb.Error as err:
        raise SqlError(_one_line(err)) from err


def describe_connection(con: duckdb.DuckDBPyConnection) -> list[tuple[str, list[tuple[str, str]]]]:
    """Every table and view of `con` with its (column, type) pairs: the audit tables and views first."""
    found: dict[str, list[tuple[str, str]]] = {}
    for name, column, kind in con.execute(
        "SELECT table_name, column_name, data_type FROM information_schema.columns"
        " WHERE table_catalog = current_database() AND table_schema = 'main' ORDER BY table_name, ordinal_position"
    ).fetchall():
        found.setdefault(name, []).append((column, kind))
    ours = [t.name for t in TABLES] + list(VIEWS)
    names = [n for n in ours if n in found] + sorted(set(found) - set(ours))
    return [(n, found[n]) for n in names]


def query(source: Source, sql: str, *, allow_invalid: bool = False) -> tuple[list[str], list[Row]]:
    """Run `sql` against one `.duckdb` audit database or trace files/folders (loaded in memory)."""
    with connect(source, allow_invalid=allow_invalid) as con:
        return run_query(con, sql)


def unverified_files(con: duckdb.DuckDBPyConnection) -> list[tuple[str, str | None, str | None]] | None:
    """(path, first property, first reason) of every loaded file that failed verification; None for a
    database built before files were verified on load (it has no `unverified_traces` view)."""
    try:
        found = con.execute("SELECT path, first_property, first_reason FROM unverified_traces").fetchall()
    except duckdb.CatalogException:
        return None
    return [(path, prop, reason) for path, prop, reason in found]


def describe(source: Source) -> list[tuple[str, list[tuple[str, str]]]]:
    """The tables and views of `source` (as for `query`) with their (column, type) pairs."""
    with connect(source) as con:
        return describe_connection(con)


def export_parquet(db: Path, out_dir: Path, *, force: bool = False) -> list[Path]:
    """Write every table of the audit database `db` to `out_dir/<table>.parquet` (zstd); returns the files.

    The folder is written beside `out_dir` and renamed into place when complete
    (`schema.outputs.StagedFolder`): an existing non-empty `out_dir` is replaced only with `force`,
    and a failed export leaves no folder. The export has its own connection (not `connect`'s,
    which cannot write files).
    """
    db = Path(db)
    if not is_database(db):
        raise AuditDatabaseError(str(db), "not a DuckDB database")
    out_dir = Path(out_dir)
    with StagedFolder(out_dir, force=force, inputs=(db,)) as staged:
        con = _connect(str(db), read_only=True)
        try:
            for table in TABLES:
                target = staged.path / f"{table.name}.parquet"
                con.execute(f"COPY {table.name} TO {_sql_string(str(target))} (FORMAT parquet, COMPRESSION zstd)")
        except duckdb.Error as err:
            raise AuditDatabaseError(str(db), f"cannot export: {_one_line(err)}") from err
        finally:
            con.close()
    return [out_dir / f"{table.name}.parquet" for table in TABLES]


__all__ = [
    "BATCH_ROWS",
    "TABLES",
    "VIEWS",
    "AuditDatabaseError",
    "BuildResult",
    "LoadError",
    "LoadedFile",
    "RejectedTraceError",
    "SkippedFile",
    "SqlError",
    "Table",
    "build",
    "connect",
    "describe",
    "describe_connection",
    "export_parquet",
    "is_database",
    "query",
    "run_query",
    "unverified_files",
]
