"""`town import lerobot --foxglove`: the PiPER end-effector pose and path on Foxglove's channels, at logged times.

A LeRobot v2.1 dataset written by lerobot 0.3.2 itself (`synthetic.write_v21`, states simulated on the PiPER
model) is imported with and without the option; the files are read back with the `mcap` library's own reader (as
Foxglove reads them). Each frame's pose must be the forward kinematics of its logged joint state on the model
`town replay` uses, at the step's log time, next to the pose of the logged commands replayed on that model; the
path must hold every pose so far; the trace must verify. One logged command is altered, so that the two poses part
where the replay diverges. Structurally broken pose and path messages are S1 findings:
`tests/verifier/test_foxglove_channels.py`.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

from replay.foxglove_frames import EE_FRAME, PATH_EVERY, REPLAYED_FRAME, WORLD_FRAME  # noqa: E402
from replay.lerobot import synthetic  # noqa: E402
from replay.lerobot.format import INFO_PATH  # noqa: E402
from replay.lerobot.importer import import_lerobot  # noqa: E402
from replay.logged import EE_TOLERANCE, TRACKING_TOLERANCE  # noqa: E402
from replay.piper import (  # noqa: E402
    PiperModel,
    ee_poses,
    forward_kinematics,
    load_piper_model,
    replay_logged,
    simulate,
)
from schema.clock import NS_PER_S  # noqa: E402
from schema.constants import (  # noqa: E402
    TOPIC_EPISODE,
    TOPIC_FOXGLOVE_EE_PATH,
    TOPIC_FOXGLOVE_ROUTE_LOG,
    TOPIC_FOXGLOVE_TF,
    TOPIC_ROUTE,
    TOPIC_STEP,
)
from schema.foxglove import FrameTransforms, Log, Pose, PosesInFrame, Time  # noqa: E402
from schema.io import read_trace  # noqa: E402
from schema.records import PolicyInfo  # noqa: E402
from town_cli.main import main  # noqa: E402
from town_core.interface import TownInterface  # noqa: E402
from verifier.scan import check_file  # noqa: E402

# The last frame of episode 2 (index 20) is a path frame anyway: its path is written once.
LENGTHS = (23, 31, 21)
# Episode 1's command at frame 12 is altered (joint2 by +0.3 rad) after its states were simulated: the logged arm
# did not follow it, the replay does from frame 13 on (state[t] precedes action[t]).
ALTERED_EPISODE, ALTERED_FRAME, ALTERED_BY = 1, 12, 0.3
POLICY = PolicyInfo(policy_id="pi05-piper", parameter_sha256="ab" * 32)
POLICY_ARGS = ["--policy", POLICY.policy_id, "--policy-sha256", POLICY.parameter_sha256]
V3_FIXTURE = Path(__file__).resolve().parents[1] / "data" / "lerobot" / "v3_piper"
MakeTown = Callable[..., TownInterface]


@dataclass(frozen=True)
class Message:
    topic: str
    log_time: int
    publish_time: int
    data: bytes


def _messages(path: Path) -> list[Message]:
    with open(path, "rb") as handle:
        return [Message(channel.topic, message.log_time, message.publish_time, message.data)
                for _, channel, message in make_reader(handle).iter_messages(log_time_order=False)]  # fmt: skip


def _ns(stamp: Time) -> int:
    return stamp.sec * NS_PER_S + stamp.nsec


@pytest.fixture(scope="module")
def episodes() -> list[synthetic.SyntheticEpisode]:
    made = synthetic.episodes(len(LENGTHS), LENGTHS, seed=5, states="simulate", tasks=synthetic.TASKS[:2])
    made[ALTERED_EPISODE].actions[ALTERED_FRAME, 1] += np.float32(ALTERED_BY)
    return made


@pytest.fixture(scope="module")
def v21_root(tmp_path_factory: pytest.TempPathFactory, episodes: list[synthetic.SyntheticEpisode]) -> Path:
    root = tmp_path_factory.mktemp("fox21") / "piper_v21"
    synthetic.write_v21(root, episodes)
    return root


@pytest.fixture(scope="module")
def piper() -> PiperModel:
    return load_piper_model()


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory, v21_root: Path, make_town: MakeTown) -> tuple[Path, Path]:
    """The dataset imported with `foxglove=True` and without, by the same frozen configuration."""
    out = tmp_path_factory.mktemp("fox21-out")
    for name, foxglove in (("fox.mcap", True), ("plain.mcap", False)):
        town = make_town(renderer="pi05", run_id="fox")
        import_lerobot(v21_root, out / name, town=town, progress=False, policy_id=POLICY.policy_id,
                       policy_sha256=POLICY.parameter_sha256, foxglove=foxglove)  # fmt: skip
    return out / "fox.mcap", out / "plain.mcap"


def _rotation(q: np.ndarray) -> np.ndarray:
    """The rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def _site_matrix(piper: PiperModel, state: np.ndarray) -> np.ndarray:
    """The end-effector site's world orientation for one 7-layout state, computed here with MuJoCo directly."""
    data = mujoco.MjData(piper.model)
    data.qpos[list(piper.arm_qpos)] = state[:6]
    for address, sign in zip(piper.finger_qpos, piper.finger_signs, strict=True):
        data.qpos[address] = sign * state[6] / 2
    mujoco.mj_kinematics(piper.model, data)
    return np.asarray(data.site_xmat[piper.model.site(piper.ee_site).id]).reshape(3, 3)


