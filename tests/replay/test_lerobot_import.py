"""`town import lerobot`: LeRobot v2.1 (written by lerobot 0.3.2 here) and v3.0 (the committed fixture) into traces."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import cast

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

from replay.lerobot import synthetic  # noqa: E402
from replay.lerobot.dataset import DatasetError, LoggedDataset, read_dataset  # noqa: E402
from replay.lerobot.format import INFO_PATH, V21_EPISODES_PATH  # noqa: E402
from replay.lerobot.importer import ImportResult, RouteMatchError, import_lerobot  # noqa: E402
from schema.errors import DataError, TraceError, UsageError  # noqa: E402
from schema.hashing import sha256_bytes, sha256_text  # noqa: E402
from schema.reader import read_trace  # noqa: E402
from schema.records import PolicyInfo, Step  # noqa: E402
from schema.writer import TraceWriter  # noqa: E402
from town_core.interface import TownInterface  # noqa: E402
from verifier.scan import check_file  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
V3_FIXTURE = REPO / "tests" / "data" / "lerobot" / "v3_piper"
V3_EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"
V3_DATA_FILE = "data/chunk-000/file-000.parquet"
V21_LENGTHS = (40, 36, 44, 30, 38)
V21_TASKS = synthetic.TASKS[:2]
POLICY = PolicyInfo(policy_id="pi05-piper", parameter_sha256="ab" * 32)
MakeTown = Callable[..., TownInterface]


def _script() -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        "make_lerobot_fixtures", REPO / "scripts" / "make_lerobot_fixtures.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def v21_episodes() -> list[synthetic.SyntheticEpisode]:
    return synthetic.episodes(len(V21_LENGTHS), V21_LENGTHS, seed=7, tasks=V21_TASKS)


@pytest.fixture(scope="module")
def v21_root(tmp_path_factory: pytest.TempPathFactory, v21_episodes: list[synthetic.SyntheticEpisode]) -> Path:
    root = tmp_path_factory.mktemp("v21") / "piper_v21"
    synthetic.write_v21(root, v21_episodes)
    return root


def _as_synthetic(dataset: LoggedDataset) -> list[synthetic.SyntheticEpisode]:
    """The episodes of a read dataset, as the generator's episodes (to write them again, or compare)."""
    return [
        synthetic.SyntheticEpisode(
            index=e.index,
            task=e.task,
            success=bool(e.success),
            scene=str(e.scene),
            method=str(e.method),
            actions=np.array([f.action for f in e.frames], dtype=np.float32),
            states=np.array([f.state for f in e.frames], dtype=np.float32),
        )
        for e in dataset.episodes
    ]


@pytest.fixture(scope="module")
def v3_episodes() -> list[synthetic.SyntheticEpisode]:
    return _as_synthetic(read_dataset(V3_FIXTURE))


@pytest.fixture
def town(make_town: MakeTown) -> TownInterface:
    return make_town(renderer="pi05", run_id="import")


def _import(root: Path, out: Path, town: TownInterface | None = None, **options: object) -> ImportResult:
    if "routes" not in options:
        options.setdefault("policy_id", POLICY.policy_id)
        options.setdefault("policy_sha256", POLICY.parameter_sha256)
    return import_lerobot(root, out, town=town, progress=False, **options)  # type: ignore[arg-type]


