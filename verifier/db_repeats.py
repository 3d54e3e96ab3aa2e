"""One identity, loaded once: a file repeating another loaded file's episode or route of one run.

`town verify` checks each file alone, and the database keys its rows by the file's SHA-256, so a
second file of one run (an edited copy with the same routes, or a second run of one plan, whose run
id derives from the plan) would count the same episodes twice. Before a file's transaction commits,
`repeated_identity` looks for an episode `(run_id, episode_id)` or a route `(run_id, route_id)` of
the file that an already loaded file holds. The loader then refuses the file (`RejectedTraceError`,
exit 2; nothing of it is loaded, every earlier file stays), or, when invalid traces are allowed,
loads it flagged unverified (`flag_unverified`: `runs.verified = false`, a "loader:" finding naming
the other file), so that the statistics' one-episode-per-arm-and-state view prefers the first.

The check costs one query on `runs` for a file whose run id no other loaded file has (the usual case).
"""

from __future__ import annotations

import dataclasses

import duckdb

from verifier.db_types import Counts, LoadedFile, RejectedTraceError

# What to do about a repeat, said in the refusal.
_HOW = ("two runs of one plan (run ids derive from the plan), or a copy with other bytes: load them into separate "
        "databases (--allow-invalid loads it, flagged unverified)")  # fmt: skip

_EPISODE = """
SELECT e.episode_id, u.path FROM episodes e
JOIN episodes o ON o.run_id = e.run_id AND o.episode_id = e.episode_id AND o.file_sha256 <> e.file_sha256
JOIN runs u ON u.file_sha256 = o.file_sha256
WHERE e.file_sha256 = ? AND o.file_sha256 IN (SELECT file_sha256 FROM runs WHERE run_id = ? AND file_sha256 <> ?)
ORDER BY e.seq, u.path LIMIT 1"""
_ROUTE = """
SELECT r.route_id, u.path FROM routes r
JOIN routes o ON o.run_id = r.run_id AND o.route_id = r.route_id AND o.file_sha256 <> r.file_sha256
JOIN runs u ON u.file_sha256 = o.file_sha256
WHERE r.file_sha256 = ? AND o.file_sha256 IN (SELECT file_sha256 FROM runs WHERE run_id = ? AND file_sha256 <> ?)
ORDER BY r.seq, u.path LIMIT 1"""


def repeated_identity(con: duckdb.DuckDBPyConnection, sha: str) -> tuple[str, str] | None:
    """(where, problem) when the file `sha` (its rows inserted, not yet committed) holds an episode or a route
    of its run that another loaded file holds; None otherwise."""
    row = con.execute("SELECT run_id FROM runs WHERE file_sha256 = ?", [sha]).fetchone()
    if row is None:
        return None
    run_id = row[0]
    other = con.execute("SELECT 1 FROM runs WHERE run_id = ? AND file_sha256 <> ? LIMIT 1", [run_id, sha])
    if other.fetchone() is None:
        return None
    for kind, sql in (("episode", _EPISODE), ("route", _ROUTE)):
        found = con.execute(sql, [sha, run_id, sha]).fetchone()
        if found is not None:
            identity, other = found
            return (f"{kind} {identity}", f"repeats {kind} {identity} of run {run_id}, already loaded from {other}: "
                    f"{_HOW}")  # fmt: skip
    return None


def flag_unverified(con: duckdb.DuckDBPyConnection, sha: str, where: str, problem: str) -> None:
    """Mark the file `sha` unverified, with the repeat as one more violation among its loader's findings."""
    route_id = where.split(" ", 1)[1] if where.startswith("route ") else None
    con.execute("UPDATE runs SET verified = false, violations = violations + 1 WHERE file_sha256 = ?", [sha])
    reason = f"loader: {where} {problem}"
    con.execute("INSERT INTO verify_findings SELECT ?, coalesce(max(position) + 1, 0), 'S1', ?, false, ? "
                "FROM verify_findings WHERE file_sha256 = ?", [sha, route_id, reason, sha])  # fmt: skip


def checked_counts(con: duckdb.DuckDBPyConnection, path: str, sha: str, counts: Counts, allow_invalid: bool,
                   committed: tuple[LoadedFile, ...] = ()) -> Counts:  # fmt: skip
    """Before the file `sha` at `path` commits: refuse it (`RejectedTraceError`, naming the files `committed`
    before it) or, with `allow_invalid`, flag it unverified, if it repeats an identity of another loaded file.
    The file's `counts`, unverified when it was flagged."""
    found = repeated_identity(con, sha)
    if found is None:
        return counts
    if not allow_invalid:
        raise RejectedTraceError(path, *found, committed)
    flag_unverified(con, sha, *found)
    return dataclasses.replace(counts, verified=False, violations=counts.violations + 1)