def _vector(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    p, q = pose.position, pose.orientation
    return np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w])


def test_each_frame_has_its_forward_kinematics_pose_at_its_log_time(
    imported: tuple[Path, Path], episodes: list[synthetic.SyntheticEpisode], piper: PiperModel
) -> None:
    fox, _ = imported
    messages = _messages(fox)
    assert all(m.log_time == m.publish_time for m in messages)
    steps = [m for m in messages if m.topic == TOPIC_STEP]
    poses = [m for m in messages if m.topic == TOPIC_FOXGLOVE_TF]
    assert len(steps) == len(poses) == sum(LENGTHS)
    at = 0
    for episode in episodes:
        frames = slice(at, at + len(episode.states))
        at += len(episode.states)
        step_times = [m.log_time for m in steps[frames]]
        # The episode's own clock: the frames' logged timestamps from the episode's start.
        first = step_times[0]
        assert step_times == [first + round(float(s) * NS_PER_S) for s in episode.timestamps]
        transforms = [FrameTransforms.model_validate_json(m.data) for m in poses[frames]]
        assert [m.log_time for m in poses[frames]] == step_times
        states = episode.states.astype(np.float64)
        positions = forward_kinematics(piper, states)
        _, quaternions = ee_poses(piper, states)
        # The commands replayed from the first logged state, as `town replay` replays them.
        replayed = simulate(piper, episode.actions.astype(np.float64), synthetic.FPS, initial_state=states[0])
        again, again_quaternions = ee_poses(piper, replayed)
        for t, (message, time, state) in enumerate(zip(transforms, step_times, states, strict=True)):
            frame, other = message.transforms
            assert [(f.parent_frame_id, f.child_frame_id) for f in message.transforms] == [
                (WORLD_FRAME, EE_FRAME), (WORLD_FRAME, REPLAYED_FRAME)]  # fmt: skip
            assert _ns(frame.timestamp) == _ns(other.timestamp) == time
            assert (other.translation.x, other.translation.y, other.translation.z) == tuple(again[t])
            assert (other.rotation.w, other.rotation.x, other.rotation.y, other.rotation.z) == tuple(
                again_quaternions[t])  # fmt: skip
            translation = np.array([frame.translation.x, frame.translation.y, frame.translation.z])
            rotation = np.array([frame.rotation.x, frame.rotation.y, frame.rotation.z, frame.rotation.w])
            assert translation.tobytes() == positions[t].tobytes()  # the very numbers of forward_kinematics
            assert rotation[[3, 0, 1, 2]].tobytes() == quaternions[t].tobytes()
            assert np.linalg.norm(rotation) == pytest.approx(1.0, abs=1e-12)
            assert np.allclose(_rotation(rotation), _site_matrix(piper, state), atol=1e-12)
        # The hand moves and turns during the episode (by millimetres: the episodes are short and slow).
        assert np.ptp(positions, axis=0).max() > 1e-3 and np.ptp(quaternions, axis=0).max() > 1e-3