def _check_trace(out: Path, expected: list[synthetic.SyntheticEpisode], origin: str, robot_type: str) -> None:
    """The trace verifies clean and holds every frame of `expected` as a step, and each episode's extras."""
    report = check_file(out)
    assert report.exit_code == 0, report.error or {k: t.offenders for k, t in report.tallies.items() if t.violations}
    assert report.tallies["I2"].checked == len(expected) and report.tallies["I2"].violations == 0
    trace = read_trace(out)
    assert trace.header.policy == POLICY
    assert len(trace.episodes) == len(trace.routes) == len(expected)
    assert len(trace.steps) == sum(len(e.actions) for e in expected)
    steps: dict[str, list[Step]] = {}
    for step in trace.steps:
        steps.setdefault(step.episode_id, []).append(step)
    for episode, record, route in zip(expected, trace.episodes, trace.routes, strict=True):
        assert route.input_id == str(episode.index) and record.route_id == route.route_id
        assert record.route_origin == origin and record.seed is None
        assert record.backend == f"lerobot:{robot_type}"
        assert (record.task, record.suite, record.success) == (episode.task, episode.scene, episode.success)
        assert record.backend_config["episode_index"] == episode.index
        assert record.backend_config["fps"] == synthetic.FPS and record.backend_config["robot_type"] == robot_type
        logged = steps[record.episode_id]
        assert record.steps == len(logged) == len(episode.actions)
        assert [s.t for s in logged] == list(range(len(logged)))
        for step, action, state, stamp in zip(logged, episode.actions, episode.states, episode.timestamps, strict=True):
            assert step.action == tuple(float(a) for a in action)
            assert step.proprio == tuple(float(s) for s in state)
            assert step.timestamp == float(stamp)
            assert step.state_sha256 == sha256_bytes(np.asarray(step.proprio, dtype="<f8").tobytes())
            assert step.prompt_sha256 == sha256_text(episode.task) == route.resolved_prompt_sha256


# ---------------------------------------------------------------------------------------------
# Reading and importing, both layouts
# ---------------------------------------------------------------------------------------------


def test_v21_written_by_lerobot_imports_and_verifies(
    v21_root: Path, v21_episodes: list[synthetic.SyntheticEpisode], town: TownInterface, tmp_path: Path
) -> None:
    out = tmp_path / "v21.mcap"
    result = _import(v21_root, out, town)
    assert result == ImportResult(out, len(V21_LENGTHS), sum(V21_LENGTHS), 0, len(V21_LENGTHS), ())
    _check_trace(out, v21_episodes, "re_resolved", "piper")
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]


def test_v3_fixture_imports_and_verifies(v3_episodes: list[synthetic.SyntheticEpisode], tmp_path: Path) -> None:
    # No interface given: the importer builds TownInterface(TownConfig(renderer="pi05")) itself.
    out = tmp_path / "v3.mcap"
    result = _import(V3_FIXTURE, out)
    assert (result.episodes, result.steps, result.re_resolved, result.prompt_mismatches) == (4, 228, 4, ())
    _check_trace(out, v3_episodes, "re_resolved", "piper")
    assert read_trace(out).header.renderer == "pi05"


def test_v3_fixture_is_what_the_script_writes(v3_episodes: list[synthetic.SyntheticEpisode]) -> None:
    script = _script()
    dataset = read_dataset(V3_FIXTURE)
    assert (dataset.codebase_version, dataset.fps, dataset.robot_type) == ("v3.0", 30.0, "piper")
    assert dataset.state_names == dataset.action_names == synthetic.STATE_NAMES
    assert len({e.task for e in dataset.episodes}) == 4 and {e.method for e in dataset.episodes} == {"town", "base"}
    # The commands are the script's exactly; the states are the simulated arm's, which tracks them closely without
    # being the perfect tracker (whose states the generator can rebuild exactly).
    assert script.FIXTURE_STATES == "simulate"
    for logged, made in zip(v3_episodes, script.fixture_episodes("tracker"), strict=True):
        assert np.array_equal(logged.actions, made.actions)
        assert (logged.task, logged.success, logged.scene, logged.method) == (
            made.task,
            made.success,
            made.scene,
            made.method,
        )
        assert np.array_equal(logged.states[0], made.states[0])
        assert np.abs(logged.states - made.states).max() < 5e-3
        assert not np.array_equal(logged.states, made.states)


def _without_root(dataset: LoggedDataset) -> tuple[object, ...]:
    return dataset.fps, dataset.robot_type, dataset.state_names, dataset.action_names, dataset.episodes


