"""The DuckDB audit database: trace files loaded into typed tables, with views that answer the audit.

    result = build(["traces/"], Path("audit.duckdb"))       # incremental: known files are skipped
    columns, rows = query(Path("audit.duckdb"), "SELECT * FROM route_audit")

Tables (`TABLES`, laid out in `verifier.db_schema`): `runs` (one row per trace file, keyed by
the SHA-256 of its bytes, with its verification verdict), `routes` (keyed by file_sha256 and
route_id, enforced), `candidates`, `checks` (keyed by the route key file_sha256, run_id, route_id,
seq), `episodes` and `steps` (keyed by file_sha256, run_id, episode_id), `verify_findings`, and
`loaded_files` (when and how fast each file was loaded). Views (`VIEWS`): `route_audit`,
`sr_by_cell`, `paired_outcomes`, `unverified_traces`.

Every file is checked by `verifier.scan.check_file` as it is loaded (`verifier.db_verify`): a file
with a violation is refused with `RejectedTraceError` unless `allow_invalid`, which loads it
flagged (`runs.verified = false`, its findings in `verify_findings`). A route or episode id
repeated in a file is loaded once.

Verification and load are one pass (`verifier.db_load.load_file`): the verifier hands every
message it reads to the loader (`verifier.db_messages.MessageLoad`), which inserts it inside the
file's open transaction; the transaction is committed only if the verifier's report passes the
file (every message validated against its model, no violation), and rolled back otherwise. Route
and step messages go, one JSON object a line, to scratch files, and DuckDB's `read_json` reads
each batch (up to `BATCH_BYTES` of JSON, or `batch_rows` messages) with explicit column types
(`verifier.db_schema.ROUTE_JSON`); `unnest` gives candidates and checks. A route whose message
repeats an earlier route of the file byte for byte but for its head (seq, ids, timings: the
verifier's memo key, `verifier.fast_route.split`) is read as its head alone and joined to that
earlier route's rows. No record is built in Python but the header's and the episodes'. Anything
that path cannot load as the validated records would (a value DuckDB refuses, a repeated JSON
key, a message that no longer reads) rolls the file back and loads it again from its validated
records, with the report already made. Files the verifier does not pass (loaded with
`allow_invalid`, or malformed) are always loaded from validated records: `schema.io.iter_trace`
streams them (its reader names the damage), rows are gathered in batches of about `BATCH_ROWS` and
go through DuckDB's appender. bench/db_load.py compares the build with the one before.

A file is loaded in one transaction: a file that breaks mid-stream leaves no row behind, and `build`
stops with a `LoadError` naming it, with every earlier file committed. With `jobs > 1`, worker
processes load files into private staging databases in parallel, and the main process copies each
staged file in one transaction, in the order the files were given.
"""

from __future__ import annotations

import os
import shutil
import stat
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any, TypeAlias

import duckdb
from tqdm import tqdm

from schema.errors import TraceError, UsageError
from schema.hashing import sha256_file
from schema.outputs import OutputError, OutputExistsError, StagedFile, StagedFolder, check_file_output, locked
from verifier.db_guard import open_audit, open_error
from verifier.db_load import LOAD_SETTINGS, load_file
from verifier.db_repeats import checked_counts

# The layout is part of this module's API (db.TABLES, db.VIEWS, db.ROUTES, ...).
from verifier.db_schema import (  # noqa: F401
    _BODY_TABLES,
    CANDIDATES,
    CHECKS,
    EPISODES,
    HEAD_JSON,
    LOADED_FILES,
    MESSAGE_COLUMNS,
    ROUTE_JSON,
    ROUTES,
    RUNS,
    STEP_JSON,
    STEPS,
    TABLES,
    TEMPLATE,
    VERIFY_FINDINGS,
    VIEWS,
    Table,
)
from verifier.db_types import (
    BATCH_ROWS,
    AuditDatabaseError,
    BuildResult,
    Counts,
    LoadedFile,
    LoadError,
    RejectedTraceError,
    Row,
    SkippedFile,
    Source,
    SqlError,
    StrPath,
    one_line,
    sql_string,
)

