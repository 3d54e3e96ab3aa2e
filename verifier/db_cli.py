"""`town db build|export` and `town sql`: the audit database from the command line.

    town db build traces/ --out audit.duckdb [--jobs N]     # incremental: known files are skipped
    town db export audit.duckdb --parquet DIR                # one Parquet file per table
    town sql audit.duckdb "SELECT * FROM route_audit"        # or trace files/folders, loaded in memory
    town sql traces/                                         # no query: the tables and views, with columns

Exit codes: 0 done, 2 a trace or database file is malformed or unreadable, or a trace the verifier
rejects (for `build`, the files before it stay loaded), 3 bad usage, including a query DuckDB
refuses (its message, on one line). `--allow-invalid` loads rejected traces instead, flagged
(`runs.verified`, the `verify_findings` table, the `unverified_traces` view); `build` marks them
UNVERIFIED and `sql` warns on stderr when its source holds any.

`town sql` runs the query on a connection without file-system access and with its configuration
locked: `COPY ... TO`, `read_csv('/etc/passwd')`, `ATTACH` of a file, `EXPORT`, `INSTALL` and
`LOAD` are refused by DuckDB, which is the caller's query failing: exit 3. `build` and `export`
write through their own connections, by the rules of `schema.outputs`.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
from collections.abc import Sequence
from decimal import Decimal
from pathlib import Path
from typing import Any

from schema.cli_support import EXIT_OK, EXIT_USAGE, Parser, run_guarded
from schema.errors import UsageError
from verifier import db

FORMATS = ("table", "csv", "json")
# What a trailing positional argument that names no existing path must look like to be read as a
# path anyway (and so reported as missing) rather than as the query.
_PATH_SUFFIXES = (".mcap", ".duckdb")
_ALLOW_INVALID_HELP = ("load traces the verifier rejects, flagged unverified (runs.verified, verify_findings);"
                       " without it such a trace stops the load, exit 2")  # fmt: skip


def add_db_arguments(p: argparse.ArgumentParser) -> None:
    """The subcommands of `town db`: `build` and `export`."""
    sub = p.add_subparsers(dest="db_command", required=True, metavar="{build,export}")
    build = sub.add_parser("build", help="load trace files and folders into a DuckDB audit database")
    build.add_argument("paths", nargs="+", metavar="PATH", help="trace files, or folders searched recursively")
    build.add_argument("--out", default="audit.duckdb", help="database file to create or extend (default: %(default)s)")
    build.add_argument("--jobs", type=int, default=1, help="load files in N parallel processes (default 1)")
    build.add_argument("--quiet", action="store_true", help="no progress bar and no per-file lines")
    build.add_argument("--allow-invalid", action="store_true", help=_ALLOW_INVALID_HELP)
    export = sub.add_parser("export", help="write every table of an audit database as Parquet")
    export.add_argument("db", metavar="DB", help="the audit database (.duckdb)")
    export.add_argument("--parquet", required=True, metavar="DIR", help="folder for <table>.parquet files")
    export.add_argument("--force", action="store_true", help="replace --parquet if it exists and is not empty")


def add_sql_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of `town sql PATH... [QUERY]`."""
    p.add_argument("args", nargs="+", metavar="PATH... [QUERY]",
                   help="one .duckdb database, or trace files and folders; then optionally one SQL query")  # fmt: skip
    p.add_argument("--format", choices=FORMATS, default="table", help="output format (default: %(default)s)")
    p.add_argument("--jobs", type=int, default=1, help="load traces in N parallel processes (default 1)")
    p.add_argument("--allow-invalid", action="store_true", help=_ALLOW_INVALID_HELP)


# ---------------------------------------------------------------------------------------------
# town db
# ---------------------------------------------------------------------------------------------


def _build(args: argparse.Namespace) -> int:
    result = db.build(args.paths, Path(args.out), progress=not args.quiet, jobs=args.jobs,
                      allow_invalid=args.allow_invalid)  # fmt: skip
    if not args.quiet:
        for f in result.loaded:
            flag = "" if f.verified else f" (UNVERIFIED: {f.violations:,} violation(s), see unverified_traces)"
            print(f"loaded  {f.path}: {f.routes:,} routes, {f.steps:,} steps, {f.episodes:,} episodes{flag}")
        for s in result.skipped:
            print(f"skipped {s.path}: already loaded (sha256 {s.sha256[:12]}, as {s.loaded_as})")
    rate = result.routes / result.seconds if result.seconds > 0 else 0.0
    files = f"{len(result.loaded)} file(s) loaded, {len(result.skipped)} skipped"
    print(f"{result.database}: {files}; {result.routes:,} routes, {result.rows:,} rows in {result.seconds:.1f} s"
          f" ({rate:,.0f} routes/s)")  # fmt: skip
    return EXIT_OK


def _export(args: argparse.Namespace) -> int:
    for path in db.export_parquet(Path(args.db), Path(args.parquet), force=args.force):
        print(path)
    return EXIT_OK


def run_db(args: argparse.Namespace) -> int:
    """Run a parsed `town db ...` command; returns the exit code."""
    if args.db_command == "build":
        return _build(args)
    return _export(args)


