"""The audit database's format facts, errors and results (`verifier.db` re-exports them)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TypeAlias

from schema.errors import DataError, UsageError

StrPath: TypeAlias = str | os.PathLike[str]
Source: TypeAlias = StrPath | Sequence[StrPath]
Row: TypeAlias = tuple[Any, ...]

# Rows (all tables together) gathered before one bulk insert: large enough that the per-insert
# cost vanishes, small enough that a batch stays a few tens of MB.
BATCH_ROWS = 50_000
# JSON bytes of the route (or step) messages of a verified file read by one read_json (a route is
# about 4 kB): large enough that the per-batch cost vanishes, small enough to stay a few tens of MB.
BATCH_BYTES = 32 << 20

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


def one_line(err: BaseException) -> str:
    """DuckDB's message without its source-context lines ("LINE 1: ..." and the caret)."""
    head = str(err).split("\n\n", 1)[0]
    return " ".join(line.strip() for line in head.splitlines() if line.strip())


def sql_string(text: str) -> str:
    """`text` as an SQL string literal."""
    return "'" + text.replace("'", "''") + "'"


@dataclass(frozen=True)
class Counts:
    """What loading one file inserted, and the verdict it was loaded with."""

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
