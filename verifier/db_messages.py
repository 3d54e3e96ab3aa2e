"""A verified trace loaded from its message bytes, in the verifier's own pass (`verifier.db_load`).

`MessageLoad` is the sink `verifier.scan.check_file` hands every message to as it checks it: route
and step messages go, one JSON object a line, to scratch files that DuckDB's `read_json` reads a
batch at a time (up to `BATCH_BYTES` of JSON, or `batch_rows` messages) with explicit column types
(`verifier.db_schema.ROUTE_JSON`), inside the file's open transaction; `unnest` gives candidates
and checks. The caller commits only if the verifier's report passes the file.

A route whose message repeats an earlier route of the file byte for byte but for its head (`seq`,
`route_id`, `input_id`, `timings`: `verifier.fast_route.split`, on the same `memoisable` terms as
the verifier's memo) is read as its head alone, joined to the first such route (its template):
every field but the head's is the template's, since those bytes are the template's. A trace of
repeated decisions is then parsed once per distinct decision. Anything this path cannot load as the
validated records would (a value DuckDB refuses, a repeated JSON key, a message that no longer
reads) marks the load failed (`MessageLoad.failed`); the caller rolls the file back and loads it
from its validated records.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable

import duckdb
import numpy as np
from pydantic import ValidationError

from schema.constants import FOXGLOVE_SCHEMAS, TOPIC_END, TOPIC_EPISODE, TOPIC_ROUTE, TOPIC_RUN, TOPIC_STEP
from schema.container import DEFAULT_LIMITS, ContainerMessage
from schema.errors import TraceError
from schema.records import Episode, RunHeader
from verifier import fast_route
from verifier.db_schema import (
    CANDIDATES,
    CHECKS,
    EPISODES,
    HEAD_JSON,
    MESSAGE_COLUMNS,
    ROUTE_JSON,
    ROUTES,
    STEP_JSON,
    TEMPLATE,
    Table,
)
from verifier.db_types import BATCH_BYTES, Row, sql_string

# What a value the database cannot hold raises (an integer beyond BIGINT, a lone surrogate).
INSERT_ERRORS = (duckdb.Error, OverflowError, UnicodeError)
# DuckDB's appender converts each value to its column's type as it buffers it; measured faster
# here than a numpy column scan typed from every value (the scan is the fallback for duckdb < 2).
_HAS_APPENDER = hasattr(duckdb.DuckDBPyConnection, "appender")


def insert_rows(con: duckdb.DuckDBPyConnection, table: Table, rows: list[Row]) -> None:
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


def episode_row(sha: str, run_id: str, e: Episode) -> Row:
    """The `episodes` row of one validated episode record."""
    return (
        sha, run_id, e.episode_id, e.seq, e.route_id, e.backend, e.suite, e.task, e.axis, e.cell,
        e.seed, e.initial_state_sha256, e.steps, e.success, e.model_sha256,
        json.dumps(e.backend_config, sort_keys=True), json.dumps(e.perturbation, sort_keys=True),
    )  # fmt: skip


class NotVerbatim(Exception):
    """The message path cannot load this file as its validated records would load."""


# What makes the message path give the file back to the validated path (which then loads it, or
# raises the error that names the problem).
VERBATIM_ERRORS = (*INSERT_ERRORS, OSError, TraceError, ValidationError, NotVerbatim)
# Distinct route bodies one file's load keeps as templates (as many as the verifier's memo).
TEMPLATES = 1024


def read_json(path: str, columns: tuple[tuple[str, str], ...]) -> str:
    """DuckDB's `read_json` of the JSON-lines file `path` with exactly `columns` (name, type)."""
    spec = ", ".join(f"{sql_string(name)}: {sql_string(kind)}" for name, kind in columns)
    return (f"read_json({sql_string(path)}, format='newline_delimited', auto_detect=false,"
            f" maximum_object_size={2 * DEFAULT_LIMITS.max_message_bytes}, columns={{{spec}}})")  # fmt: skip


def insert_select(table: str, source: str) -> str:
    """INSERT into body table `table` from `source`, a relation with read_json's route (or step) columns."""
    return f"INSERT INTO {table} SELECT {', '.join(MESSAGE_COLUMNS[table])} FROM {source}"


def _route_sources(keep: str, where: str = "") -> tuple[tuple[str, str], ...]:
    """The source of each table a batch of routes fills, over `town_routes` (read_json's columns):
    each route, or each of its candidates `c` or checks `k`, with the columns `keep` of its route."""
    return (
        ("routes", f"(FROM town_routes{where})"),
        ("candidates", f'(SELECT {keep}, "order", town_reversed_order, unnest(candidates) AS c'
                       f" FROM town_routes{where})"),
        ("checks", f"(SELECT {keep}, unnest(checks) AS k FROM town_routes{where})"),
    )  # fmt: skip