# ---------------------------------------------------------------------------------------------
# town sql
# ---------------------------------------------------------------------------------------------


def split_sources(args: Sequence[str]) -> tuple[list[str], str | None]:
    """(sources, query): the last argument is the query when there are two or more and it names no
    existing path and does not end in .mcap or .duckdb."""
    *rest, last = args
    if rest and not os.path.exists(last) and not last.endswith(_PATH_SUFFIXES):
        return rest, last
    return list(args), None


def _cell(value: Any) -> Any:
    """A value as JSON holds it: lists stay lists, decimals become numbers, NaN and infinities null, the rest str."""
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float | Decimal):
        number = float(value)
        return number if math.isfinite(number) else None
    if isinstance(value, list | tuple):
        return [_cell(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _cell(v) for k, v in value.items()}
    return str(value)


def _text(value: Any) -> str:
    """A value as the table and CSV outputs show it."""
    if value is None:
        return "NULL"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list | tuple | dict):
        return json.dumps(_cell(value), ensure_ascii=False)
    return str(value)


def render(columns: Sequence[str], rows: Sequence[Sequence[Any]], fmt: str) -> str:
    """The result of a query as an aligned text table, CSV (header first) or a JSON list of objects."""
    if fmt == "json":
        return json.dumps([dict(zip(columns, map(_cell, row), strict=True)) for row in rows], indent=1,
                          ensure_ascii=False)  # fmt: skip
    if fmt == "csv":
        import io

        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(columns)
        # CSV keeps floats exact; NULL is the empty field.
        writer.writerows([["" if v is None else (repr(v) if isinstance(v, float) else _text(v)) for v in row]
                          for row in rows])  # fmt: skip
        return buffer.getvalue().rstrip("\n")
    cells = [[_text(v) for v in row] for row in rows]
    widths = [max([len(c)] + [len(r[i]) for r in cells]) for i, c in enumerate(columns)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)).rstrip(),
             "  ".join("-" * w for w in widths)]  # fmt: skip
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in cells]
    lines.append(f"({len(rows)} row{'s' if len(rows) != 1 else ''})")
    return "\n".join(lines)


def _describe(con: Any, fmt: str) -> str:
    layout = db.describe_connection(con)
    views = set(db.VIEWS)
    rows = []
    for name, columns in layout:
        kind = "view" if name in views else "table"
        count = con.execute(f'SELECT count(*) FROM "{name}"').fetchone()[0] if kind == "table" else None
        rows.append((name, kind, count, columns))
    if fmt == "json":
        return json.dumps([{"name": n, "kind": k, "rows": c, "columns": [{"name": a, "type": t} for a, t in cols]}
                           for n, k, c, cols in rows], indent=1)  # fmt: skip
    if fmt == "csv":
        flat = [(n, k, a, t) for n, k, _, cols in rows for a, t in cols]
        return render(["object", "kind", "column", "type"], flat, "csv")
    blocks = []
    for name, kind, count, columns in rows:
        title = f"{kind} {name}" + (f" ({count:,} rows)" if count is not None else "")
        width = max(len(a) for a, _ in columns)
        blocks.append("\n".join([title, *(f"  {a.ljust(width)}  {t}" for a, t in columns)]))
    return "\n\n".join(blocks)


def run_sql(args: argparse.Namespace) -> int:
    """Run a parsed `town sql` command; returns the exit code."""
    if args.jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {args.jobs}")
    sources, sql = split_sources(args.args)
    with db.connect(sources, progress=True, jobs=args.jobs, allow_invalid=args.allow_invalid) as con:
        unverified = db.unverified_files(con)
        if unverified is None:
            print("town sql: warning: this database predates verification on load; its traces may not verify",
                  file=sys.stderr)  # fmt: skip
        elif unverified:
            print(f"town sql: warning: {len(unverified)} trace file(s) failed verification and are included,"
                  f" first {unverified[0][0]} ({unverified[0][1]}); filter on runs.verified or see unverified_traces",
                  file=sys.stderr)  # fmt: skip
        if sql is None:
            print(_describe(con, args.format))
        else:
            columns, rows = db.run_query(con, sql)
            if columns:
                print(render(columns, rows, args.format))
    return EXIT_OK


def db_main(argv: Sequence[str] | None = None) -> int:
    """Standalone `town db build|export ...`."""
    parser = Parser(prog="town db", description="Build or export the DuckDB audit database.")
    add_db_arguments(parser)
    return run_guarded(run_db, parser.parse_args(argv), "town db")


def sql_main(argv: Sequence[str] | None = None) -> int:
    """Standalone `town sql PATH... [QUERY]`."""
    parser = Parser(prog="town sql", description="Query traces or an audit database in SQL.")
    add_sql_arguments(parser)
    return run_guarded(run_sql, parser.parse_args(argv), "town sql")


def main(argv: Sequence[str] | None = None) -> int:
    """Standalone `db ...` or `sql ...`, as `town db` and `town sql` run them."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] == "db":
        return db_main(args[1:])
    if args and args[0] == "sql":
        return sql_main(args[1:])
    print("usage: python -m verifier.db_cli {db,sql} ...", file=sys.stderr)
    return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
