"""LeRobot's optional language columns imported as routes, and v3.0 timestamps checked as lerobot checks them."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from replay.lerobot.dataset import DatasetError, read_dataset
from replay.lerobot.importer import import_lerobot
from schema.reader import read_trace
from schema.records import PolicyInfo
from schema.writer import TraceWriter
from town_cli.main import main
from town_core.interface import TownInterface
from verifier.scan import check_file

FIXTURE = Path(__file__).resolve().parent.parent / "data/lerobot/v3_piper"
DATA = "data/chunk-000/file-000.parquet"
POLICY = PolicyInfo(policy_id="pi05-piper", parameter_sha256="ab" * 32)
# lerobot.datasets.language's row types.
_TOOLS = pa.field("tool_calls", pa.list_(pa.string()), nullable=True)
PERSISTENT = pa.list_(pa.struct([pa.field("role", pa.string(), nullable=False), pa.field("content", pa.string()),
                                 pa.field("style", pa.string()), pa.field("timestamp", pa.float64(), nullable=False),
                                 _TOOLS]))  # fmt: skip
EVENTS = pa.list_(pa.struct([pa.field("role", pa.string(), nullable=False), pa.field("content", pa.string()),
                             pa.field("style", pa.string()), _TOOLS]))  # fmt: skip
SUBTASKS = [("pick up the white mug", 0.0), ("put the white mug on the plate", 1.0)]


def _row(content: str, style: str | None, timestamp: float | None = None, role: str = "assistant") -> dict[str, Any]:
    row: dict[str, Any] = {"role": role, "content": content, "style": style, "tool_calls": None}
    if timestamp is not None:
        row["timestamp"] = timestamp
    return row


def _annotate(root: Path, persistent_type: pa.DataType = PERSISTENT,
              edit: Callable[[list[Any]], None] | None = None) -> None:  # fmt: skip
    """Episode 0 of the copy gets two subtasks and a plan (on every frame), a question at frame 10 and a user's
    interjection at frame 30; the other episodes get empty lists."""
    table = pq.read_table(root / DATA)
    episodes = table.column("episode_index").to_pylist()
    frames = table.column("frame_index").to_pylist()
    timeline = [_row(c, "subtask", t) for c, t in SUBTASKS] + [_row("grasp the mug, then place it", "plan", 0.0)]
    persistent = [timeline if e == 0 else [] for e in episodes]
    events: list[list[dict[str, Any]]] = [[] for _ in episodes]
    events[10] = [_row("which mug is closest?", "vqa")]
    events[30] = [_row("put the mug in the basket instead", "interjection", role="user")]
    if edit is not None:
        edit(persistent)
    assert frames[30] == 30 and episodes[30] == 0
    table = table.append_column(pa.field("language_persistent", persistent_type), pa.array(persistent, persistent_type))
    table = table.append_column(pa.field("language_events", EVENTS), pa.array(events, EVENTS))
    pq.write_table(table, root / DATA)
    info = json.loads((root / "meta/info.json").read_text())
    for name in ("language_persistent", "language_events"):
        info["features"][name] = {"dtype": "language", "shape": [1], "names": None}
    (root / "meta/info.json").write_text(json.dumps(info))


def _copy(tmp_path: Path) -> Path:
    root = tmp_path / "dataset"
    shutil.copytree(FIXTURE, root)
    return root


def test_language_rows_are_read_once_each(tmp_path: Path) -> None:
    root = _copy(tmp_path)
    _annotate(root)
    episode = read_dataset(root).episodes[0]
    assert [(r.column, r.style, r.content, r.timestamp, r.frame) for r in episode.language] == [
        ("language_persistent", "subtask", "pick up the white mug", 0.0, 0),
        ("language_persistent", "subtask", "put the white mug on the plate", 1.0, 0),
        ("language_persistent", "plan", "grasp the mug, then place it", 0.0, 0),
        ("language_events", "vqa", "which mug is closest?", pytest.approx(10 / 30), 10),
        ("language_events", "interjection", "put the mug in the basket instead", pytest.approx(1.0), 30),
    ]  # fmt: skip
    assert [r.is_instruction for r in episode.language] == [True, True, False, False, True]
    assert read_dataset(root).episodes[1].language == ()


def test_language_instructions_are_imported_as_routes(tmp_path: Path, make_town: Callable[..., TownInterface],
                                                      capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    root = _copy(tmp_path)
    _annotate(root)
    town = make_town(renderer="pi05", run_id="language")
    reference = make_town(renderer="pi05", run_id="reference")
    out = tmp_path / "trace.mcap"
    result = import_lerobot(root, out, town=town, policy_id=POLICY.policy_id, policy_sha256=POLICY.parameter_sha256,
                            progress=False)  # fmt: skip
    assert (result.language_routes, result.language_unrouted) == (3, 0)
    contents = read_trace(out)
    routes = {r.input_id: r for r in contents.routes}
    assert [r.input_id for r in contents.routes][:4] == ["0", "0/language_persistent/0", "0/language_persistent/1",
                                                         "0/language_events/0"]  # fmt: skip
    for input_id, text in (("0/language_persistent/1", SUBTASKS[1][0]),
                           ("0/language_events/0", "put the mug in the basket instead")):  # fmt: skip
        route = routes[input_id]
        assert route.instruction == text and route.resolved_prompt == reference.resolve(text).prompt
    assert len(contents.routes) == 4 + 3 and len(contents.episodes) == 4
    report = check_file(out)
    assert report.error is None and report.exit_code == 0, report.tallies
    # The routes it copies from a route trace keep their ids; rows the trace has no route for are counted.
    recorded = tmp_path / "recorded.mcap"
    with TraceWriter(recorded, contents.header) as writer:  # the deployed gate's route trace, one route missing
        for route in contents.routes:
            if route.input_id != "0/language_events/0":
                writer.write(route)
    again = import_lerobot(root, tmp_path / "again.mcap", routes=recorded, progress=False)
    assert (again.language_routes, again.language_unrouted) == (2, 1)
    assert check_file(tmp_path / "again.mcap").exit_code == 0
    capsys.readouterr()



def test_a_route_no_episode_names_passes_only_as_an_annotation_before_its_episodes_steps(
        tmp_path: Path, make_town: Callable[..., TownInterface]) -> None:  # fmt: skip
    # Language routes follow their episode's route before its first step (I2 names no episode for them); moved
    # after the steps, a route no episode names is what a removed episode leaves behind, and I2 refuses it.
    from tests.verifier import forge

    root = _copy(tmp_path)
    _annotate(root)
    out = tmp_path / "trace.mcap"
    import_lerobot(root, out, town=make_town(renderer="pi05", run_id="language"), policy_id=POLICY.policy_id,
                   policy_sha256=POLICY.parameter_sha256, progress=False)  # fmt: skip
    assert check_file(out).exit_code == 0
    trace = forge.load(out)
    moved = trace.routes(lambda d: d["input_id"] == "0/language_events/0")[0]
    message = trace.messages.pop(moved)
    episode = trace.indexes(forge.EPISODE, lambda d: d["episode_id"] == trace.messages[
        trace.indexes(forge.EPISODE)[0]].data["episode_id"])[0]  # fmt: skip
    trace.messages.insert(episode, message)  # after episode 0's steps, before its record
    report = check_file(forge.write(forge.seal(trace), tmp_path / "moved.mcap"))
    assert report.exit_code == 1
    assert [o.route_id for o in report.tallies["I2"].offenders] == [message.data["route_id"]]
    assert "belongs to no episode record" in report.tallies["I2"].offenders[0].reason

def _content_not_text(persistent: list[Any]) -> None:
    persistent[0] = [{**persistent[0][0], "content": None, "role": None}]


@pytest.mark.parametrize(("kind", "edit", "problem"), [
    (pa.list_(pa.string()), None, "expected a list of language rows per frame"),
    (PERSISTENT, _content_not_text, "episode 0 frame 0: expected string role"),
], ids=["not-rows", "row-without-role"])  # fmt: skip
def test_malformed_language_columns_are_refused(tmp_path: Path, kind: pa.DataType,
                                                edit: Callable[[list[Any]], None] | None,
                                                problem: str) -> None:  # fmt: skip
    root = _copy(tmp_path)
    if kind == PERSISTENT:
        nullable = pa.list_(pa.struct([pa.field(f.name, f.type) for f in PERSISTENT.value_type]))
        _annotate(root, nullable, edit)
    else:
        table = pq.read_table(root / DATA)
        table = table.append_column("language_persistent", pa.array([["x"]] * table.num_rows, kind))
        pq.write_table(table, root / DATA)
    with pytest.raises(DatasetError) as caught:
        read_dataset(root)
    message = str(caught.value)
    assert message.startswith(f"{root / DATA}: field 'language_persistent': ") and problem in message


def test_a_v3_frame_half_a_second_late_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = _copy(tmp_path)
    table = pq.read_table(root / DATA)
    stamps = table.column("timestamp").to_pylist()
    stamps[124] += 0.5  # episode 2 (rows 114..179), frame 10
    table = table.set_column(table.column_names.index("timestamp"), "timestamp",
                             pa.array(stamps, table.schema.field("timestamp").type))  # fmt: skip
    pq.write_table(table, root / DATA)
    out = tmp_path / "t.mcap"
    code = main(["import", "lerobot", str(root), "--out", str(out), "--policy", POLICY.policy_id,
                 "--policy-sha256", POLICY.parameter_sha256])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and not out.exists()
    assert f"{root / DATA}: field 'timestamp': episode 2 frame 10: 0.833333 s after 0.300000 s" in err
