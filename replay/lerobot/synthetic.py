"""Scripted AgileX PiPER motions: the episodes of the LeRobot fixtures, tests and import benchmarks.

An episode is a joint-space trajectory in the *7-layout* (joint1..joint6 in rad, then the gripper's total opening in
m): minimum-jerk segments between random waypoints drawn well inside the PiPER joint ranges, with the gripper closing
on a grasp and opening on a release, as a pick-and-place would. `action` is the commanded joint target of each frame;
`observation.state` the joint state logged with it, either simulated on the PiPER MuJoCo model
(`replay.piper.simulate`, when that module is importable) or from a perfect tracker (the state of frame t is the
command of frame t-1; frame 0 starts at rest on its own command).

Everything is float32, as LeRobot stores it, so that what a dataset holds is exactly what was generated. Importing
this module needs numpy only; simulated states need `replay.piper` (mujoco, piper-control), `write_v21` lerobot 0.3.2,
and `benchmark_import` town itself, each imported when used.
"""

from __future__ import annotations

import functools
import importlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from replay.piper_report import JOINT_LIMITS, PIPER_JOINTS, STATE_NAMES

FloatArray = npt.NDArray[np.float32]
StateSource = Literal["tracker", "simulate", "auto"]

# The PiPER's 7-layout and ranges, from the mujoco-free half of replay.piper.
JOINT_RANGES = JOINT_LIMITS
# Waypoints are drawn from the middle of each range: a scripted motion never grazes a limit.
WAYPOINT_MARGIN = 0.2
# The pose every episode starts and ends at (inside the waypoint ranges): hand raised over the table, gripper open.
REST_POSE = (0.0, 0.9, -0.9, 0.0, 0.5, 0.0, 0.07)
GRIPPER_OPEN, GRIPPER_CLOSED = 0.07, 0.012
# A teleoperated-looking pace, well below the PiPER's own limits (about 3 rad/s and 30 rad/s^2).
MAX_SPEED = 1.0  # rad/s
MAX_ACCELERATION = 5.0  # rad/s^2
SCRIPT_SEGMENTS = 5  # minimum-jerk segments of `piper_motion`
FPS = 30
ROBOT_TYPE = "piper"
STATE_FEATURE, ACTION_FEATURE = "observation.state", "action"
# pi0.5-style tasks. The strict `town` gate with the default memory resolves each of them to itself, so that a
# dataset logging them verifies clean (tests rely on it).
TASKS = (
    "put the white mug on the plate",
    "pick up the banana and place it in the basket",
    "put the bowl on the plate",
    "put the red block in the bowl",
)
SCENES = ("kitchen", "desk")
METHODS = ("town", "base")


@dataclass(frozen=True)
class SyntheticEpisode:
    """One scripted episode: what a LeRobot dataset logs for it."""

    index: int
    task: str
    success: bool
    scene: str
    method: str
    # (frames, 7) float32: commanded joint targets.
    actions: FloatArray
    # (frames, 7) float32: joint states logged with each command.
    states: FloatArray

    @property
    def timestamps(self) -> FloatArray:
        """Seconds since the episode started, frame_index / fps as LeRobot's writers compute them."""
        return (np.arange(len(self.actions)) / FPS).astype(np.float32)


def minimum_jerk(waypoints: npt.ArrayLike, frames: int) -> npt.NDArray[np.float64]:
    """`frames` samples through `waypoints` (rows), minimum-jerk on each segment: zero velocity at every waypoint."""
    points = np.asarray(waypoints, dtype=np.float64)
    if points.ndim != 2 or len(points) < 2 or frames < len(points):
        raise ValueError(f"need >= 2 waypoint rows and frames >= waypoints, got {points.shape} and {frames}")
    segments = len(points) - 1
    # Position along the whole path in segment units, from the first waypoint (0) to the last (segments).
    u = np.linspace(0.0, segments, frames)
    seg = np.minimum(u.astype(int), segments - 1)
    tau = u - seg
    s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
    start, end = points[seg], points[seg + 1]
    result: npt.NDArray[np.float64] = start + (end - start) * s[:, None]
    return result


