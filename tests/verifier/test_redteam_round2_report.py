"""Report-integrity holes red-team round 2 found, each closed (a trace that verifies must not change the numbers):

e01. a failed episode's record and steps removed, its route kept: I2, every route of a sealed policy trace
     belongs to one episode record (a recovered file may end with routes in flight);
r02. a copy of a file with other bytes and the same span: S1 across files (copies must be byte-identical),
     and the database loads an episode (or route) identity of a run once: a later file repeating one is
     refused, or loaded flagged unverified with --allow-invalid;
r01. two invocations of one plan with overlapping arms: the statistics count one episode per arm and initial
     state (view `arm_episodes`, read by `sr_by_cell` and `paired_outcomes`), and the report says how many it
     left out;
r03/r04. two honest runs of one plan checked together: the S1 finding says what happened.

Every trace is real (the real interface and `TraceWriter`; forgeries through `forge.py`), every database real
DuckDB.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import duckdb
import pytest

from schema.hashing import sha256_text
from schema.io import TraceWriter
from schema.records import Episode, PolicyInfo, Step
from schema.recover import recover_trace
from tests.verifier import forge
from tests.verifier.conftest import write_one_step_episode
from tests.verifier.forge import EPISODE, STEP, Trace
from tests.verifier.test_forgeries import town as town_cli
from tests.verifier.test_forgeries import verify
from tests.verifier.test_redteam_holes import _refused, verify_many
from town_core.interface import TownInterface
from verifier import db
from verifier.audit_report import write_report
from verifier.db_types import RejectedTraceError
from verifier.scan import check_file


@pytest.fixture(scope="module")
def episodes(episode_trace: Path) -> Trace:
    """The trace of four executed episodes (a header naming a policy), loaded by the forger."""
    return forge.load(episode_trace)


def _without_episode(trace: Trace, episode_id: str) -> Trace:
    """`trace` with one episode's steps and episode record removed, its route kept."""
    out = trace.clone()
    out.messages = [m for m in out.messages
                    if not (m.topic in (STEP, EPISODE) and m.data["episode_id"] == episode_id)]  # fmt: skip
    return out


# ---------------------------------------------------------------------------------------------
# e01: a route no episode names
# ---------------------------------------------------------------------------------------------


def test_a_route_without_its_episode_is_an_i2_violation(episodes: Trace, tmp_path: Path) -> None:
    assert verify(forge.write(episodes.clone(), tmp_path / "honest.mcap")).exit_code == 0
    first = episodes.messages[episodes.indexes(EPISODE)[1]].data
    forged = forge.write(_without_episode(episodes, first["episode_id"]), tmp_path / "dropped.mcap")
    verdict = verify(forged)
    _refused(verdict, 1, "I2", f"route {first['route_id']} belongs to no episode record")
    assert [o["route_id"] for o in verdict.offenders("I2")] == [first["route_id"]]
    # The database refuses it, so no success rate is computed without the removed episode.
    with pytest.raises(RejectedTraceError, match="belongs to no episode record"):
        db.build([forged], tmp_path / "a.duckdb", progress=False)


def test_a_policy_trace_with_routes_and_no_episode_at_all_is_refused(episodes: Trace, tmp_path: Path) -> None:
    # No step or episode left: the MCAP summary says so, and the routes must still be followed.
    trace = episodes.clone()
    trace.messages = [m for m in trace.messages if m.topic not in (STEP, EPISODE)]
    verdict = verify(forge.write(trace, tmp_path / "routes-only.mcap"))
    assert verdict.exit_code == 1 and len(verdict.offenders("I2")) == len(trace.routes()), verdict.summary()


