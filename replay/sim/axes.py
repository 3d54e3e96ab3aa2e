"""The seven perturbation axes (as in LIBERO-Plus) and their seed-drawn severities.

Each axis changes one thing. A severity s in [0.15, 1] is drawn from the seed and scales the axis's maximum, so a
cell spans mild to hard. The policy always assumes the nominal camera, light and colours: camera, light, background
and noise act through perception; robot and layout change the initial physical state; language changes nothing here
(the instruction is rewritten elsewhere).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from replay.sim.scene import (
    MAX_OPENING,
    NOMINAL_CAMERA_POS,
    NOMINAL_FLOOR_RGBA,
    NOMINAL_TABLE_RGBA,
    PARK_XYZ,
    Pose5,
    Rgba,
    Vec3,
    Visuals,
)

AXES = ("camera", "robot", "language", "light", "background", "noise", "layout")
CELL_AXES = ("none", *AXES)

SEVERITY_RANGE = (0.15, 1.0)
# The camera orbits the table centre (moved along the sphere through its nominal pose and re-aimed at the centre, as
# LIBERO-Plus moves viewpoints around the scene) and rolls about its optical axis. A 5 cm orbit tilts it by 2.4 deg.
CAMERA_MAX_OFFSET = 0.05  # metres
CAMERA_MAX_ROLL = 5.0  # degrees
CAMERA_MAX_AIM = 0.05  # m: the point it is re-aimed at moves off the centre this far (a further 2.4 deg of tilt)
CAMERA_LOOK_AT: Vec3 = (0.0, 0.0, 0.0)
LIGHT_MAX_SCALE = 0.3  # intensity x (1 +- 0.3 s)
LIGHT_MAX_TINT = 0.12  # per-channel gain 1 +- 0.12 s
LIGHT_MAX_TILT = 60.0  # degrees of the scene light's direction away from vertical
BACKGROUND_MAX_SHIFT = 0.35  # RGB distance of the new table colour from the nominal one
NOISE_MAX_SIGMA = 20.0  # uint8 units
DEPTH_NOISE_MAX_SIGMA = 0.004  # metres
# Where the robot axis may start the gripper: (x, y, z, yaw) ranges; z keeps the fingers above every object.
ROBOT_START_LOW = (-0.30, -0.30, 0.24, -1.2)
ROBOT_START_HIGH = (0.30, 0.30, 0.40, 1.2)


@dataclass(frozen=True)
class Perturbation:
    """What one axis changed in one episode, and how much. Defaults are the nominal values (no change)."""

    axis: str
    seed: int
    severity: float = 0.0
    camera_offset: Vec3 = (0.0, 0.0, 0.0)
    camera_tilt_deg: float = 0.0  # of the optical axis from vertical, implied by the orbit
    camera_roll_deg: float = 0.0
    camera_aim: Vec3 = CAMERA_LOOK_AT  # the table point the camera looks at
    robot_start: Pose5 | None = None  # x, y, z, yaw, finger opening (m)
    light_scale: float = 1.0
    light_tint: Vec3 = (1.0, 1.0, 1.0)
    light_tilt_deg: float = 0.0
    light_azimuth_deg: float = 0.0
    table_rgba: Rgba = NOMINAL_TABLE_RGBA
    floor_rgba: Rgba = NOMINAL_FLOOR_RGBA
    noise_sigma: float = 0.0
    depth_noise_sigma: float = 0.0
    wide_layout: bool = False

    def as_dict(self) -> dict[str, Any]:
        """The axis, seed and severity, plus every field that differs from its nominal value (JSON-ready)."""
        out: dict[str, Any] = {"axis": self.axis, "seed": self.seed, "severity": self.severity}
        nominal = Perturbation(self.axis, self.seed)
        values = asdict(self)
        for f in fields(self):
            if f.name not in out and getattr(self, f.name) != getattr(nominal, f.name):
                v = values[f.name]
                out[f.name] = list(v) if isinstance(v, tuple) else v
        return out


def _unit(rng: np.random.Generator, n: int) -> np.ndarray[Any, np.dtype[np.float64]]:
    v = rng.normal(size=n)
    return v / float(np.linalg.norm(v))


def perturbation(axis: str, seed: int) -> Perturbation:
    """The perturbation of `axis` for `seed` (a pure function of both); ValueError on an unknown axis."""
    if axis not in CELL_AXES:
        raise ValueError(f"unknown axis {axis!r}; valid axes: {', '.join(CELL_AXES)}")
    if axis in ("none", "language"):
        return Perturbation(axis, seed)
    rng = np.random.default_rng([seed & 0xFFFFFFFFFFFFFFFF, zlib.crc32(axis.encode()), 4])
    s = round(float(rng.uniform(*SEVERITY_RANGE)), 4)
    p = Perturbation(axis, seed, s)
    if axis == "camera":
        look, nominal = np.array(CAMERA_LOOK_AT), np.array(NOMINAL_CAMERA_POS)
        radius = float(np.linalg.norm(nominal - look))
        shifted = nominal - look + np.array([*(_unit(rng, 2) * CAMERA_MAX_OFFSET * s), 0.0])
        pos = look + shifted / float(np.linalg.norm(shifted)) * radius
        off = tuple(round(float(v), 6) for v in pos - nominal)
        roll = CAMERA_MAX_ROLL * s * float(rng.choice([-1.0, 1.0]))
        aim = tuple(round(float(v), 6) for v in look + np.array([*(_unit(rng, 2) * CAMERA_MAX_AIM * s), 0.0]))
        axis_dir = pos - np.array(aim)
        tilt = math.degrees(math.acos(min(1.0, float(axis_dir[2]) / float(np.linalg.norm(axis_dir)))))
        return _replace(p, camera_offset=off, camera_tilt_deg=round(tilt, 4), camera_roll_deg=round(roll, 4),
                        camera_aim=aim)  # fmt: skip
    if axis == "robot":
        lo, hi = np.array(ROBOT_START_LOW), np.array(ROBOT_START_HIGH)
        far = rng.uniform(lo, hi)
        park = np.array([*PARK_XYZ, 0.0])
        pose = park + s * (far - park)  # severity: how far from the nominal start
        opening = MAX_OPENING * (1.0 - s * float(rng.uniform(0, 1)))
        start = tuple(round(float(v), 5) for v in (*pose, opening))
        return _replace(p, robot_start=start)
    if axis == "light":
        scale = 1.0 + LIGHT_MAX_SCALE * s * float(rng.choice([-1.0, 1.0])) * float(rng.uniform(0.5, 1.0))
        tint = tuple(round(1.0 + LIGHT_MAX_TINT * s * float(v), 4) for v in rng.uniform(-1, 1, 3))
        return _replace(p, light_scale=round(scale, 4), light_tint=tint, light_tilt_deg=round(LIGHT_MAX_TILT * s, 3),
                        light_azimuth_deg=round(float(rng.uniform(0, 360)), 3))  # fmt: skip
    if axis == "background":
        table = np.clip(np.array(NOMINAL_TABLE_RGBA[:3]) + _unit(rng, 3) * BACKGROUND_MAX_SHIFT * s, 0.05, 0.95)
        floor = np.clip(np.array(NOMINAL_FLOOR_RGBA[:3]) + _unit(rng, 3) * 0.3 * s, 0.0, 1.0)
        return _replace(p, table_rgba=(*(round(float(v), 4) for v in table), 1.0),
                        floor_rgba=(*(round(float(v), 4) for v in floor), 1.0))  # fmt: skip
    if axis == "noise":
        return _replace(p, noise_sigma=round(NOISE_MAX_SIGMA * s, 4), depth_noise_sigma=round(
            DEPTH_NOISE_MAX_SIGMA * s * float(rng.uniform(0, 1)), 6))  # fmt: skip
    return _replace(p, wide_layout=True)


def _replace(p: Perturbation, **changes: Any) -> Perturbation:
    return Perturbation(**{**{f.name: getattr(p, f.name) for f in fields(p)}, **changes})


def visuals_for(p: Perturbation) -> Visuals:
    """The scene's visuals under `p`: nominal except for what the camera, light and background axes change."""
    nominal = Visuals()
    cx, cy, cz = (a + b for a, b in zip(NOMINAL_CAMERA_POS, p.camera_offset, strict=True))
    quat = _aim((cx, cy, cz), p.camera_aim, math.radians(p.camera_roll_deg))
    head_d = tuple(
        min(1.0, v * p.light_scale * t) for v, t in zip(nominal.headlight_diffuse, p.light_tint, strict=True)
    )
    head_a = tuple(
        min(1.0, v * p.light_scale * t) for v, t in zip(nominal.headlight_ambient, p.light_tint, strict=True)
    )
    light_d = tuple(min(1.0, v * p.light_scale * t) for v, t in zip(nominal.light_diffuse, p.light_tint, strict=True))
    lt, la = math.radians(p.light_tilt_deg), math.radians(p.light_azimuth_deg)
    light_dir = (math.sin(lt) * math.cos(la), math.sin(lt) * math.sin(la), -math.cos(lt))
    return Visuals(camera_pos=(cx, cy, cz), camera_quat=quat, headlight_ambient=_v3(head_a),
                   headlight_diffuse=_v3(head_d), light_diffuse=_v3(light_d), light_dir=light_dir,
                   table_rgba=p.table_rgba, floor_rgba=p.floor_rgba)  # fmt: skip