def _inner_range(name: str) -> tuple[float, float]:
    """A joint's range less `WAYPOINT_MARGIN` of it at each end."""
    low, high = JOINT_RANGES[name]
    pad = (high - low) * WAYPOINT_MARGIN
    return low + pad, high - pad


def piper_motion(rng: np.random.Generator, frames: int) -> FloatArray:
    """A pick-and-place-like command trajectory at `FPS`: rest, approach, grasp, carry, release, rest.

    The pick and place poses lie within `max_excursion(frames)` of the rest pose, so that no joint exceeds
    `MAX_SPEED` or `MAX_ACCELERATION` however short the episode.
    """
    rest = np.asarray(REST_POSE[:6])
    reach = max_excursion(frames)
    bounds = np.array([_inner_range(j) for j in PIPER_JOINTS])
    # Each pose within reach / 2 of rest: any two poses of the script are then within `reach` of each other.
    arm = [np.clip(rest + rng.uniform(-0.5, 0.5, 6) * reach, bounds[:, 0], bounds[:, 1]) for _ in range(2)]
    # (arm pose, gripper opening) per waypoint: the gripper changes only while the arm dwells at a pick or place.
    script = [
        (rest, GRIPPER_OPEN),
        (arm[0], GRIPPER_OPEN),
        (arm[0], GRIPPER_CLOSED),
        (arm[1], GRIPPER_CLOSED),
        (arm[1], GRIPPER_OPEN),
        (rest, GRIPPER_OPEN),
    ]
    waypoints = np.array([[*pose, grip] for pose, grip in script])
    return minimum_jerk(waypoints, frames).astype(np.float32)


def max_excursion(frames: int, segments: int = SCRIPT_SEGMENTS) -> float:
    """The largest joint move (rad) one minimum-jerk segment of an episode of `frames` may make within the limits."""
    duration = frames / segments / FPS
    # A minimum-jerk move of D in T peaks at 1.875 D / T in speed and 5.77 D / T^2 in acceleration.
    return min(MAX_SPEED * duration / 1.875, MAX_ACCELERATION * duration**2 / 5.77)


def tracked_states(actions: FloatArray) -> FloatArray:
    """States of a perfect tracker: frame t's state is frame t-1's command (frame 0's is its own)."""
    states = np.empty_like(actions)
    states[0] = actions[0]
    states[1:] = actions[:-1]
    return states


@functools.cache
def _piper() -> Any:
    """`replay.piper` when it imports and has `simulate` and `load_piper_model`, else None (tried once)."""
    # Tried once: a failed import can leave half-initialised packages behind that a second attempt would accept.
    try:
        module = importlib.import_module("replay.piper")
    except ImportError:  # not written yet, or mujoco (or town's own dependencies) missing in this virtualenv
        return None
    return module if hasattr(module, "simulate") and hasattr(module, "load_piper_model") else None


@functools.cache
def _piper_model() -> Any:
    """The default PiPER model, loaded once."""
    return _piper().load_piper_model()


def simulated_states(actions: FloatArray, fps: float = FPS) -> FloatArray | None:
    """States from `replay.piper.simulate` on the default PiPER model (arm at rest on the first command), or None
    when that module is not importable."""
    if _piper() is None:
        return None
    states = _piper().simulate(_piper_model(), actions.astype(np.float64), float(fps))
    return np.asarray(states, dtype=np.float32)


def state_source(requested: StateSource) -> Literal["tracker", "simulate"]:
    """Which states `episodes(states=requested)` logs: "auto" is "simulate" when replay.piper is importable."""
    if requested != "auto":
        return requested
    return "tracker" if _piper() is None else "simulate"