FROM_ROUTES = _route_sources("route_id, seq")
_FULL_JSON = (*ROUTE_JSON, (TEMPLATE, "INTEGER"))
_HEAD_NAMES = {name for name, _ in HEAD_JSON if name != TEMPLATE}
_TABLE_COLUMNS = {t.name: [name for name, _ in t.columns] for t in (ROUTES, CANDIDATES, CHECKS)}


def _reads_head(expression: str) -> bool:
    """Whether a column's expression (`MESSAGE_COLUMNS`) reads a field of the route's head."""
    names = set(re.findall(r"[A-Za-z_][A-Za-z_0-9]*", expression))
    if not names & _HEAD_NAMES:
        return False
    if names & ({name for name, _ in ROUTE_JSON} - _HEAD_NAMES):  # never: each column reads the head or not
        raise AssertionError(f"{expression} reads the head and the body of a route")
    return True


def _template_sql(table: str) -> tuple[str, str]:
    """(the SELECT of `table`'s template rows: every column but the head's, by template number, from
    the templates of `town_routes`; the SELECT of a repeat's rows from its head `h` and template `t`)."""
    pairs = list(zip(_TABLE_COLUMNS[table], MESSAGE_COLUMNS[table], strict=True))
    body = [(c, e) for c, e in pairs if e != "?" and not _reads_head(e)]
    source = dict(_route_sources(TEMPLATE, f" WHERE {TEMPLATE} NOT NULL"))[table]
    columns = ", ".join(f'{e} AS "{c}"' for c, e in body)
    template = f"SELECT {TEMPLATE}, {columns} FROM {source}"
    repeat = ", ".join(e if e == "?" or _reads_head(e) else f't."{c}"' for c, e in pairs)
    return template, f"SELECT {repeat} FROM town_heads h JOIN town_templates_{table} t USING ({TEMPLATE})"


_TEMPLATE_SQL = {table: _template_sql(table) for table, _ in FROM_ROUTES}


def _one_line(data: bytes) -> bytes:
    # A raw line feed in valid JSON can only be whitespace between tokens (one in a string is
    # escaped): a space keeps the message on one line.
    return data.replace(b"\n", b" ") if b"\n" in data else data


class _JsonLines:
    """Messages gathered for read_json as newline-delimited JSON in a scratch file."""

    def __init__(self, path: str) -> None:
        self.path = path
        # Each message, then a line feed (written as they are: no joined copy).
        self.parts: list[bytes] = []

    def add(self, data: bytes) -> None:
        self.parts.append(data)
        self.parts.append(b"\n")

    def __len__(self) -> int:
        return len(self.parts) // 2

    def write(self) -> str:
        """Write the messages gathered to the file, one a line, and forget them; returns its path."""
        with open(self.path, "wb", buffering=1 << 20) as handle:
            handle.writelines(self.parts)
        self.parts = []
        return self.path