# DuckDB files start with an 8-byte checksum, then this magic.
_DUCKDB_MAGIC = b"DUCK"
# The catalog alias a staged file is attached under while it is copied.
_STAGE = "town_staged"

# ---------------------------------------------------------------------------------------------
# Opening a database
# ---------------------------------------------------------------------------------------------


def _ddl(table: Table, enforce: bool) -> str:
    columns = [f"{name} {kind}" for name, kind in table.columns]
    if table.enforced and enforce:
        columns.append(f"PRIMARY KEY ({', '.join(table.key)})")
    return f"CREATE TABLE IF NOT EXISTS {table.name} ({', '.join(columns)})"


# A connection that runs a user's SQL: no file system (COPY TO, read_csv, ATTACH, EXPORT,
# INSTALL/LOAD) and no way to turn that back on.
_Config: TypeAlias = dict[str, str | bool | int | float | list[str]]
_LOCKED_DOWN: _Config = {"enable_external_access": False, "lock_configuration": True}


def _connect(path: str, *, read_only: bool = False, config: _Config | None = None) -> duckdb.DuckDBPyConnection:
    try:
        return duckdb.connect(path, read_only=read_only, config=config or {})
    except duckdb.Error as err:
        raise open_error(path, err) from err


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
    """Whether `path` is a DuckDB database file (by its magic bytes, whatever its name); a FIFO or a
    device is not, and is never opened (a read could block for ever)."""
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):
            return False
        with open(path, "rb") as handle:
            return handle.read(12)[8:12] == _DUCKDB_MAGIC
    except OSError:
        return False


# ---------------------------------------------------------------------------------------------
# Building
# ---------------------------------------------------------------------------------------------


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
    """Verify one file and load it, in one pass, in its own transaction on `con`."""
    try:
        counts = load_file(con, path, sha, batch_rows, allow_invalid, scratch, on_routes)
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


def _stage(job: _StageJob) -> Counts:
    """Worker: load one file into a fresh staging database of its own.

    Its errors (`TraceError`, `LoadError`, `OSError`) pickle: the pool re-raises them in the parent.
    """
    con = duckdb.connect(job.stage, config={"threads": 1})
    con.execute("SET enable_progress_bar = false")
    try:
        _prepare(con, job.stage, views=False, enforce=False)
        return load_file(con, Path(job.path), job.sha, job.batch_rows, job.allow_invalid,
                         os.path.dirname(job.stage))  # fmt: skip
    finally:
        con.close()


