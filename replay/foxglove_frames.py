"""An episode's camera frames and end-effector pose and path on the optional Foxglove channels.

Per step the gripper's pose in the world (`foxglove.FrameTransforms`, `world` -> `ee`), and the path so far
(`foxglove.PosesInFrame`) every `PATH_EVERY` steps and at the episode's end: the path grows with the episode, so
writing it every step would cost quadratically (`PoseChannels`, shared by both writers). A simulated episode
(`town eval --images`, `EpisodeFrames`) also gets the policy's own camera view (the overhead image it observed) as a
PNG `foxglove.CompressedImage` every `image_every` steps, each message at the step's time on the sim clock; an
imported PiPER episode (`town import lerobot --foxglove`, `replay.lerobot.importer`) gets the pose of its logged
joint state by forward kinematics (`replay.piper.ee_poses`), at the frame's logged time. The records are
unchanged: these messages are not records.
"""

from __future__ import annotations

import base64
import io
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from schema.constants import TOPIC_FOXGLOVE_CAMERA, TOPIC_FOXGLOVE_EE_PATH, TOPIC_FOXGLOVE_TF
from schema.foxglove import (
    CompressedImage,
    FoxgloveMessage,
    FrameTransform,
    FrameTransforms,
    Pose,
    PosesInFrame,
    Quaternion,
    Time,
    Vector3,
)
from schema.foxglove import time_of_ns as _time_of_ns

if TYPE_CHECKING:
    from replay.sim.env import TabletopEnv
    from town_core.recording import RecordedEpisode

WORLD_FRAME, EE_FRAME, CAMERA_FRAME = "world", "ee", "overhead"
# An imported PiPER episode's logged commands replayed on the arm model (`town replay`'s replay): where the hand
# would have been, next to where the logged state puts it (`EE_FRAME`).
REPLAYED_FRAME = "ee_replayed"
# The gripper body of the tabletop scene (`replay.sim.scene`).
EE_BODY = "hand"
# Steps between two messages of the path so far (0.5 s at 20 Hz).
PATH_EVERY = 10


def png_bytes(image: np.ndarray[Any, Any]) -> bytes:
    """PNG bytes of an RGB uint8 image (PIL, optimised off: the frames are many and zstd compresses them again)."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buffer, format="PNG", compress_level=6)
    return buffer.getvalue()


# Writes one message on a Foxglove topic; the caller has bound the log time.
Write = Callable[[str, FoxgloveMessage], None]


def pose_of(position: Sequence[float], quaternion_wxyz: Sequence[float]) -> Pose:
    """A `Pose` from a position and a quaternion in MuJoCo's w, x, y, z order."""
    x, y, z = (float(v) for v in position)
    w, qx, qy, qz = (float(v) for v in quaternion_wxyz)
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=w))


def ee_pose(env: TabletopEnv) -> Pose:
    """The gripper body's pose in the world frame of the simulator's current state."""
    import mujoco

    body = int(mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, EE_BODY))
    return pose_of(env.data.xpos[body], env.data.xquat[body])


class PoseChannels:
    """One episode's end-effector pose (`/foxglove/tf`) and its path so far (`/foxglove/ee_path`)."""

    def __init__(self) -> None:
        self._path: list[Pose] = []

    def pose(self, write: Write, stamp: Time, pose: Pose, replayed: Pose | None = None) -> None:
        """Write one step's pose (`world` -> `ee`), and `replayed` (`world` -> `ee_replayed`) in the same message
        if given; add `pose` to the path."""
        self._path.append(pose)
        frames = ((EE_FRAME, pose),) if replayed is None else ((EE_FRAME, pose), (REPLAYED_FRAME, replayed))
        write(TOPIC_FOXGLOVE_TF, FrameTransforms(transforms=tuple(FrameTransform(
            timestamp=stamp, parent_frame_id=WORLD_FRAME, child_frame_id=child, translation=p.position,
            rotation=p.orientation) for child, p in frames)))  # fmt: skip

    @property
    def poses(self) -> int:
        """Poses in the path so far."""
        return len(self._path)

    def path(self, write: Write, stamp: Time) -> None:
        """Write the path so far, oldest pose first (nothing before the first pose)."""
        if self._path:
            write(TOPIC_FOXGLOVE_EE_PATH, PosesInFrame(timestamp=stamp, frame_id=WORLD_FRAME,
                                                       poses=tuple(self._path)))  # fmt: skip


class EpisodeFrames:
    """Writes one simulated episode's Foxglove camera, pose and path messages, one `step` call per control step."""

    def __init__(self, episode: RecordedEpisode, *, image_every: int, control_dt: float) -> None:
        if image_every < 1:
            raise ValueError(f"image_every must be >= 1, got {image_every}")
        self._episode = episode
        self._every = image_every
        self._dt = control_dt
        self._poses = PoseChannels()

    def _writer(self, time_s: float) -> Write:
        return lambda topic, message: self._episode.write_foxglove(topic, message, time_s)

    def step(self, env: TabletopEnv, observation: Any, t: int) -> None:
        """Write step `t`'s messages: `observation` is what the policy saw, `env` still in that state."""
        time_s = t * self._dt
        stamp = _time_of_ns(self._episode.log_time(time_s))
        write = self._writer(time_s)
        self._poses.pose(write, stamp, ee_pose(env))
        if t % self._every == 0:
            data = base64.b64encode(png_bytes(observation["image"])).decode("ascii")
            write(TOPIC_FOXGLOVE_CAMERA, CompressedImage(timestamp=stamp, frame_id=CAMERA_FRAME, data=data,
                                                         format="png"))  # fmt: skip
        if t % PATH_EVERY == 0:
            self._poses.path(write, stamp)

    def finish(self, t: int) -> None:
        """Write the whole path at the episode's end (after `t` steps)."""
        if self._poses.poses:
            time_s = t * self._dt
            self._poses.path(self._writer(time_s), _time_of_ns(self._episode.log_time(time_s)))