def test_both_readers_agree_on_the_same_episodes(tmp_path: Path) -> None:
    # The v3.0 fixture's own frames, written again as v2.1 by lerobot 0.3.2: both readers must return the same.
    v3 = read_dataset(V3_FIXTURE)
    synthetic.write_v21(tmp_path / "v21", _as_synthetic(v3))
    v21 = read_dataset(tmp_path / "v21")
    assert v21.codebase_version == "v2.1"
    assert _without_root(v21) == _without_root(v3)


def test_synthetic_motions_stay_within_the_piper_ranges() -> None:
    for episode in synthetic.episodes(6, 90, seed=11):
        for values in (episode.actions, episode.states):
            for column, name in enumerate(synthetic.STATE_NAMES):
                low, high = synthetic.JOINT_RANGES[name]
                assert low <= values[:, column].min() and values[:, column].max() <= high, name
        # Smooth and slow: minimum-jerk segments within the scripted speed and acceleration (sampling adds a little).
        speed = np.diff(episode.actions[:, :6].astype(np.float64), axis=0) * synthetic.FPS
        assert np.abs(speed).max() <= synthetic.MAX_SPEED * 1.01
        assert np.abs(np.diff(speed, axis=0) * synthetic.FPS).max() <= synthetic.MAX_ACCELERATION * 1.1
        assert np.array_equal(episode.states[1:], episode.actions[:-1])


# ---------------------------------------------------------------------------------------------
# The deployed gate's route trace
# ---------------------------------------------------------------------------------------------


def _route_trace(
    path: Path, town: TownInterface, instructions: dict[int, str], policy: PolicyInfo | None = POLICY
) -> None:
    header = town.header.model_copy(update={"policy": policy})
    with TraceWriter(path, header) as writer:
        for index, instruction in instructions.items():
            writer.write(town.resolve(instruction, input_id=str(index)).route)


def test_recorded_routes_are_imported_and_verify(
    v21_root: Path, v21_episodes: list[synthetic.SyntheticEpisode], make_town: MakeTown, tmp_path: Path
) -> None:
    routes = tmp_path / "gate.mcap"
    _route_trace(routes, make_town(renderer="pi05", run_id="gate"), {e.index: e.task for e in v21_episodes})
    out = tmp_path / "recorded.mcap"
    result = _import(v21_root, out, routes=routes)
    assert (result.matched, result.re_resolved, result.prompt_mismatches) == (len(V21_LENGTHS), 0, ())
    _check_trace(out, v21_episodes, "recorded", "piper")
    assert read_trace(out).header.run_id == read_trace(routes).header.run_id


def test_a_route_whose_prompt_differs_is_imported_and_flagged_under_i2(
    v21_root: Path, v21_episodes: list[synthetic.SyntheticEpisode], make_town: MakeTown, tmp_path: Path
) -> None:
    # The gate resolved another instruction for episode 1 than the task the robot logged.
    instructions = {e.index: e.task for e in v21_episodes}
    instructions[1] = "put the red block in the bowl"
    assert instructions[1] != v21_episodes[1].task
    routes = tmp_path / "gate.mcap"
    _route_trace(routes, make_town(renderer="pi05", run_id="gate"), instructions)
    out = tmp_path / "mismatch.mcap"
    result = _import(v21_root, out, routes=routes)
    assert len(result.prompt_mismatches) == 1 and result.prompt_mismatches[0].startswith("episode 1: ")
    trace = read_trace(out)
    route = trace.routes[1]
    assert route.instruction == "put the red block in the bowl"
    assert route.resolved_prompt_sha256[:12] in result.prompt_mismatches[0]
    assert sha256_text(v21_episodes[1].task)[:12] in result.prompt_mismatches[0]
    report = check_file(out)
    assert report.exit_code == 1
    i2 = report.tallies["I2"]
    assert i2.violations == len(v21_episodes[1].actions)
    assert {o.route_id for o in i2.offenders} == {route.route_id}
    assert all("prompt hash differs" in o.reason for o in i2.offenders)