def _merge(con: duckdb.DuckDBPyConnection, job: _StageJob, counts: Counts,
           committed: tuple[LoadedFile, ...]) -> LoadedFile:  # fmt: skip
    """Copy one staged file into `con` in one transaction."""
    con.execute(f"ATTACH {sql_string(job.stage)} AS {_STAGE} (READ_ONLY)")
    try:
        con.begin()
        try:
            for table in TABLES:
                con.execute(f"INSERT INTO {table.name} SELECT * FROM {_STAGE}.{table.name}")
            counts = checked_counts(con, job.path, job.sha, counts, job.allow_invalid, committed)  # loaded once
            con.commit()
        except duckdb.Error as err:
            con.rollback()
            problem = f"rejected by the database: {one_line(err)}"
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
        # An executor, not a Pool: a worker that dies breaks it (BrokenProcessPool) where a Pool would wait for
        # the lost file for ever. On any failure the files not yet staging are cancelled.
        pool = ProcessPoolExecutor(min(jobs, len(work)), mp_context=get_context("spawn"))
        try:
            results = pool.map(_stage, work)
            for job in work:
                try:
                    counts = next(results)
                except (TraceError, LoadError, OSError) as err:
                    raise _load_error(err, job.path, tuple(loaded)) from err
                except BrokenProcessPool as err:
                    raise LoadError(job.path, "staging", "the worker process loading it died", tuple(loaded)) from err
                loaded.append(_merge(con, job, counts, tuple(loaded)))
                bar.update(counts.routes)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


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
            with _settings(con, LOAD_SETTINGS):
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
        con.execute(f"SET {name} = {sql_string(value)}")
    try:
        yield
    finally:
        for name, found in before.items():
            if found is not None:
                con.execute(f"SET {name} = {sql_string(str(found[0]))}")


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

    Every file is checked by the verifier (`verifier.scan.check_file`) in the pass that loads it,
    and its transaction is committed only once the verdict is known: one with a violation stops
    the build with `RejectedTraceError` (a `LoadError`) naming its first property, unless
    `allow_invalid`, which loads it with `runs.verified = false` and its findings in
    `verify_findings` (`result.unverified` lists such files). A route or episode logged twice is
    loaded once.

    Evidence: the build runs on a copy beside `out` (`schema.outputs.StagedFile`), moved into
    place when it ends, so a killed build leaves `out` byte-identical and a failed first build
    leaves no file. An existing `out` must be a DuckDB database (it is extended, never replaced),
    and a town audit with every table (`verifier.db_guard.check_layout`: else `AuditDatabaseError`,
    unchanged, rather than a dropped table recreated empty beside the `runs` that lists its files);
    `out` must not be one of `paths`; a second build of the same `out` while one runs stops at
    once. All three are `OutputError`s (usage errors).
    """
    out = Path(out)
    check_file_output(out, force=True, inputs=[os.fspath(p) for p in _as_list(paths)])
    existed = out.exists()
    if existed and not is_database(out):
        raise OutputError(out, "exists and is not a DuckDB database; will not replace it")
    if existed:  # extended only if it is a town audit with every table: one dropped would be recreated empty
        open_audit(str(out)).close()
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

    A database is opened by `verifier.db_guard.open_audit`: refused unless its tables are town's,
    town's views shadowing any stored in it. Either way the connection has no file-system access
    (`enable_external_access = false`: no COPY TO, read_csv, ATTACH of a file, EXPORT, INSTALL or
    LOAD) and its configuration is locked,
    so a query over an audit cannot touch the file system; such a query fails with `SqlError`."""
    items = _as_list(source)
    named_db = [p for p in items if is_database(p) or (Path(p).suffix == ".duckdb" and Path(p).is_file())]
    if named_db:
        if len(items) > 1:
            raise UsageError("give one .duckdb database, or trace files and folders, not both")
        db = os.fspath(named_db[0])
        if not is_database(db):
            raise AuditDatabaseError(db, "not a DuckDB database")
        con = open_audit(db)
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
    if not sql.strip().strip(";").strip():
        raise SqlError("no SQL statement to run")
    try:
        cursor = con.execute(sql)
        if cursor is None:  # only comments: DuckDB ran nothing
            raise SqlError("no SQL statement to run")
        if cursor.description is None:
            return [], []
        return [d[0] for d in cursor.description], cursor.fetchall()
    except duckdb.Error as err:
        raise SqlError(one_line(err)) from err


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
    and a failed export leaves no folder. Only town's base tables are exported, from a connection
    (`verifier.db_guard.open_audit`) that checks them and can write files in the staged folder
    alone: a database whose tables are not town's (a view in a table's place) is refused, exit 2.
    """
    db = Path(db)
    if not db.exists():
        raise UsageError(f"{db}: no such file")  # as every command reports a missing input (exit 3)
    if not is_database(db):
        raise AuditDatabaseError(str(db), "not a DuckDB database")
    out_dir = Path(out_dir)
    with StagedFolder(out_dir, force=force, inputs=(db,)) as staged:
        con = open_audit(str(db), write_dir=str(staged.path))
        try:
            for table in TABLES:
                target = staged.path / f"{table.name}.parquet"
                con.execute(f"COPY {table.name} TO {sql_string(str(target))} (FORMAT parquet, COMPRESSION zstd)")
        except duckdb.Error as err:
            raise AuditDatabaseError(str(db), f"cannot export: {one_line(err)}") from err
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
