"""`town trace recover`: a cut trace rewritten into a complete one that holds every complete record."""

from __future__ import annotations

from pathlib import Path

import pytest

from schema.errors import TraceError, UsageError
from schema.io import TraceWriter, iter_trace, read_trace
from schema.records import Route
from schema.recover import RecoveryRefusedError, recover_trace
from tests.schema.test_records import make_header, make_route
from town_cli.main import main
from verifier.scan import check_file


@pytest.fixture()
def trace(tmp_path: Path) -> Path:
    path = tmp_path / "full.mcap"
    with TraceWriter(path, make_header(), compact=False) as writer:
        for i in range(40):
            writer.write(make_route(route_id=f"run-2024-05-01-libero-{i + 1:06d}", input_id=f"in-{i}"))
    return path


def _readable_routes(path: Path) -> list[Route]:
    routes = []
    try:
        for record in iter_trace(path):
            if isinstance(record, Route):
                routes.append(record)
    except TraceError:
        pass
    return routes


@pytest.mark.parametrize("fraction", [0.3, 0.45, 0.7, 0.95])
def test_a_cut_trace_recovers_every_complete_route(trace: Path, tmp_path: Path, fraction: float) -> None:
    data = trace.read_bytes()
    # Cut inside the data section (the summary after it repeats the ~30 kB of schemas).
    summary_start = int.from_bytes(data[-8 - 20 : -8 - 12], "little")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(summary_start * fraction)])
    survivors = _readable_routes(cut)
    assert 0 < len(survivors) < 40
    result = recover_trace(cut, tmp_path / "recovered.mcap")
    assert result.damage is not None and "cut" in result.damage
    recovered = read_trace(tmp_path / "recovered.mcap")  # complete: read_trace raises otherwise
    assert [r.model_dump() for r in recovered.routes] == [r.model_dump() for r in survivors]
    assert recovered.end.routes == len(survivors)
    # Structurally whole (the hand-built routes need not keep the routing contract, so only S1 is asked).
    report = check_file(tmp_path / "recovered.mcap")
    assert report.error is None and report.tallies["S1"].violations == 0 and report.routes == len(survivors)
    assert cut.read_bytes() == data[: int(summary_start * fraction)]  # the damaged input is only read


def test_a_complete_trace_is_left_alone(trace: Path, tmp_path: Path) -> None:
    result = recover_trace(trace, tmp_path / "out.mcap")
    assert (result.out, result.damage, result.routes) == (None, None, 40)
    assert not (tmp_path / "out.mcap").exists()


def test_a_trace_without_a_readable_header_cannot_be_recovered(trace: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(trace.read_bytes()[:12])
    with pytest.raises(TraceError):
        recover_trace(cut, tmp_path / "out.mcap")


def test_recover_refuses_to_overwrite(trace: Path, tmp_path: Path) -> None:
    (tmp_path / "out.mcap").write_bytes(b"keep")
    with pytest.raises(UsageError, match="exists"):
        recover_trace(trace, tmp_path / "out.mcap")
    with pytest.raises(UsageError, match="another file"):
        recover_trace(trace, trace)


def test_cli_exit_codes(trace: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cut = tmp_path / "cut.mcap"
    data = trace.read_bytes()
    cut.write_bytes(data[: int.from_bytes(data[-8 - 20 : -8 - 12], "little") // 2])
    assert main(["trace", "recover", str(cut)]) == 0
    assert (tmp_path / "cut.recovered.mcap").exists()
    assert "recovered" in capsys.readouterr().out
    assert main(["trace", "recover", str(cut)]) == 3  # the output now exists
    (tmp_path / "header_only.mcap").write_bytes(trace.read_bytes()[:12])
    assert main(["trace", "recover", str(tmp_path / "header_only.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "header_only.mcap" in err[-1]
    assert main(["trace", "recover", str(tmp_path / "missing.mcap")]) == 3


# ---------------------------------------------------------------------------------------------
# A seq gap before the cut (records removed from a killed run's journal): never restamped away
# ---------------------------------------------------------------------------------------------


def _gap_then_cut(trace: Path, tmp_path: Path, removed: int = 10) -> Path:
    """`trace` with route `removed` cut out and nothing renumbered (its `seq` jumps), then cut near its end."""
    from tests.verifier import forge

    forged = forge.load(trace)
    del forged.messages[forged.routes()[removed]]
    gap = forge.write(forged, tmp_path / "gap.mcap", sealed=False)
    data = gap.read_bytes()
    cut = tmp_path / "gap-cut.mcap"
    cut.write_bytes(data[: int(int.from_bytes(data[-8 - 20 : -8 - 12], "little") * 0.9)])
    assert 20 < len(_readable_routes(cut)) < 39  # the gap is before the cut
    return cut


def test_a_seq_gap_before_the_cut_is_refused_without_salvage(trace: Path, tmp_path: Path) -> None:
    cut = _gap_then_cut(trace, tmp_path)
    with pytest.raises(RecoveryRefusedError, match=r"seq 12 where record 11 belongs.*--salvage"):
        recover_trace(cut, tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()


def test_salvage_keeps_only_the_records_before_a_seq_gap(trace: Path, tmp_path: Path) -> None:
    cut = _gap_then_cut(trace, tmp_path)
    out = tmp_path / "out.mcap"
    result = recover_trace(cut, out, salvage=True)
    assert (result.mode, result.seq_gap, result.routes) == ("salvaged", True, 10)
    assert result.damage is not None and "seq 12 where record 11 belongs" in result.damage
    recovered = read_trace(out)
    assert [r.route_id for r in recovered.routes] == [f"run-2024-05-01-libero-{i + 1:06d}" for i in range(10)]
    assert [r.seq for r in recovered.routes] == list(range(1, 11)) and recovered.end.recovery == "salvaged"
    report = check_file(out)
    assert report.error is None and report.tallies["S1"].violations == 0
    assert any("salvaged" in o.reason and "damaged inside" in o.reason for o in report.tallies["S1"].offenders)


def test_cli_reports_a_seq_gap(trace: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cut = _gap_then_cut(trace, tmp_path)
    out = tmp_path / "out.mcap"
    assert main(["trace", "recover", str(cut), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "gap-cut.mcap" in err[-1] and "seq 12 where record 11 belongs" in err[-1] and not out.exists()
    assert main(["trace", "recover", str(cut), "--out", str(out), "--salvage"]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("salvaged 10 routes") and "dropped from (a seq gap)" in printed
