"""The audit database's message path: a verified trace loaded from its message bytes through DuckDB's
`read_json` holds exactly the rows its validated records give (`verifier.db_load._load_records`).

Every honest trace, and traces whose messages are written the way a hand-made or foreign writer
might (defaults left out, pretty-printed JSON over several lines, a repeated key, unicode and
control characters, a value beyond BIGINT), are built both ways and compared column by column.
Whatever the message path cannot load as the records would goes back to the records path in the
same file's transaction: nothing of the first attempt stays, no scratch file stays.
"""

from __future__ import annotations

import copy
import json
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import duckdb
import pytest

from schema.constants import TOPIC_ROUTE, TOPIC_STEP
from schema.hashing import sha256_file
from schema.io import TraceWriter
from tests.verifier.conftest import Traces
from tests.verifier.tamper import Message, read_messages, write_messages
from town_core.interface import TownInterface
from verifier import db, db_load, db_messages
from verifier.scan import check_file

Dump = dict[str, list[str]]
# Columns that say when and how fast a file was loaded, not what it holds.
_WHEN = ("loaded_unix_ns", "load_seconds")


def dump(database: Path) -> Dump:
    """Every row of every table (without the load times), each as its repr, sorted."""
    found = {}
    for t in db.TABLES:
        columns = ", ".join(c for c, _ in t.columns if c not in _WHEN)
        found[t.name] = sorted(map(repr, db.query(database, f"SELECT {columns} FROM {t.name}")[1]))
    return found


class Paths:
    """Which path loaded each file of a build (a spy on the records path)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.records: list[Path] = []
        original = db_load._load_records

        def spy(con: duckdb.DuckDBPyConnection, path: Path, *args: Any, **kwargs: Any) -> Any:
            self.records.append(Path(path))
            return original(con, path, *args, **kwargs)

        monkeypatch.setattr(db_load, "_load_records", spy)


def both_ways(sources: list[Path], folder: Path, monkeypatch: pytest.MonkeyPatch, **build: Any) -> tuple[Dump, Dump]:
    """The database of `sources` built from message bytes, and built from validated records only."""
    fast, slow = folder / "messages.duckdb", folder / "records.duckdb"
    db.build(sources, fast, progress=False, **build)
    with monkeypatch.context() as m:
        m.setattr(db_load, "FROM_MESSAGES", False)
        db.build(sources, slow, progress=False, **build)
    return dump(fast), dump(slow)


def rewritten(src: Path, dst: Path, change: Callable[[Message], bytes | None]) -> Path:
    """`src` with each message's bytes replaced by `change(message)` (None: kept as it was)."""
    messages = []
    for message in read_messages(src):
        data = change(message)
        messages.append(message if data is None else message._replace(data=data))
    return write_messages(dst, messages)


def compact(value: Any) -> bytes:
    return json.dumps(value, ensure_ascii=False, separators=(",", ":")).encode("utf-8")


def verified(path: Path) -> Path:
    report = check_file(path)
    assert report.exit_code == 0, report.error or {k: t.offenders for k, t in report.tallies.items() if t.violations}
    return path


