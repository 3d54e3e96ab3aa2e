"""Compaction on clean close: the same records in far fewer bytes, and a crash during it loses nothing."""

from __future__ import annotations

from pathlib import Path

import pytest

import schema.compact
from schema.container import Container
from schema.io import TraceWriter, read_trace
from tests.schema.test_records import make_header, make_route
from verifier.scan import check_file

RUN = "run-2024-05-01-libero"


def _write(path: Path, routes: int, *, compact: bool) -> Path:
    with TraceWriter(path, make_header(), compact=compact) as writer:
        for i in range(routes):
            writer.write(make_route(route_id=f"{RUN}-{i + 1:06d}", input_id=f"in-{i}"))
    return path


def _whole(path: Path, routes: int) -> bool:
    """Structurally whole (the hand-built routes need not keep the routing contract: S1 and S2 only)."""
    report = check_file(path)
    return (report.error is None and report.routes == routes and report.tallies["S1"].violations == 0
            and report.tallies["S2"].violations == 0)  # fmt: skip


def _chunks(path: Path) -> int:
    container = Container(path)
    for _ in container.messages():
        pass
    return len(container._chunks)


def test_a_closed_trace_holds_the_journal_s_records_in_fewer_chunks_and_bytes(tmp_path: Path) -> None:
    journal = _write(tmp_path / "journal.mcap", 300, compact=False)
    closed = _write(tmp_path / "closed.mcap", 300, compact=True)
    a, b = read_trace(journal), read_trace(closed)
    assert [r.model_dump() for r in a.routes] == [r.model_dump() for r in b.routes]
    assert (a.end.routes, b.end.routes) == (300, 300)
    assert _chunks(journal) == 302 and _chunks(closed) == 1
    assert closed.stat().st_size * 3 < journal.stat().st_size
    assert _whole(journal, 300) and _whole(closed, 300)


def test_compaction_keeps_every_message_byte_for_byte(tmp_path: Path) -> None:
    journal = _write(tmp_path / "journal.mcap", 40, compact=False)
    before = [(m.topic, m.sequence, m.log_time, m.publish_time, m.data) for m in Container(journal).messages()]
    schema.compact.compact(journal, library="test")
    after = [(m.topic, m.sequence, m.log_time, m.publish_time, m.data) for m in Container(journal).messages()]
    assert after == before


def test_a_failure_during_compaction_leaves_the_complete_journal(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                                                 ) -> None:  # fmt: skip
    def killed(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt  # stands in for the process dying between the rewrite and the rename

    monkeypatch.setattr(schema.compact, "_rewrite", killed)
    path = tmp_path / "run.mcap"
    with pytest.raises(KeyboardInterrupt):
        _write(path, 20, compact=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]  # no temporary left behind
    assert _whole(path, 20) and _chunks(path) == 22
