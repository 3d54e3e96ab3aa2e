"""Checks of a PiPER command stream and the end-effector path plot, on plain arrays (no model needed).

`replay.piper` builds its `PiperReplayReport` from these; they are here only to keep that module short.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schema.outputs import StagedFile

# The 7-layout of a PiPER state or command (joint1..joint6 in rad, then the gripper opening in m),
# here rather than in replay.piper so that code generating motions needs no mujoco.
PIPER_JOINTS = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")
# Names of the 7-layout's columns, in order.
STATE_NAMES = (*PIPER_JOINTS, "gripper")
GRIPPER_MAX = 0.08  # m: total opening, both fingers at 0.04
# The ranges of piper-control's MJCF (they match the PiPER datasheet's +-154, 0..195, -175..0, +-106, +-75, +-100 deg);
# reports use the loaded model's own ranges, which for the default model are these.
JOINT_LIMITS: dict[str, tuple[float, float]] = {
    "joint1": (-2.687, 2.687),
    "joint2": (0.0, 3.4),
    "joint3": (-3.05, 0.0),
    "joint4": (-1.85, 1.85),
    "joint5": (-1.3, 1.3),
    "joint6": (-1.75, 1.75),
    "gripper": (0.0, GRIPPER_MAX),
}

# Joint speed limits (rad/s) from the PiPER datasheet: 180, 195, 180, 225, 225, 225 deg/s. A commanded step faster
# than this cannot be followed by the arm: its servo lags and the logged state parts from the command.
SPEED_LIMITS: dict[str, float] = {
    "joint1": math.radians(180.0),
    "joint2": math.radians(195.0),
    "joint3": math.radians(180.0),
    "joint4": math.radians(225.0),
    "joint5": math.radians(225.0),
    "joint6": math.radians(225.0),
}
# Commanded joint acceleration limit (rad/s^2), the same for every joint. The datasheet gives none; 30 rad/s^2 takes
# a joint from rest to ~3 rad/s (its top speed) in 0.1 s, i.e. three 30 Hz frames: anything more abrupt is a jolt
# (a teleoperation glitch, a dropped frame), not motion. A smooth 1 rad move in 1 s peaks at 5.8 rad/s^2, far below;
# sensor-level jitter of 1 mrad per frame at 30 Hz makes ~2 rad/s^2 of second-difference noise, also far below.
ACCELERATION_LIMIT = 30.0


@dataclass(frozen=True)
class LimitViolation:
    """A joint outside its range in the commands (`source` "action") or the logged states ("state")."""

    joint: str
    source: str
    first_t: int  # first step outside
    count: int  # steps outside
    worst: float  # largest distance beyond the range (rad; m for the gripper)


@dataclass(frozen=True)
class Spike:
    """A finite-difference velocity (rad/s) or acceleration (rad/s^2) of a commanded joint beyond its limit."""

    joint: str
    t: int  # the step whose command completes the difference (velocity: t-1 -> t; acceleration: t-2, t-1 -> t)
    value: float  # signed


def limit_violations(values: np.ndarray, names: Sequence[str], limits: Mapping[str, tuple[float, float]],
                     source: str, slack: Mapping[str, float] | None = None) -> list[LimitViolation]:  # fmt: skip
    """One `LimitViolation` per column of `values` (T x len(names)) that leaves [low - slack, high + slack] anywhere.

    Promises: columns in `names` order, only those named in `limits`; `worst` is measured from the range itself.
    """
    found: list[LimitViolation] = []
    for column, name in enumerate(names):
        if name not in limits:
            continue
        low, high = limits[name]
        allowed = 0.0 if slack is None else slack.get(name, 0.0)
        x = values[:, column]
        beyond = np.maximum(np.maximum(low - x, x - high), 0.0)
        outside = np.flatnonzero(beyond > allowed)
        if outside.size:
            found.append(LimitViolation(name, source, int(outside[0]), int(outside.size), float(beyond.max())))
    return found


def spikes(commands: np.ndarray, names: Sequence[str], fps: float) -> tuple[list[Spike], list[Spike]]:
    """(velocity spikes, acceleration spikes) of the columns of `commands` (T x len(names)) named in `SPEED_LIMITS`.

    Promises: backward differences at `fps`; a spike is strictly beyond its limit; sorted by step, then joint order.
    """
    velocity: list[Spike] = []
    acceleration: list[Spike] = []
    for column, name in enumerate(names):
        if name not in SPEED_LIMITS:
            continue
        v = np.diff(commands[:, column]) * fps  # v[i] is the speed from step i to i + 1
        a = np.diff(v) * fps  # a[i] completes at step i + 2
        velocity += [Spike(name, int(i) + 1, float(v[i])) for i in np.flatnonzero(np.abs(v) > SPEED_LIMITS[name])]
        acceleration += [Spike(name, int(i) + 2, float(a[i])) for i in np.flatnonzero(np.abs(a) > ACCELERATION_LIMIT)]
    order = {name: i for i, name in enumerate(names)}
    return (sorted(velocity, key=lambda s: (s.t, order[s.joint])),
            sorted(acceleration, key=lambda s: (s.t, order[s.joint])))  # fmt: skip


def plot_paths(logged: np.ndarray, replayed: np.ndarray, out: Path, title: str) -> Path:
    """Write a PNG of two T x 3 end-effector paths (m) seen from above (x-y) and from the side (x-z); return `out`.

    Promises: the parent folder is created; axes are labelled in metres with equal scales; no global pyplot state
    is touched (an Agg canvas of its own); no timestamp or version is written into the file.
    """
    # Imported here: replaying without plotting should not pay for matplotlib.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(10.0, 4.8), dpi=100)
    FigureCanvasAgg(figure)
    for index, (axis, label) in enumerate(((1, "y"), (2, "z"))):
        ax = figure.add_subplot(1, 2, index + 1)
        ax.plot(logged[:, 0], logged[:, axis], "-", color="tab:blue", label="logged")
        ax.plot(replayed[:, 0], replayed[:, axis], "--", color="tab:orange", label="replayed")
        ax.plot(logged[:1, 0], logged[:1, axis], "o", color="tab:blue", label="start")
        ax.set_xlabel("x (m)")
        ax.set_ylabel(f"{label} (m)")
        ax.set_title(f"x-{label}")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize="small")
    figure.suptitle(title)
    out.parent.mkdir(parents=True, exist_ok=True)
    # Written beside `out` and renamed over it once complete (`schema.outputs`).
    with StagedFile(out, force=True) as staged:
        figure.savefig(staged.path, format="png", metadata={"Software": None})
    return out