def test_a_recovered_trace_may_end_with_a_route_in_flight(make_town, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    policy = PolicyInfo(policy_id="p", parameter_sha256="ab" * 32)
    interface: TownInterface = make_town(run_id="in-flight")
    path = tmp_path / "killed.mcap"
    writer = TraceWriter(path, interface.header.model_copy(update={"policy": policy}), compact=False)
    route = writer.write(interface.resolve("put the black bowl on the plate", input_id="0").route)
    writer.write(Step(episode_id="e0", route_id=route.route_id, t=0, prompt_sha256=route.resolved_prompt_sha256,
                      action=(0.0,), state_sha256=sha256_text("s"), generator="p",
                      generator_sha256="ab" * 32))  # fmt: skip
    writer.write(Episode(episode_id="e0", route_id=route.route_id, backend="test", steps=1))
    writer.write(interface.resolve("open the top drawer of the cabinet", input_id="1").route)  # in flight
    writer.abort()
    recovered = tmp_path / "recovered.mcap"
    recover_trace(path, recovered)
    report = check_file(recovered)
    assert report.exit_code == 0 and "I2" in report.tallies and not report.tallies["I2"].violations, report.tallies


# ---------------------------------------------------------------------------------------------
# r02: a copy with other bytes; one identity loaded once
# ---------------------------------------------------------------------------------------------


def _copy_with_other_bytes(episodes: Trace, folder: Path) -> tuple[Path, Path]:
    folder.mkdir()
    original = forge.write(episodes.clone(), folder / "a.mcap")
    other = episodes.clone()
    other.library += " "  # a byte no property reads
    return original, forge.write(other, folder / "b.mcap")


def test_a_copy_with_other_bytes_is_an_s1_finding_and_a_byte_copy_is_not(episodes: Trace, tmp_path: Path) -> None:
    a, b = _copy_with_other_bytes(episodes, tmp_path / "f")
    assert a.read_bytes() != b.read_bytes() and verify(b).exit_code == 0
    code, report = verify_many([a, b])
    s1 = report["files"][1]["properties"]["S1"]["offenders"]
    assert code == 1 and any(f"as {a}, with other bytes" in o["reason"] for o in s1), s1
    assert not report["files"][0]["properties"]["S1"]["violations"]
    same = tmp_path / "same.mcap"
    shutil.copyfile(a, same)
    assert verify_many([a, same])[0] == 0  # a byte-for-byte copy is one file (and the database skips it)


@pytest.mark.parametrize("jobs", [1, 2])
def test_the_database_loads_an_episode_identity_once(episodes: Trace, tmp_path: Path, jobs: int) -> None:
    a, b = _copy_with_other_bytes(episodes, tmp_path / "f")
    out = tmp_path / "audit.duckdb"
    with pytest.raises(RejectedTraceError) as refused:
        db.build([a, b], out, progress=False, jobs=jobs)
    message = str(refused.value)
    assert "\n" not in message and str(b) in message and str(a.resolve()) in message
    assert "repeats episode ep-0 of run episodes" in message and "nothing of this file was loaded" in message
    assert [f.path for f in refused.value.committed] == [str(a)]
    db.build([a], out, progress=False)
    with pytest.raises(RejectedTraceError, match="repeats episode ep-0"):  # into an existing database too
        db.build([b], out, progress=False, jobs=jobs)
    with duckdb.connect(str(out), read_only=True) as con:  # the file loaded before is kept, the repeat is not
        assert con.execute("SELECT count(*), count(DISTINCT file_sha256) FROM episodes").fetchone() == (4, 1)
    result = db.build([b], out, progress=False, allow_invalid=True, jobs=jobs)
    assert [f.verified for f in result.loaded] == [False]
    with duckdb.connect(str(out), read_only=True) as con:
        assert con.execute("SELECT count(*) FROM episodes").fetchone() == (8,)
        counted = con.execute("SELECT count(*), count(*) FILTER (WHERE NOT verified) FROM arm_episodes").fetchone()
        assert counted == (4, 0)  # the verified copy counts, once
        reason = con.execute("SELECT first_reason FROM unverified_traces").fetchone()
        assert reason is not None and reason[0].startswith("loader: episode ep-0 repeats episode ep-0")


def test_town_sql_refuses_the_repeat_with_exit_2(episodes: Trace, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    a, b = _copy_with_other_bytes(episodes, tmp_path / "f")
    assert town_cli("sql", str(a.parent), "SELECT count(*) FROM episodes") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "repeats episode" in err[0] and "b.mcap" in err[0] and "a.mcap" in err[0]


# ---------------------------------------------------------------------------------------------
# r01: one episode per arm and initial state
# ---------------------------------------------------------------------------------------------

POLICY = PolicyInfo(policy_id="p-one", parameter_sha256="aa" * 32)
STATES = 4
# Invocation -> method -> outcome on each initial state. The second invocation reruns base with other outcomes,
# so that which episode counts is visible: the first by (run_id, episode_id), inv-a's.
RUNS = {"inv-a": {"base": [1, 0, 0, 1], "town": [1, 1, 0, 1]}, "inv-b": {"base": [0, 0, 0, 0]}}


def _arm_trace(town: TownInterface, path: Path, outcomes: list[int]) -> Path:
    header = town.header.model_copy(update={"policy": POLICY})
    with TraceWriter(path, header) as writer:
        for i, success in enumerate(outcomes):
            write_one_step_episode(writer, town, POLICY, f"s{i}", f"object/none/{i:05d}", bool(success), f"state {i}",
                                   suite="object", task="t", axis="none", cell="object/none", seed=i)  # fmt: skip
    return path


@pytest.fixture(scope="module")
def two_invocations(make_town, tmp_path_factory: pytest.TempPathFactory) -> list[Path]:  # type: ignore[no-untyped-def]
    folders = []
    for invocation, arms in RUNS.items():
        folder = tmp_path_factory.mktemp(invocation)
        for method, outcomes in arms.items():
            _arm_trace(make_town(method=method, run_id=f"{invocation}-{method}"), folder / f"eval-{method}-s0.mcap",
                       outcomes)  # fmt: skip
        folders.append(folder)
    return folders


def test_two_invocations_count_one_episode_per_arm_and_state(two_invocations: list[Path]) -> None:
    sources = [str(f) for f in two_invocations]
    _, rows = db.query(sources, "SELECT method, sum(episodes), sum(successes) FROM sr_by_cell GROUP BY 1 ORDER BY 1")
    assert rows == [("base", STATES, 2), ("town", STATES, 3)]  # inv-a's base, not 8 episodes
    _, pairs = db.query(sources, "SELECT count(*), count(DISTINCT episode_b), sum(success_a::int) "
                                 "FROM paired_outcomes")  # fmt: skip
    assert pairs == [(STATES, STATES, 2)]  # no Cartesian product of both base runs with town
    _, arm = db.query(sources, "SELECT DISTINCT run_id FROM arm_episodes WHERE method = 'base'")
    assert arm == [("inv-a-base",)]


def test_the_report_says_how_many_episodes_it_left_out(two_invocations: list[Path], tmp_path: Path) -> None:
    write_report([str(f) for f in two_invocations], tmp_path / "both")
    text = (tmp_path / "both" / "report.md").read_text(encoding="utf-8")
    assert f"{STATES} of {3 * STATES} episode(s) left out of every success rate" in text
    row = next(line for line in text.splitlines() if line.startswith("| base/strict | town/strict |"))
    assert row.split("|")[3].strip() == str(STATES)  # pairs
    write_report([str(two_invocations[0])], tmp_path / "one")
    one = (tmp_path / "one" / "report.md").read_text(encoding="utf-8")
    assert "No episode repeats an arm on one initial state" in one


# ---------------------------------------------------------------------------------------------
# r03/r04: two honest runs of one plan checked together
# ---------------------------------------------------------------------------------------------


def test_two_runs_of_one_plan_are_named_as_such(episodes: Trace, tmp_path: Path) -> None:
    # A rerun: the same routes, another creation time (other bytes, the same span).
    rerun = episodes.clone()
    rerun.header["created_unix_ns"] += 1
    a = forge.write(episodes.clone(), tmp_path / "a.mcap")
    b = forge.write(rerun, tmp_path / "b.mcap")
    code, report = verify_many([a, b])
    reasons = [o["reason"] for o in report["files"][1]["properties"]["S1"]["offenders"]]
    assert code == 1 and any("two runs of one plan checked together" in r and "verify them apart" in r
                             for r in reasons), reasons  # fmt: skip
    # Another --jobs: a shard of the second run covers part of the first's routes.
    half = episodes.clone()
    cut = half.routes()[2]
    half.messages = [m for i, m in enumerate(half.messages) if i < cut or i == len(half.messages) - 1]  # + trace_end
    c = forge.write(half, tmp_path / "c.mcap")
    assert verify(c).exit_code == 0
    code, report = verify_many([a, c])
    reasons = [o["reason"] for f in report["files"] for o in f["properties"]["S1"]["offenders"]]
    assert code == 1 and any("the files overlap" in r and "two runs of one plan" in r for r in reasons), reasons
