"""`town report PATH... --out DIR`: the audit report (Markdown, HTML, plots)."""

from __future__ import annotations

import argparse
from pathlib import Path

from schema.cli_support import EXIT_OK
from schema.errors import UsageError


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `town report`."""
    p.add_argument("paths", nargs="+", help="trace files or folders, or one .duckdb audit database")
    p.add_argument("--out", required=True, help="folder for report.md, report.html and the PNG plots")
    p.add_argument("--force", action="store_true", help="replace --out if it exists and is not empty")
    p.add_argument("--allow-invalid", action="store_true",
                   help="include traces the verifier rejects, named first (default: refuse, exit 2)")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    """Write the report; names the files written."""
    from verifier.audit_report import write_report
    from verifier.db import AuditDatabaseError, is_database

    for raw in args.paths:
        if not Path(raw).exists():
            raise UsageError(f"{raw}: no such file or folder")
        # A file named as a database is read as one, or refused as `town sql` refuses it (not as a trace).
        if raw.endswith(".duckdb") and Path(raw).is_file() and not is_database(raw):
            raise AuditDatabaseError(raw, "not a DuckDB database")
    written = write_report(args.paths, Path(args.out), force=args.force, allow_invalid=args.allow_invalid)
    print(f"wrote {len(written)} files to {args.out}: {', '.join(p.name for p in written)}")
    return EXIT_OK