def test_route_trace_problems(
    v21_root: Path, v21_episodes: list[synthetic.SyntheticEpisode], make_town: MakeTown, tmp_path: Path
) -> None:
    tasks = {e.index: e.task for e in v21_episodes}
    gate = make_town(renderer="pi05", run_id="gate")
    no_policy = tmp_path / "no_policy.mcap"
    _route_trace(no_policy, gate, tasks, policy=None)
    with pytest.raises(TraceError, match="field 'policy': the header names no policy"):
        _import(v21_root, tmp_path / "a.mcap", routes=no_policy)
    missing = tmp_path / "missing.mcap"
    _route_trace(missing, gate, {i: t for i, t in tasks.items() if i != 3})
    with pytest.raises(RouteMatchError, match="episode 3: no route with input_id '3'"):
        _import(v21_root, tmp_path / "b.mcap", routes=missing)
    twice = tmp_path / "twice.mcap"
    header = gate.header.model_copy(update={"policy": POLICY})
    with TraceWriter(twice, header) as writer:
        for index, task in [*tasks.items(), (2, tasks[2])]:
            writer.write(gate.resolve(task, input_id=str(index)).route)
    with pytest.raises(RouteMatchError, match="episode 2: 2 routes with input_id '2'"):
        _import(v21_root, tmp_path / "c.mcap", routes=twice)
    other = PolicyInfo(policy_id="other", parameter_sha256="cd" * 32)
    with pytest.raises(UsageError, match="differs from the route trace's"):
        _import(v21_root, tmp_path / "d.mcap", routes=missing, policy_id=other.policy_id,
                policy_sha256=other.parameter_sha256)  # fmt: skip
    assert not list(tmp_path.glob("[abcd].mcap"))


# ---------------------------------------------------------------------------------------------
# Misuse
# ---------------------------------------------------------------------------------------------


def test_usage_errors(tmp_path: Path) -> None:
    out = tmp_path / "out.mcap"
    with pytest.raises(UsageError, match="pass --policy and --policy-sha256, or --routes"):
        import_lerobot(V3_FIXTURE, out, progress=False)
    with pytest.raises(UsageError, match="together"):
        import_lerobot(V3_FIXTURE, out, policy_id="p", progress=False)
    with pytest.raises(UsageError, match="64 lowercase hex"):
        import_lerobot(V3_FIXTURE, out, policy_id="p", policy_sha256="xyz", progress=False)
    out.write_bytes(b"keep")
    with pytest.raises(UsageError, match="exists; pass --force"):
        _import(V3_FIXTURE, out)
    with pytest.raises(UsageError, match="no such folder"):
        _import(V3_FIXTURE, tmp_path / "missing" / "out.mcap")
    assert out.read_bytes() == b"keep"


def test_force_replaces_an_existing_output(town: TownInterface, tmp_path: Path) -> None:
    out = tmp_path / "out.mcap"
    out.write_bytes(b"old")
    _import(V3_FIXTURE, out, town, force=True)
    assert check_file(out).exit_code == 0


# ---------------------------------------------------------------------------------------------
# Malformed datasets
# ---------------------------------------------------------------------------------------------


def _edit_json(path: Path, edit: Callable[[dict[str, object]], object]) -> None:
    value = json.loads(path.read_text(encoding="utf-8"))
    edit(value)
    path.write_text(json.dumps(value), encoding="utf-8")


def _edit_parquet(path: Path, column: str, edit: Callable[[list[object]], None]) -> None:
    table = pq.read_table(path)
    values = table.column(column).to_pylist()
    edit(values)
    position = table.column_names.index(column)
    table = table.set_column(
        position, table.schema.field(column), pa.array(values, type=table.schema.field(column).type)
    )
    pq.write_table(table, path)


def _features(info: dict[str, object]) -> dict[str, dict[str, object]]:
    features = info["features"]
    assert isinstance(features, dict)
    return features


def _set(values: list[object], index: int, value: object) -> None:
    values[index] = value


def _nan_action(values: list[object]) -> None:
    row = values[67]  # episode 1 (60 frames before it), frame 7
    assert isinstance(row, list)
    row[2] = float("nan")


