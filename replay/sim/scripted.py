"""A scripted pick-and-place controller for the gantry gripper, driven only by proprioception.

It knows the catalogue's fixed dimensions and two targets (where to pick, where to place); it never touches the
simulator. Each phase moves a commanded point toward a waypoint at a capped speed and ends when the gripper has
arrived (proprio within tolerance) and a minimum dwell has passed, or when the phase times out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from replay.sim.objects import CATALOGUE
from replay.sim.scene import MAX_OPENING, PARK_XYZ, WORKSPACE_HIGH, WORKSPACE_LOW

Action = tuple[float, float, float, float, float]

PARK_POSE: Action = (*PARK_XYZ, 0.0, 0.0)  # out of the overhead camera's view, fingers open
CONTROL_DT = 0.05  # the environment's control period
Z_SAFE = 0.24  # fingertips this high clear every object standing on the table
CARRY_BOTTOM = 0.20  # a carried object's bottom travels this high
DROP = 0.008  # release with the object's bottom this far above where it will rest
PAD_CLEARANCE = 0.015  # each pad this far from the object while descending onto it
RELEASE_CLEARANCE = 0.012  # each pad opens this far from the object on release (stays inside containers)
SPEED_TRAVEL = 0.5  # m/s
SPEED_LIFT = 0.3
SPEED_DESCEND = 0.15
SPEED_YAW = 3.0  # rad/s
TOL = 0.01  # arrival tolerance, m
TOL_FINE = 0.005
CLOSE_STEPS = 12
OPEN_STEPS = 8
PHASE_TIMEOUT = 60
_RELATIONS = ("on", "in")


@dataclass(frozen=True)
class Target:
    """Where an object is (pick) or goes (place): footprint centre x, y and top height z_top (m), class, relation.

    `relation` matters for the place target: "On" (rest on the receptacle's top) or "In" (inside the container);
    it is read case-insensitively. `yaw` (rad, optional) is the pick object's heading: boxes and mugs are grasped
    across their narrow side when it is known; 0 assumes the object is aligned with the table.
    """

    x: float
    y: float
    z_top: float
    cls: str
    relation: str = "On"
    yaw: float = 0.0


@dataclass(frozen=True)
class _Phase:
    name: str
    xyz: tuple[float, float, float] | None  # None: stay where the previous phase ended, rising to at least z
    grip: float
    speed: float
    tol: float = TOL
    dwell: int = 0
    yaw: float = 0.0


def grip_for(opening: float) -> float:
    """The grip command whose finger target leaves `opening` metres between the pads."""
    return min(max(1.0 - opening / MAX_OPENING, 0.0), 1.0)


def grasp_yaw(cls: str, yaw: float) -> float:
    """The hand yaw that closes the fingers across an object of class `cls` turned by `yaw` (in [-pi/2, pi/2))."""
    if CATALOGUE[cls].shape not in ("box", "mug"):
        return 0.0  # round: any yaw grasps, and turning costs time
    # Fingers close along the hand's y; a box's narrow side is its y, and it is symmetric under half turns.
    return (yaw + math.pi / 2) % math.pi - math.pi / 2


def _clip_z(z: float) -> float:
    return min(max(z, WORKSPACE_LOW[2]), WORKSPACE_HIGH[2])


class PickPlaceController:
    """Pick the object at `pick` and put it at `place`: above pick, descend, close, lift, move above place,
    descend to the release height, open, lift, park out of view. Deterministic; `done` once parked."""

    def __init__(self, pick: Target, place: Target) -> None:
        for t in (pick, place):
            if t.cls not in CATALOGUE:
                raise ValueError(f"unknown class {t.cls!r}")
            if not all(math.isfinite(v) for v in (t.x, t.y, t.z_top)):
                raise ValueError(f"target position must be finite: {t}")
        if place.relation.lower() not in _RELATIONS:
            raise ValueError(f"place relation must be On or In, got {place.relation!r}")
        self.pick, self.place = pick, place
        self.done = False
        self._phases = self._plan()
        self._k = 0
        self._n = 0
        self._cmd: list[float] | None = None

    @property
    def phase(self) -> str:
        """The name of the current phase ("done" once parked)."""
        return "done" if self.done else self._phases[self._k].name

    def _plan(self) -> list[_Phase]:
        pick, place = self.pick, self.place
        pc, qc = CATALOGUE[pick.cls], CATALOGUE[place.cls]
        tip_grasp = _clip_z(pick.z_top - pc.grasp_depth)
        above_bottom = tip_grasp - (pick.z_top - pc.height)  # fingertips above the carried object's bottom
        # Where the object's bottom comes to rest: on the receptacle's top, or on the container's inner floor.
        rest = place.z_top - qc.height + qc.floor if place.relation.lower() == "in" else place.z_top
        tip_release = _clip_z(rest + DROP + above_bottom)
        z_carry = _clip_z(max(CARRY_BOTTOM, place.z_top + 0.05) + above_bottom)
        z_retreat = _clip_z(max(Z_SAFE, rest + pc.height + 0.04, z_carry))
        g_pre = grip_for(pc.grip_width + 2 * PAD_CLEARANCE)
        g_rel = grip_for(pc.grip_width + 2 * RELEASE_CLEARANCE)
        px, py, qx, qy = pick.x, pick.y, place.x, place.y
        w = grasp_yaw(pick.cls, pick.yaw)
        return [
            _Phase("rise", None, g_pre, SPEED_LIFT, yaw=w),
            _Phase("above_pick", (px, py, Z_SAFE), g_pre, SPEED_TRAVEL, yaw=w),
            _Phase("approach", (px, py, _clip_z(max(pick.z_top + 0.03, tip_grasp))), g_pre, SPEED_TRAVEL, yaw=w),
            _Phase("descend", (px, py, tip_grasp), g_pre, SPEED_DESCEND, TOL_FINE, yaw=w),
            _Phase("close", (px, py, tip_grasp), 1.0, SPEED_DESCEND, TOL_FINE, CLOSE_STEPS, yaw=w),
            _Phase("lift", (px, py, z_carry), 1.0, SPEED_LIFT, yaw=w),
            _Phase("above_place", (qx, qy, z_carry), 1.0, SPEED_TRAVEL, yaw=w),
            _Phase("lower", (qx, qy, tip_release), 1.0, SPEED_DESCEND, TOL_FINE, yaw=w),
            _Phase("open", (qx, qy, tip_release), g_rel, SPEED_DESCEND, TOL_FINE, OPEN_STEPS, yaw=w),
            _Phase("retreat", (qx, qy, z_retreat), g_rel, SPEED_LIFT, yaw=w),
            _Phase("park", PARK_XYZ, PARK_POSE[4], SPEED_TRAVEL),
        ]

    def action(self, proprio: Sequence[float]) -> Action:
        """The next (x, y, z, yaw, grip) target given proprio [x, y, z, yaw, finger_opening]."""
        if len(proprio) < 4:
            raise ValueError(f"proprio must be [x, y, z, yaw, opening], got {proprio!r}")
        pos = [float(v) for v in proprio[:4]]
        if self._cmd is None:
            self._cmd = pos[:]
        if self.done:
            return PARK_POSE
        phase = self._phases[self._k]
        wp = phase.xyz if phase.xyz is not None else (self._cmd[0], self._cmd[1], max(self._cmd[2], Z_SAFE))
        step = phase.speed * CONTROL_DT
        for i in range(3):
            delta = wp[i] - self._cmd[i]
            self._cmd[i] = wp[i] if abs(delta) <= step else self._cmd[i] + math.copysign(step, delta)
        yaw_step, dyaw = SPEED_YAW * CONTROL_DT, phase.yaw - self._cmd[3]
        self._cmd[3] = phase.yaw if abs(dyaw) <= yaw_step else self._cmd[3] + math.copysign(yaw_step, dyaw)
        out: Action = (self._cmd[0], self._cmd[1], self._cmd[2], self._cmd[3], phase.grip)
        self._n += 1
        commanded = all(self._cmd[i] == wp[i] for i in range(3)) and self._cmd[3] == phase.yaw
        reached = all(abs(pos[i] - wp[i]) < phase.tol for i in range(3)) and abs(pos[3] - phase.yaw) < 0.05
        arrived = commanded and reached
        if (arrived and self._n > phase.dwell) or self._n >= PHASE_TIMEOUT:
            self._k += 1
            self._n = 0
            if self._k == len(self._phases):
                self.done = True
        return out