def _aim(pos: Vec3, target: Vec3, roll: float) -> tuple[float, float, float, float]:
    """The camera quaternion looking from `pos` at `target`, image right near world +x, rolled by `roll`."""
    back = np.array(pos) - np.array(target)
    back /= np.linalg.norm(back)
    ex = np.array([1.0, 0.0, 0.0])
    x0 = ex - float(ex @ back) * back
    x0 /= np.linalg.norm(x0)
    y0 = np.cross(back, x0)
    x = x0 * math.cos(roll) + y0 * math.sin(roll)
    y = -x0 * math.sin(roll) + y0 * math.cos(roll)
    return _mat_to_quat(np.stack([x, y, back], axis=1))


def _mat_to_quat(m: np.ndarray[Any, np.dtype[np.float64]]) -> tuple[float, float, float, float]:
    # Shepperd's method on the largest diagonal term; w >= 0 so the identity gives exactly (1, 0, 0, 0).
    tr = float(m[0, 0] + m[1, 1] + m[2, 2])
    if tr > 0:
        r = math.sqrt(1.0 + tr) * 2
        q = (r / 4, (m[2, 1] - m[1, 2]) / r, (m[0, 2] - m[2, 0]) / r, (m[1, 0] - m[0, 1]) / r)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        r = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = ((m[2, 1] - m[1, 2]) / r, r / 4, (m[0, 1] + m[1, 0]) / r, (m[0, 2] + m[2, 0]) / r)
    elif m[1, 1] > m[2, 2]:
        r = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = ((m[0, 2] - m[2, 0]) / r, (m[0, 1] + m[1, 0]) / r, r / 4, (m[1, 2] + m[2, 1]) / r)
    else:
        r = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = ((m[1, 0] - m[0, 1]) / r, (m[0, 2] + m[2, 0]) / r, (m[1, 2] + m[2, 1]) / r, r / 4)
    w, a, b, c = (float(v) for v in q)
    return (w, a, b, c) if w >= 0 else (-w, -a, -b, -c)


def _v3(v: tuple[float, ...]) -> Vec3:
    return (v[0], v[1], v[2])