# ---------------------------------------------------------------------------------------------
# The same rows either way
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch_rows", [db.BATCH_ROWS, 7], ids=["one-batch", "batches-of-7"])
def test_honest_traces_load_the_same_rows_either_way(traces: Traces, tmp_path: Path, batch_rows: int,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    sources = [traces.strict, traces.paper, traces.task_prior, traces.episode]
    spy = Paths(monkeypatch)
    fast, slow = both_ways(sources, tmp_path, monkeypatch, batch_rows=batch_rows)
    assert spy.records == sources  # only the records-only build used the records path
    assert fast == slow
    assert all(fast[t] for t in ("routes", "candidates", "checks", "episodes", "steps"))


def test_a_file_loaded_with_allow_invalid_takes_the_records_path(traces: Traces, tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    from tests.verifier.tamper import duplicate_route

    doubled = duplicate_route(traces.strict, tmp_path / "doubled.mcap", 5)
    spy = Paths(monkeypatch)
    db.build([traces.paper, doubled.path], tmp_path / "a.duckdb", progress=False, allow_invalid=True)
    assert spy.records == [doubled.path]


def _without_defaults(message: Message) -> bytes | None:
    """The message without the fields whose model default is not null, where they hold that default."""
    if not isinstance(message.data, dict):
        return None
    d = copy.deepcopy(message.data)
    if message.topic == TOPIC_ROUTE:
        d["timings"] = {}
        d.pop("appended_text", None)
        if not d["task"]["issues"]:
            del d["task"]["issues"]
    elif message.topic == TOPIC_STEP:
        assert d["proprio"] == []
        del d["proprio"], d["timestamp"]
    else:
        return None
    return compact(d)


def _pretty(message: Message) -> bytes | None:
    """Every message as indented JSON, over many lines."""
    return json.dumps(message.data, indent=1).encode("utf-8") if isinstance(message.data, dict) else None


@pytest.mark.parametrize("change", [_without_defaults, _pretty], ids=["defaults-left-out", "pretty-printed"])
def test_messages_other_writers_might_write(change: Callable[[Message], bytes | None], traces: Traces,
                                            tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    odd = verified(rewritten(traces.episode, tmp_path / "odd.mcap", change))
    spy = Paths(monkeypatch)
    fast, slow = both_ways([odd], tmp_path, monkeypatch)
    assert spy.records == [odd]  # the records-only build's: the other loaded the messages
    assert fast == slow
    # What the honest trace holds, but for the timings the first change set to their default.
    honest = tmp_path / "honest.duckdb"
    db.build([traces.episode], honest, progress=False)
    same = {t.name: [c for c, _ in t.columns if c not in ("file_sha256", "path", *_WHEN) and not c.endswith("_ns")]
            for t in db.TABLES}  # fmt: skip
    for t in ("routes", "candidates", "checks", "steps", "episodes"):
        sql = f"SELECT {', '.join(same[t])} FROM {t} ORDER BY ALL"
        assert db.query(tmp_path / "messages.duckdb", sql)[1] == db.query(honest, sql)[1], t


def test_unicode_and_control_characters(town: Callable[..., TownInterface], tmp_path: Path,
                                        monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    interface = town(run_id="unicode")
    path = tmp_path / "unicode.mcap"
    texts = ["put the bowl on the plate caf\u00e9 \u4e2d\u6587 \U0001f600", 'put the "mug" on the \\ plate\t',
             "put the bowl\u0000on the plate", "place the cup\u2028on the shelf\r\n"]  # fmt: skip
    with TraceWriter(path, interface.header) as writer:
        for text in texts:
            writer.write(interface.resolve(text).route)
    fast, slow = both_ways([verified(path)], tmp_path, monkeypatch)
    assert fast == slow
    instructions = {r[0] for r in db.query(tmp_path / "messages.duckdb", "SELECT instruction FROM routes")[1]}
    assert instructions == set(texts)


# ---------------------------------------------------------------------------------------------
# What the message path gives back to the records path
# ---------------------------------------------------------------------------------------------


def test_a_repeated_key_loads_as_the_validated_record_reads_it(traces: Traces, tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    # pydantic (the verifier, the reader) keeps the last of a repeated key; DuckDB refuses the object.
    def repeat(message: Message) -> bytes | None:
        if message.topic != TOPIC_ROUTE or not isinstance(message.data, dict):
            return None
        return b'{"input_id":"not this one",' + compact(message.data)[1:]

    odd = verified(rewritten(traces.task_prior, tmp_path / "repeated.mcap", repeat))
    spy = Paths(monkeypatch)
    out = tmp_path / "a.duckdb"
    db.build([traces.strict, odd], out, progress=False)
    assert spy.records == [odd]
    expected = sorted(m.data["input_id"] for m in read_messages(traces.task_prior) if m.topic == TOPIC_ROUTE)
    got = db.query(out, "SELECT input_id FROM routes JOIN runs USING (file_sha256) WHERE runs.path LIKE"
                        " '%repeated.mcap' ORDER BY input_id")[1]  # fmt: skip
    assert [g for (g,) in got] == expected and "not this one" not in expected


def test_a_value_beyond_bigint_fails_as_before(traces: Traces, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def huge(message: Message) -> bytes | None:
        if message.topic != TOPIC_ROUTE or not isinstance(message.data, dict):
            return None
        d = copy.deepcopy(message.data)
        d["timings"]["parse_ns"] = 2**70
        return compact(d)

    # The record models bound every integer by its column (schema 1.5): the verifier refuses the file itself.
    odd = rewritten(traces.task_prior, tmp_path / "huge.mcap", huge)
    assert check_file(odd).exit_code == 2
    errors = []
    for from_messages in (True, False):
        monkeypatch.setattr(db_load, "FROM_MESSAGES", from_messages)
        out = tmp_path / f"{from_messages}.duckdb"
        with pytest.raises(db.LoadError) as caught:
            db.build([traces.strict, odd], out, progress=False)
        errors.append(str(caught.value))
        assert db.query(out, "SELECT path FROM runs")[1] == [(str(traces.strict.resolve()),)]
    assert errors[0] == errors[1] and "parse_ns" in errors[0]


def test_a_failure_halfway_leaves_nothing_of_the_first_attempt(traces: Traces, tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    honest = tmp_path / "honest.duckdb"
    db.build([traces.episode], honest, progress=False)
    flushes = []
    original = db_messages.MessageLoad.flush

    def second_flush_fails(self: db_messages.MessageLoad) -> None:
        original(self)  # rows of the first batches are in the file's transaction by now
        flushes.append(1)
        if len(flushes) == 2:
            raise duckdb.InvalidInputException("injected")

    monkeypatch.setattr(db_messages.MessageLoad, "flush", second_flush_fails)
    monkeypatch.setattr(db, "BATCH_ROWS", 5)  # what `connect` batches by
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "scratch"))
    (tmp_path / "scratch").mkdir()
    spy = Paths(monkeypatch)
    with db.connect([traces.episode]) as con:  # in memory: scratch files in the temporary folder
        columns = {t.name: ", ".join(c for c, _ in t.columns if c not in _WHEN) for t in db.TABLES}
        got = {t: sorted(map(repr, db.run_query(con, f"SELECT {c} FROM {t}")[1])) for t, c in columns.items()}
    assert spy.records == [traces.episode] and len(flushes) == 2
    assert got == dump(honest)
    assert list((tmp_path / "scratch").iterdir()) == []


def test_a_file_that_fails_both_ways_leaves_nothing(traces: Traces, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    messages, records = db_load._load_messages, db_load._load_records

    def messages_then_fail(con: duckdb.DuckDBPyConnection, path: Path, *args: Any) -> Any:
        counts = messages(con, path, *args)  # every row of the file is in its transaction by now
        if path == traces.episode:
            raise duckdb.InvalidInputException("injected")
        return counts

    def records_fail(con: duckdb.DuckDBPyConnection, path: Path, *args: Any) -> Any:
        if path == traces.episode:
            raise db.LoadError(str(path), "record 3", "injected")
        return records(con, path, *args)

    monkeypatch.setattr(db_load, "_load_messages", messages_then_fail)
    monkeypatch.setattr(db_load, "_load_records", records_fail)
    out = tmp_path / "a.duckdb"
    with pytest.raises(db.LoadError, match="record 3: injected") as caught:
        db.build([traces.task_prior, traces.episode], out, progress=False)
    assert [Path(f.path) for f in caught.value.committed] == [traces.task_prior]
    kept = [(sha256_file(traces.task_prior),)]
    for t in db.TABLES:  # the earlier file is kept, nothing of the failed one
        assert db.query(out, f"SELECT DISTINCT file_sha256 FROM {t.name}")[1] in (kept, []), t.name
    assert [p.name for p in tmp_path.iterdir()] == ["a.duckdb"]  # no scratch file, no staged copy


def test_the_load_settings_do_not_outlive_the_load(traces: Traces) -> None:
    names = list(db_load.LOAD_SETTINGS)
    query = "SELECT " + ", ".join(f"current_setting('{n}')" for n in names)
    fresh = duckdb.connect()
    try:
        defaults = fresh.execute(query).fetchone()
    finally:
        fresh.close()
    with db.connect([traces.task_prior]) as con:  # loaded in memory, then handed to the caller's SQL
        assert con.execute(query).fetchone() == defaults


# ---------------------------------------------------------------------------------------------
# Repeated decisions: read as their heads, joined to the first route with the same bytes
# ---------------------------------------------------------------------------------------------


class Heads:
    """How many route messages each flush of a build read whole and as heads alone (a spy)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.whole: list[int] = []
        self.heads: list[int] = []
        original = db_messages.MessageLoad.flush

        def spy(load: db_messages.MessageLoad) -> None:
            self.whole.append(len(load.routes))
            self.heads.append(len(load.heads))
            original(load)

        monkeypatch.setattr(db_messages.MessageLoad, "flush", spy)


def _repeated_decisions(town: Callable[..., TownInterface], path: Path, run_id: str, rounds: int = 4) -> Path:
    """A trace that resolves the same five instructions `rounds` times: equal bodies, their own heads."""
    from tests.verifier.conftest import libero_instructions

    interface = town(run_id=run_id)
    with TraceWriter(path, interface.header) as writer:
        for _ in range(rounds):
            for text in libero_instructions()[:5]:
                writer.write(interface.resolve(text).route)
    return verified(path)


@pytest.mark.parametrize("batch_rows", [db.BATCH_ROWS, 3], ids=["one-batch", "batches-of-3"])
def test_repeated_decisions_are_parsed_once_and_load_the_same_rows(
    town: Callable[..., TownInterface], tmp_path: Path, batch_rows: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = _repeated_decisions(town, tmp_path / "repeats.mcap", "repeats")
    heads = Heads(monkeypatch)
    fast, slow = both_ways([path], tmp_path, monkeypatch, batch_rows=batch_rows)
    assert sum(heads.whole) == 5 and sum(heads.heads) == 15  # the first round whole, the rest as heads
    assert fast == slow
    # Every repeat keeps its own head: ids, seq and timings differ route by route.
    found = db.query(tmp_path / "messages.duckdb", "SELECT count(DISTINCT route_id), count(DISTINCT seq),"
                     " count(DISTINCT (instruction, parse_ns, encode_ns)) FROM routes")[1]  # fmt: skip
    assert found == [(20, 20, 20)]


def test_a_body_the_memo_may_not_key_is_read_whole(town: Callable[..., TownInterface], tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    # A \u escape of a printable character could spell a head key: such a body is never a template.
    def escaped(message: Message) -> bytes | None:
        if message.topic != TOPIC_ROUTE or not isinstance(message.data, dict):
            return None
        data = compact(message.data)
        return data.replace(b'"label":', b'"l\\u0061bel":', 1)

    odd = verified(rewritten(_repeated_decisions(town, tmp_path / "repeats.mcap", "escaped"), tmp_path / "odd.mcap",
                             escaped))  # fmt: skip
    heads = Heads(monkeypatch)
    spy = Paths(monkeypatch)
    fast, slow = both_ways([odd], tmp_path, monkeypatch)
    assert spy.records == [odd]  # the records-only build's
    assert sum(heads.whole) == 20 and sum(heads.heads) == 0
    assert fast == slow


def test_a_file_given_back_leaves_no_template_behind(town: Callable[..., TownInterface], tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    first = _repeated_decisions(town, tmp_path / "first.mcap", "first")
    second = _repeated_decisions(town, tmp_path / "second.mcap", "second")
    expected = tmp_path / "expected.duckdb"
    db.build([first, second], expected, progress=False)
    original = db_messages.MessageLoad.flush
    failed = []

    def the_first_fails(load: db_messages.MessageLoad) -> None:
        original(load)  # its templates and repeats are in the file's transaction by now
        assert load.header is not None
        if load.header.run_id == "first" and not failed:
            failed.append(load.counts["routes"])
            raise duckdb.InvalidInputException("injected")

    monkeypatch.setattr(db_messages.MessageLoad, "flush", the_first_fails)
    heads = Heads(monkeypatch)
    spy = Paths(monkeypatch)
    out = tmp_path / "a.duckdb"
    db.build([first, second], out, progress=False)
    assert failed == [20] and spy.records == [first]  # the second file read its repeats as heads again
    assert heads.heads == [15, 15]
    assert dump(out) == dump(expected)


def test_a_repeat_takes_exactly_the_head_fields_from_its_own_message() -> None:
    from verifier import fast_route

    taken = {name for name, _ in db.HEAD_JSON} - {db.TEMPLATE}
    assert taken == set(fast_route.HEAD_FIELDS) - {"kind"}  # kind is no column
    assert db.TEMPLATE not in {name for name, _ in db.ROUTE_JSON}