def _v21_lengths(root: Path) -> None:
    path = root / V21_EPISODES_PATH
    lines = [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]
    lines[1]["length"] += 5
    path.write_text("".join(json.dumps(line) + "\n" for line in lines), encoding="utf-8")


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _late_from_frame_9(values: list[object]) -> None:
    values[9:] = [cast(float, t) + 0.01 for t in values[9:]]


def _v21_late_frame(root: Path) -> None:
    _edit_parquet(root / "data/chunk-000/episode_000003.parquet", "timestamp", _late_from_frame_9)


def _v3_late_frame(root: Path) -> None:
    # Episode 2 starts at row 60 + 54; its frame 10 logged half a second late.
    _edit_parquet(root / V3_DATA_FILE, "timestamp", lambda v: _set(v, 124, cast(float, v[124]) + 0.5))


def _v21_nan(root: Path) -> None:
    _edit_parquet(root / "data/chunk-000/episode_000002.parquet", "action", lambda v: _set(v, 5, [float("inf")] * 7))


# (id, layout, damage, file the message names (relative to the dataset), field, words of the problem)
MALFORMED: list[tuple[str, str, Callable[[Path], object], str, str, str]] = [
    ("missing-info", "v3", lambda r: (r / INFO_PATH).unlink(), INFO_PATH, "<file>", "missing"),
    ("info-not-json", "v3", lambda r: (r / INFO_PATH).write_text("{\n  'fps': 30"), INFO_PATH, "<json>",
     "not valid JSON at line 2"),
    ("unknown-version", "v3", lambda r: _edit_json(r / INFO_PATH, lambda i: i.update(codebase_version="v9.9")),
     INFO_PATH, "codebase_version", "'v9.9' is not a supported version (v2.1, v3.0)"),
    ("missing-action-feature", "v3", lambda r: _edit_json(r / INFO_PATH, lambda i: _features(i).pop("action")),
     INFO_PATH, "features.action", "missing"),
    ("state-width-differs", "v3",
     lambda r: _edit_json(r / INFO_PATH, lambda i: _features(i)["observation.state"].update(shape=[6], names=None)),
     V3_DATA_FILE, "observation.state", "rows of 7 values, meta/info.json declares shape [6]"),
    ("lengths-disagree-v3", "v3", lambda r: _edit_parquet(r / V3_EPISODES_FILE, "length", lambda v: _set(v, 1, 55)),
     V3_EPISODES_FILE, "length", "episode 1 declares 55 frames"),
    ("lengths-disagree-v21", "v21", _v21_lengths, V21_EPISODES_PATH, "length", "episode 1 declares 41 frames"),
    ("nan-action-v3", "v3", lambda r: _edit_parquet(r / V3_DATA_FILE, "action", _nan_action), V3_DATA_FILE,
     "action", "episode 1 frame 7: NaN"),
    ("inf-action-v21", "v21", _v21_nan, "data/chunk-000/episode_000002.parquet", "action",
     "episode 2 frame 5: an infinite value"),
    ("timestamps-off-v21", "v21", _v21_late_frame, "data/chunk-000/episode_000003.parquet", "timestamp",
     "episode 3 frame 9: 0.310000 s after 0.266667 s, expected 1/fps = 0.033333 s apart"),
    ("timestamps-off-v3", "v3", _v3_late_frame, V3_DATA_FILE, "timestamp",
     "episode 2 frame 10: 0.833333 s after 0.300000 s, expected 1/fps = 0.033333 s apart"),
    ("missing-episode-stats-v21", "v21", lambda r: (r / "meta/episodes_stats.jsonl").unlink(),
     "meta/episodes_stats.jsonl", "<file>", "missing"),
    ("frames-out-of-order", "v3", lambda r: _edit_parquet(r / V3_DATA_FILE, "frame_index", lambda v: _set(v, 3, 4)),
     V3_DATA_FILE, "frame_index", "episode 0: row 3 of the episode has frame_index 4"),
    ("unknown-task-index", "v3", lambda r: _edit_parquet(r / V3_DATA_FILE, "task_index", lambda v: v.__setitem__(
        slice(60, 114), [9] * 54)), V3_DATA_FILE, "task_index", "episode 1 frame 0: task_index 9 names no task"),
    ("truncated-parquet-v3", "v3", lambda r: _truncate(r / V3_DATA_FILE), V3_DATA_FILE, "<file>",
     "not a readable parquet file"),
    ("truncated-parquet-v21", "v21", lambda r: _truncate(r / "data/chunk-000/episode_000001.parquet"),
     "data/chunk-000/episode_000001.parquet", "<file>", "not a readable parquet file"),
    ("empty-dataset", "v3", lambda r: _edit_parquet_rows(r / V3_EPISODES_FILE, 0), "meta/episodes", "episode_index",
     "no episodes: the dataset is empty"),
]  # fmt: skip