def test_the_replayed_pose_parts_from_the_logged_one_where_a_command_was_altered(
    imported: tuple[Path, Path], episodes: list[synthetic.SyntheticEpisode], piper: PiperModel
) -> None:
    fox, _ = imported
    gaps: list[float] = []
    for message in _messages(fox):
        if message.topic == TOPIC_FOXGLOVE_TF:
            logged, replayed = FrameTransforms.model_validate_json(message.data).transforms
            gaps.append(float(np.linalg.norm([logged.translation.x - replayed.translation.x,
                                              logged.translation.y - replayed.translation.y,
                                              logged.translation.z - replayed.translation.z])))  # fmt: skip
    per_episode = np.split(np.array(gaps), np.cumsum(LENGTHS)[:-1])
    for index, gap in enumerate(per_episode):
        # The logged states were simulated on this model (stored as float32): the poses agree within the tolerance.
        until = ALTERED_FRAME + 1 if index == ALTERED_EPISODE else len(gap)
        assert gap[:until].max() <= EE_TOLERANCE, (index, gap)
    # From the altered command on, the model's hand is centimetres away from the logged one: they part at the
    # step `town replay`'s comparison (physical tolerance) reports as the first divergent one.
    assert per_episode[ALTERED_EPISODE][ALTERED_FRAME + 1 :].max() > 10 * EE_TOLERANCE
    altered = episodes[ALTERED_EPISODE]
    report = replay_logged(piper, altered.actions.astype(np.float64), altered.states.astype(np.float64),
                           synthetic.FPS, joint_tolerance=TRACKING_TOLERANCE, ee_tolerance=EE_TOLERANCE)  # fmt: skip
    parted = int(np.flatnonzero(per_episode[ALTERED_EPISODE] > EE_TOLERANCE)[0])
    assert parted == report.first_divergent_step == ALTERED_FRAME + 1


def test_the_path_grows_by_one_pose_per_frame(imported: tuple[Path, Path]) -> None:
    fox, _ = imported
    messages = _messages(fox)
    at = 0
    tf = [m for m in messages if m.topic == TOPIC_FOXGLOVE_TF]
    steps = [m for m in messages if m.topic == TOPIC_STEP]
    paths = [m for m in messages if m.topic == TOPIC_FOXGLOVE_EE_PATH]
    seen = 0
    for length in LENGTHS:
        frames = range(at, at + length)
        at += length
        wanted = [i for i in range(length) if i % PATH_EVERY == 0 or i == length - 1]
        mine = paths[seen : seen + len(wanted)]
        seen += len(wanted)
        assert [m.log_time for m in mine] == [steps[frames[i]].log_time for i in wanted]
        poses = [FrameTransforms.model_validate_json(tf[k].data).transforms[0] for k in frames]
        for i, message in zip(wanted, mine, strict=True):
            path = PosesInFrame.model_validate_json(message.data)
            assert path.frame_id == WORLD_FRAME and _ns(path.timestamp) == message.log_time
            # Step i's path holds the poses of frames 0..i, oldest first: one more pose per frame.
            assert len(path.poses) == i + 1
            assert [_vector(p)[0].tolist() for p in path.poses] == [
                [f.translation.x, f.translation.y, f.translation.z] for f in poses[: i + 1]]  # fmt: skip
            assert [p.orientation for p in path.poses] == [f.rotation for f in poses[: i + 1]]
    assert seen == len(paths)  # no path message outside the episodes' frames


def test_the_trace_verifies_and_its_records_are_those_of_a_plain_import(imported: tuple[Path, Path]) -> None:
    fox, plain = imported
    report = check_file(fox)
    assert report.exit_code == 0, {k: t.offenders for k, t in report.tallies.items() if t.violations}
    assert main(["verify", str(fox)]) == 0
    with_channels, without = read_trace(fox), read_trace(plain)
    # The same records (a route's timings aside: they are the resolution's wall time).
    untimed = [[r.model_dump(exclude={"timings"}) for r in t.routes] for t in (with_channels, without)]
    assert untimed[0] == untimed[1] and with_channels.steps == without.steps
    assert with_channels.episodes == without.episodes
    assert [m.topic for m in _messages(plain) if m.topic.startswith("/foxglove/")] == []
    # One log line per route, at the route's log time (the episode's start), before the episode's steps.
    messages = _messages(fox)
    routes = [m.log_time for m in messages if m.topic == TOPIC_ROUTE]
    logs = [(m.log_time, Log.model_validate_json(m.data)) for m in messages if m.topic == TOPIC_FOXGLOVE_ROUTE_LOG]
    assert [t for t, _ in logs] == routes and len(logs) == len(LENGTHS)
    for (_, log), route in zip(logs, with_channels.routes, strict=True):
        assert log.message.startswith(f"route {route.route_id}: {route.state}")
    # The pose channels end with each episode: the episode record is at its last frame, with its last pose.
    ends = [m.log_time for m in messages if m.topic == TOPIC_EPISODE]
    last_poses = [m.log_time for m in messages if m.topic == TOPIC_FOXGLOVE_EE_PATH]
    assert set(ends) <= set(last_poses)