class MessageLoad:
    """One verified file loaded from its message bytes: the sink of `check_file`'s pass over it.

    Call `finish` once the verifier passed the file; `failed` holds what stopped the load early.
    """

    def __init__(self, con: duckdb.DuckDBPyConnection, sha: str, folder: str, batch_rows: int,
                 on_routes: Callable[[int], object]) -> None:  # fmt: skip
        self.con, self.sha, self.batch_rows, self.on_routes = con, sha, batch_rows, on_routes
        self.header: RunHeader | None = None
        self.failed: BaseException | None = None
        self.routes = _JsonLines(os.path.join(folder, "routes.ndjson"))
        self.heads = _JsonLines(os.path.join(folder, "heads.ndjson"))
        self.steps = _JsonLines(os.path.join(folder, "steps.ndjson"))
        self.episodes: list[Row] = []
        self.episode_ids: set[str] = set()
        # `fast_route.split` key of a route body -> its template number (the first route with that body),
        # and how many of them are not yet in the `town_templates_*` tables.
        self.templates: dict[bytes, int] = {}
        self.new_templates = 0
        self.counts = {"routes": 0, "steps": 0, "episodes": 0, "rows": 0, "records": 0}
        # Messages and JSON bytes gathered since the last flush.
        self.pending = self.size = 0

    def __call__(self, message: ContainerMessage, split: fast_route.Split | None = None) -> None:
        """Take one message (the verifier's sink; `split`: the route message's `fast_route.split`, if
        the verifier cut it); a failure is kept in `failed`, never raised."""
        if self.failed is not None:
            return
        try:
            self._add(message, split)
            if self.pending >= self.batch_rows or self.size >= BATCH_BYTES:
                self.flush()
        except VERBATIM_ERRORS as err:
            self.failed = err
            self.routes.parts, self.heads.parts, self.steps.parts = [], [], []

    def _add(self, message: ContainerMessage, split: fast_route.Split | None) -> None:
        topic, data = message.topic, message.data
        if topic in FOXGLOVE_SCHEMAS:
            return  # optional Foxglove channels: for viewers, not the audit
        if topic == TOPIC_ROUTE:
            self._route(data, split)
        elif topic == TOPIC_STEP:
            self.steps.add(_one_line(data))
        elif topic == TOPIC_EPISODE:
            episode = Episode.model_validate_json(data, strict=True)
            if episode.episode_id in self.episode_ids:
                raise NotVerbatim(f"episode {episode.episode_id} repeats")
            if self.header is None:
                raise NotVerbatim("no run header first")
            self.episode_ids.add(episode.episode_id)
            self.episodes.append(episode_row(self.sha, self.header.run_id, episode))
        elif topic == TOPIC_RUN and message.position == 0:
            self.header = RunHeader.model_validate_json(data, strict=True)
        elif topic != TOPIC_END or self.header is None:
            raise NotVerbatim(f"record {message.position} on {topic}")
        if self.header is None:
            raise NotVerbatim("no run header first")
        self.pending += 1
        self.size += len(data)

    def _route(self, data: bytes, split: fast_route.Split | None) -> None:
        cut = split or fast_route.split(data)
        if cut is None:
            self.routes.add(_one_line(data))
            return
        number = self.templates.get(cut.key)
        if number is not None:  # the bytes of an earlier route but for the head: read the head alone
            self.heads.add(b'{"%s":%d,%s' % (TEMPLATE.encode(), number, _one_line(cut.head)[1:]))
            self.size -= len(data) - len(cut.head)
        elif len(self.templates) < TEMPLATES and fast_route.memoisable(cut.key):
            number = self.templates[cut.key] = len(self.templates)
            self.new_templates += 1
            self.routes.add(b'{"%s":%d,%s' % (TEMPLATE.encode(), number, _one_line(data)[1:]))
        else:
            self.routes.add(_one_line(data))

    def flush(self) -> None:
        """Insert the messages gathered."""
        con, counts = self.con, self.counts
        assert self.header is not None
        key = (self.sha, self.header.run_id)
        if self.routes.parts:
            n = len(self.routes)
            con.execute('CREATE TEMP TABLE town_routes AS SELECT *, list_reverse("order") AS town_reversed_order'
                        f" FROM {read_json(self.routes.write(), _FULL_JSON)}")  # fmt: skip
            try:
                self._insert_routes(key, n)
                if self.new_templates:  # the templates of later repeats: kept to the end of the file
                    first = len(self.templates) == self.new_templates
                    for table, (template, _) in _TEMPLATE_SQL.items():
                        into = "CREATE TEMP TABLE {} AS" if first else "INSERT INTO {}"
                        con.execute(f"{into.format(f'town_templates_{table}')} {template}")
                    self.new_templates = 0
            finally:
                con.execute("DROP TABLE IF EXISTS town_routes")
        if self.heads.parts:
            n = len(self.heads)
            con.execute(f"CREATE TEMP TABLE town_heads AS FROM {read_json(self.heads.write(), HEAD_JSON)}")
            try:
                for table, (_, repeat) in _TEMPLATE_SQL.items():
                    inserted = _inserted(con.execute(f"INSERT INTO {table} {repeat}", key))
                    if table == "routes" and inserted != n:  # never: every repeat has its template
                        raise NotVerbatim(f"{n} route heads gave {inserted} routes")
                    counts["rows"] += inserted
                counts["routes"] += n
                self.on_routes(n)
            finally:
                con.execute("DROP TABLE IF EXISTS town_heads")
        if self.steps.parts:
            n = len(self.steps)
            source = read_json(self.steps.write(), STEP_JSON)
            counts["rows"] += _inserted(con.execute(insert_select("steps", source), key))
            counts["steps"] += n
        if self.episodes:
            insert_rows(con, EPISODES, self.episodes)
            counts["rows"] += len(self.episodes)
            counts["episodes"] += len(self.episodes)
            self.episodes = []
        counts["records"] += self.pending
        self.pending = self.size = 0

    def _insert_routes(self, key: tuple[str, str], n: int) -> None:
        """Insert the `n` routes of `town_routes` into routes, candidates and checks."""
        for table, source in FROM_ROUTES:
            inserted = _inserted(self.con.execute(insert_select(table, source), key))
            if table == "routes" and inserted != n:  # never: every repeat has its template
                raise NotVerbatim(f"{n} route messages gave {inserted} routes")
            self.counts["rows"] += inserted
        self.counts["routes"] += n
        self.on_routes(n)

    def finish(self) -> RunHeader:
        """Insert what is left once the whole file was read; raises what stopped the load, if anything."""
        if self.failed is not None:
            raise self.failed
        if self.header is None:
            raise NotVerbatim("no run header")
        self.flush()
        for table in _TEMPLATE_SQL:
            self.con.execute(f"DROP TABLE IF EXISTS town_templates_{table}")
        return self.header


def _inserted(cursor: duckdb.DuckDBPyConnection) -> int:
    """The row count an INSERT reports."""
    found = cursor.fetchone()
    return int(found[0]) if found else 0