def _edit_parquet_rows(path: Path, keep: int) -> None:
    pq.write_table(pq.read_table(path).slice(0, keep), path)


@pytest.mark.parametrize(("layout", "damage", "file", "field", "problem"), [m[1:] for m in MALFORMED],
                         ids=[m[0] for m in MALFORMED])  # fmt: skip
def test_malformed_dataset_is_refused_and_nothing_is_written(
    layout: str, damage: Callable[[Path], object], file: str, field: str, problem: str, v21_root: Path, tmp_path: Path
) -> None:
    root = tmp_path / "dataset"
    shutil.copytree(V3_FIXTURE if layout == "v3" else v21_root, root)
    damage(root)
    out = tmp_path / "out.mcap"
    with pytest.raises(DatasetError) as caught:
        _import(root, out)
    message = str(caught.value)
    assert "\n" not in message
    assert message.startswith(f"{root / file}") and f": field '{field}': " in message and problem in message, message
    assert isinstance(caught.value, DataError)
    assert not out.exists()
    # An existing output is left as it was, even with force.
    out.write_bytes(b"keep")
    with pytest.raises(DatasetError):
        _import(root, out, force=True)
    assert out.read_bytes() == b"keep"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dataset", "out.mcap"]


# ---------------------------------------------------------------------------------------------
# Speed
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_import_speed_is_measured(town: TownInterface, tmp_path: Path) -> None:
    # 5 x 100 here; synthetic.benchmark_import(100, 600) is the full-size measurement.
    figures = synthetic.benchmark_import(5, 100, workdir=tmp_path, town=town)
    print(f"\nlerobot v2.1 import, 5 x 100 frames: {figures['rows_per_s']:.0f} rows/s "
          f"(import {figures['import_s']:.2f} s, warm read {figures['read_s']:.2f} s)")  # fmt: skip
    assert figures["rows"] == 500
    start = time.perf_counter()
    read_dataset(V3_FIXTURE)
    print(f"v3.0 fixture read: {time.perf_counter() - start:.3f} s")


def test_one_dataset_imported_twice_is_one_run_that_an_audit_database_loads_once(tmp_path: Path) -> None:
    # Re-resolving imports take their run id from the dataset's files: imported again (here under another
    # renderer), its episodes keep their ids, and the database refuses to count them twice.
    from town_core.config import TownConfig
    from verifier import db

    first, second, other = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "other"
    for out, renderer in ((first, "pi05"), (second, "openvla-oft")):
        import_lerobot(V3_FIXTURE, out, config=TownConfig(renderer=renderer), policy_id=POLICY.policy_id,
                       policy_sha256=POLICY.parameter_sha256, progress=False)  # fmt: skip
    ids = read_trace(first).header.run_id, read_trace(second).header.run_id
    assert ids[0] == ids[1] and ids[0].startswith("import-")
    shutil.copytree(V3_FIXTURE, other)
    (other / "meta" / "info.json").write_text((other / "meta" / "info.json").read_text() + "\n")
    from replay.lerobot.importer import dataset_run_id

    assert dataset_run_id(other) != ids[0]  # any byte of meta/ or data/ makes another dataset
    with pytest.raises(db.RejectedTraceError, match=f"repeats episode .* of run {ids[0]}, already loaded from"):
        db.build([first, second], tmp_path / "audit.duckdb", progress=False)