def episodes(
    count: int,
    frames: int | Sequence[int],
    *,
    seed: int = 0,
    states: StateSource = "tracker",
    tasks: Sequence[str] = TASKS,
) -> list[SyntheticEpisode]:
    """`count` scripted episodes, deterministic in `seed`; tasks, scenes and methods cycle, success alternates."""
    source = state_source(states)
    lengths = [frames] * count if isinstance(frames, int) else list(frames)
    if len(lengths) != count:
        raise ValueError(f"{count} episodes but {len(lengths)} lengths")
    rng = np.random.default_rng(seed)
    result = []
    for index, length in enumerate(lengths):
        actions = piper_motion(rng, length)
        logged = simulated_states(actions) if source == "simulate" else tracked_states(actions)
        if logged is None:
            raise RuntimeError("replay.piper.simulate is not importable: pass states='tracker'")
        result.append(
            SyntheticEpisode(
                index=index,
                task=tasks[index % len(tasks)],
                # Every third episode fails, so that both outcomes appear in a handful of episodes.
                success=index % 3 != 2,
                scene=SCENES[index % len(SCENES)],
                method=METHODS[(index // 2) % len(METHODS)],
                actions=actions,
                states=logged,
            )
        )
    return result


def features() -> dict[str, dict[str, Any]]:
    """The LeRobot `features` of a PiPER dataset without cameras: the 7-layout state and action."""
    spec = {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)}
    return {STATE_FEATURE: dict(spec), ACTION_FEATURE: dict(spec)}


def write_v21(root: Path, episodes: Sequence[SyntheticEpisode], *, repo_id: str = "town/piper_v21") -> None:
    """Write `episodes` at `root` (which must not exist) with lerobot 0.3.2's own v2.1 writer, extras included.

    The writer has no hook for per-episode extras: `success`, `scene` and `method` are added to the lines of
    `meta/episodes.jsonl` after the last episode is saved.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.utils import EPISODES_PATH

    dataset = LeRobotDataset.create(
        repo_id, fps=FPS, features=features(), root=root, robot_type=ROBOT_TYPE, use_videos=False
    )
    for episode in episodes:
        for state, action in zip(episode.states, episode.actions, strict=True):
            dataset.add_frame({STATE_FEATURE: state, ACTION_FEATURE: action}, task=episode.task)
        dataset.save_episode()
    path = root / EPISODES_PATH
    by_index = {e.index: e for e in episodes}
    lines = []
    for line in path.read_text(encoding="utf-8").splitlines():
        entry = json.loads(line)
        extra = by_index[entry["episode_index"]]
        entry.update(success=extra.success, scene=extra.scene, method=extra.method)
        lines.append(json.dumps(entry, ensure_ascii=False))
    path.write_text("".join(f"{line}\n" for line in lines), encoding="utf-8")


def benchmark_import(
    episodes_count: int = 100, frames: int = 600, *, workdir: Path | None = None, town: Any = None
) -> dict[str, float]:
    """Time importing a synthetic v2.1 dataset of `episodes_count` x `frames` written by lerobot 0.3.2.

    Returns seconds for writing the dataset (`write_s`), importing it into a trace cold (`import_s`: lerobot's
    first load converts the parquet files into its cache), reading it again warm (`read_s`), and the import's
    `rows_per_s`. `town` (a `TownInterface` with the pi05 renderer) is built before timing when not given, so that
    loading the text encoder is not counted. `workdir` defaults to a temporary folder, removed afterwards.
    """
    import tempfile
    import time

    from replay.lerobot.dataset import read_dataset
    from replay.lerobot.importer import import_lerobot
    from town_core.config import TownConfig
    from town_core.interface import TownInterface

    town = town or TownInterface(TownConfig(renderer="pi05"))
    with tempfile.TemporaryDirectory(dir=workdir) as scratch:
        root, out = Path(scratch) / "dataset", Path(scratch) / "imported.mcap"
        start = time.perf_counter()
        write_v21(root, episodes(episodes_count, frames, seed=1), repo_id="town/piper_bench")
        written = time.perf_counter()
        result = import_lerobot(
            root, out, policy_id="pi05-piper-bench", policy_sha256="0" * 64, town=town, progress=False
        )
        imported = time.perf_counter()
        read_dataset(root)
        read = time.perf_counter()
    import_s = imported - written
    return {
        "episodes": float(result.episodes),
        "rows": float(result.steps),
        "write_s": written - start,
        "import_s": import_s,
        "read_s": read - imported,
        "rows_per_s": result.steps / import_s,
    }