def test_the_cli_option_writes_the_channels(v21_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "cli.mcap"
    assert main(["import", "lerobot", str(v21_root), "--out", str(out), *POLICY_ARGS, "--foxglove"]) == 0
    topics = [m.topic for m in _messages(out)]
    assert topics.count(TOPIC_FOXGLOVE_TF) == topics.count(TOPIC_STEP) == sum(LENGTHS)
    assert main(["verify", str(out)]) == 0


def _six_value_copy(root: Path, feature: str) -> Path:
    """The v3.0 fixture with 6 values of `feature` per frame (not the PiPER's 7-layout)."""
    shutil.copytree(V3_FIXTURE, root)
    info_path = root / INFO_PATH
    info = json.loads(info_path.read_text(encoding="utf-8"))
    spec = info["features"][feature]
    spec.update(shape=[6], names=spec["names"][:6])
    info_path.write_text(json.dumps(info), encoding="utf-8")
    data = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(data)
    column = table.column_names.index(feature)
    rows = [row[:6] for row in table.column(column).to_pylist()]
    table = table.set_column(column, pa.field(feature, pa.list_(pa.float32())), pa.array(
        rows, type=pa.list_(pa.float32())))  # fmt: skip
    pq.write_table(table, data)
    return root


def _other_action_names(root: Path) -> Path:
    """The v3.0 fixture whose 7 action values are named as an end-effector command, not as the state's joints."""
    shutil.copytree(V3_FIXTURE, root)
    info_path = root / INFO_PATH
    info = json.loads(info_path.read_text(encoding="utf-8"))
    info["features"]["action"]["names"] = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
    info_path.write_text(json.dumps(info), encoding="utf-8")
    return root


@pytest.mark.parametrize("make", [lambda r: _six_value_copy(r, "action"), _other_action_names],
                         ids=["6 action values", "actions named otherwise"])  # fmt: skip
def test_actions_that_are_not_joint_commands_give_the_logged_pose_only(
    tmp_path: Path, make: Callable[[Path], Path]
) -> None:
    root = make(tmp_path / "dataset")
    out = tmp_path / "t.mcap"
    assert main(["import", "lerobot", str(root), "--out", str(out), *POLICY_ARGS, "--foxglove"]) == 0
    poses = [FrameTransforms.model_validate_json(m.data) for m in _messages(out) if m.topic == TOPIC_FOXGLOVE_TF]
    assert poses and all([f.child_frame_id for f in p.transforms] == [EE_FRAME] for p in poses)
    assert main(["verify", str(out)]) == 0


def test_foxglove_usage_errors_are_one_line_and_write_nothing(
    v21_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "t.mcap"
    six = _six_value_copy(tmp_path / "six", "observation.state")
    cases = [
        (["--model", str(tmp_path / "none.xml")], v21_root, "--model needs --foxglove"),
        (["--foxglove", "--model", str(tmp_path / "none.xml")], v21_root, "none.xml: no such file"),
        (["--foxglove"], six, "meta/info.json: field 'features.observation.state.shape': --foxglove needs the PiPER's "
         "7 joint values per frame"),  # fmt: skip
    ]
    for extra, root, message in cases:
        assert main(["import", "lerobot", str(root), "--out", str(out), *POLICY_ARGS, *extra]) == 3, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
        assert not out.exists()
    # The 6-joint dataset itself imports without the option: the refusal is --foxglove's.
    assert main(["import", "lerobot", str(six), "--out", str(out), *POLICY_ARGS]) == 0
