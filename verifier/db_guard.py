"""Opening a user's audit database to read it: town's own tables, town's views, no file access.

An audit database is a file anyone can edit with DuckDB: a table replaced by a view over
`read_text('/etc/hostname')`, a view of town's name redefined, a macro that shadows a built-in
function (`CREATE MACRO abs(x) AS ...` does, and town's views call built-ins). Every command
that reads a user's database (`town sql`, `town report`, `town db export`, and `town db build`
before it extends one) opens it through `open_audit`:

- `check_layout` first: every table of `TABLES` must be a base table with exactly its columns
  (no generated column), and the database may define no macro; otherwise `AuditDatabaseError`
  (a data error, exit 2) naming the file and the first table or object at fault. A database
  that is not a town audit (empty, unrelated tables, a table dropped) is refused the same way.
- then the connection loses file-system access (`enable_external_access = false`, locked), but
  for the one folder an export writes to (`allowed_directories`);
- and town's views (`VIEWS`) are created as temporary views, which shadow the stored ones: what
  the report and `town sql` read is the project's definitions over the checked tables, never a
  view stored in the file (which is still listed by `town sql` without a query).

A database another process holds open for writing is refused as locked, in one line.
"""

from __future__ import annotations

import re

import duckdb

from verifier.db_schema import TABLES, VIEWS
from verifier.db_types import AuditDatabaseError, one_line, sql_string

__all__ = ["check_layout", "open_audit", "open_error"]

_LOCK = re.compile(r"Could not set lock on file .*?Conflicting lock is held in (.*?) \(PID (\d+)\)")


def open_error(path: str, err: duckdb.Error) -> AuditDatabaseError:
    """The one-line error for a database DuckDB cannot open: a lock another process holds is said so."""
    found = _LOCK.search(str(err))
    if found:
        problem = (f"locked: another process ({found.group(1)}, PID {found.group(2)}) has it open for writing;"
                   " run again once it has finished")  # fmt: skip
        return AuditDatabaseError(path, problem)
    return AuditDatabaseError(path, f"cannot open as a DuckDB database: {one_line(err)}")


def _not_audit(problem: str) -> str:
    return f"not a town audit database, or not one as town builds it: {problem}"


def check_layout(con: duckdb.DuckDBPyConnection, where: str) -> None:
    """Raise `AuditDatabaseError` unless every town table of `con` is a base table with exactly the
    columns town defines (none generated) and the database defines no macro."""
    tables = {n for (n,) in con.execute(
        "SELECT table_name FROM duckdb_tables() WHERE database_name = current_database() AND schema_name = 'main'"
    ).fetchall()}  # fmt: skip
    views = {n for (n,) in con.execute(
        "SELECT view_name FROM duckdb_views() WHERE database_name = current_database() AND schema_name = 'main'"
        " AND NOT internal").fetchall()}  # fmt: skip
    columns: dict[str, list[tuple[str, str, object]]] = {}
    for table, column, kind, default in con.execute(
        "SELECT table_name, column_name, data_type, column_default FROM duckdb_columns()"
        " WHERE database_name = current_database() AND schema_name = 'main' ORDER BY table_name, column_index"
    ).fetchall():
        columns.setdefault(table, []).append((column, kind, default))
    for table in TABLES:  # a table made otherwise first (another version's layout), then one missing
        if table.name in views:
            raise AuditDatabaseError(where, _not_audit(f"table {table.name} is a view"))
        if table.name not in tables:
            continue
        found = columns.get(table.name, [])
        if [(c, k) for c, k, _ in found] != list(table.columns):
            shown, expected = (", ".join(f"{c} {k}" for c, k, *_ in cols) for cols in (found, table.columns))
            problem = f"table {table.name} has columns {shown}, expected {expected}"
            raise AuditDatabaseError(where, _not_audit(problem))
        generated = [c for c, _, default in found if default is not None]
        if generated:
            raise AuditDatabaseError(where, _not_audit(f"table {table.name} column {generated[0]} has an expression"))
    missing = [t.name for t in TABLES if t.name not in tables]
    if missing:
        raise AuditDatabaseError(where, _not_audit(f"table {missing[0]} is missing"))
    macros = con.execute(
        "SELECT function_name FROM duckdb_functions() WHERE database_name = current_database() AND NOT internal"
        " ORDER BY function_name").fetchall()  # fmt: skip
    if macros:
        raise AuditDatabaseError(where, _not_audit(f"it defines macro {macros[0][0]}, which town never does"))


def open_audit(path: str, *, write_dir: str | None = None) -> duckdb.DuckDBPyConnection:
    """`path` opened read-only as a checked audit database (`check_layout`), without file-system
    access (but to `write_dir`, for `COPY ... TO` a file in it) and with its configuration locked,
    town's views shadowing the stored ones. Raises `AuditDatabaseError` (exit 2)."""
    try:
        con = duckdb.connect(path, read_only=True)
    except duckdb.Error as err:
        raise open_error(path, err) from err
    try:
        check_layout(con, path)
        if write_dir is not None:
            con.execute(f"SET allowed_directories = [{sql_string(write_dir.rstrip('/') + '/')}]")
        con.execute("SET enable_external_access = false")
        con.execute("SET lock_configuration = true")
        for name, sql in VIEWS.items():
            con.execute(f"CREATE TEMP VIEW {name} AS {sql}")
    except duckdb.Error as err:
        con.close()
        raise AuditDatabaseError(path, f"cannot read it as an audit database: {one_line(err)}") from err
    except BaseException:
        con.close()
        raise
    return con
