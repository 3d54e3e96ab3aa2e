"""The tabletop scene as MJCF text: a table, a Cartesian gantry gripper, free objects, an overhead camera.

Conventions: the table top is z = 0; the gantry's x, y, z joint values are the world position of the fingertips'
centre (so a joint target is a fingertip target); the fingers close along the hand's y axis, which is world y at
yaw 0. The overhead camera looks straight down with image right = +x and image up = +y; "left" in an instruction is
smaller world x, as seen from the front camera (which stands at -y looking at +y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from replay.sim.objects import CATALOGUE, ObjectClass, body_xml, fnum, fvec

Vec3 = tuple[float, float, float]
Rgba = tuple[float, float, float, float]
Pose5 = tuple[float, float, float, float, float]

FINGER_TRAVEL = 0.085  # per finger: the gap between the pads is the sum of both joints
MAX_OPENING = 2 * FINGER_TRAVEL
FINGER_LENGTH = 0.08
# Commanded targets are clipped to this box: (x, y, z, yaw) low and high.
WORKSPACE_LOW: tuple[float, float, float, float] = (-0.40, -0.45, 0.003, -math.pi / 2)
WORKSPACE_HIGH: tuple[float, float, float, float] = (0.40, 0.40, 0.42, math.pi / 2)
# Out of the overhead camera's view (its half-width is 0.24 m at z = 0.3), in front of the table: the nominal start.
PARK_XYZ: Vec3 = (0.0, -0.40, 0.30)
NOMINAL_GRIPPER: Pose5 = (*PARK_XYZ, 0.0, MAX_OPENING)
STACK_GAP = 0.0005  # stacked bodies start this far apart and settle at reset

NOMINAL_CAMERA_POS: Vec3 = (0.0, 0.0, 1.2)
NOMINAL_CAMERA_QUAT = (1.0, 0.0, 0.0, 0.0)  # identity: looking down -z, image up = +y
NOMINAL_CAMERA_FOVY = 30.0
TABLE_HALF = (0.45, 0.40)
NOMINAL_TABLE_RGBA: Rgba = (0.5, 0.5, 0.5, 1.0)
NOMINAL_FLOOR_RGBA: Rgba = (0.32, 0.3, 0.28, 1.0)
GRIPPER_RGBA: Rgba = (0.38, 0.4, 0.44, 1.0)
OFFSCREEN = 640  # largest render size


@dataclass(frozen=True)
class Placement:
    """One object instance: id like "black_bowl_1", class name, footprint centre, yaw, and what it stands on."""

    instance: str
    cls: str
    x: float
    y: float
    yaw: float = 0.0
    on: str | None = None

    @property
    def spec(self) -> ObjectClass:
        """The instance's catalogue class."""
        return CATALOGUE[self.cls]


@dataclass(frozen=True)
class Layout:
    """The initial scene: object instances and the gripper's pose (x, y, z, yaw, finger opening in metres)."""

    objects: tuple[Placement, ...]
    gripper: Pose5 = NOMINAL_GRIPPER

    def placement(self, instance: str) -> Placement:
        """The placement of `instance`; KeyError if absent."""
        for p in self.objects:
            if p.instance == instance:
                return p
        raise KeyError(instance)

    def base_z(self, instance: str) -> float:
        """The height of `instance`'s bottom: 0 on the table, or the top of what it is stacked on."""
        p = self.placement(instance)
        if p.on is None:
            return 0.0
        return self.base_z(p.on) + self.placement(p.on).spec.height + STACK_GAP


@dataclass(frozen=True)
class Visuals:
    """Everything the renderer sees but the physics does not: cameras, lights, table and floor colours."""

    camera_pos: Vec3 = NOMINAL_CAMERA_POS
    camera_quat: tuple[float, float, float, float] = NOMINAL_CAMERA_QUAT
    camera_fovy: float = NOMINAL_CAMERA_FOVY
    # Strong ambient keeps vertical sides (lit by ambient alone) far from black, so they are not read as the bowl.
    headlight_ambient: Vec3 = (0.35, 0.35, 0.35)
    headlight_diffuse: Vec3 = (0.4, 0.4, 0.4)
    light_diffuse: Vec3 = (0.2, 0.2, 0.2)
    light_dir: Vec3 = (0.0, 0.0, -1.0)
    table_rgba: Rgba = NOMINAL_TABLE_RGBA
    floor_rgba: Rgba = NOMINAL_FLOOR_RGBA


def quat_to_mat(q: tuple[float, float, float, float]) -> npt.NDArray[np.float64]:
    """The 3x3 rotation matrix of unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]  # fmt: skip
    )


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera: vertical field of view (degrees), position, orientation and image size.

    `xmat` is row-major 3x3 whose columns are the camera's x (image right), y (image up) and z (backwards) axes in
    world coordinates, as MuJoCo's ``cam_xmat``.
    """

    fovy: float
    pos: Vec3
    xmat: tuple[float, ...] = field(default=(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0))
    width: int = 128
    height: int = 128

    @property
    def focal(self) -> float:
        """Focal length in pixels: f = H/2 / tan(fovy/2)."""
        return self.height / 2 / math.tan(math.radians(self.fovy) / 2)

    @property
    def rotation(self) -> npt.NDArray[np.float64]:
        """`xmat` as a 3x3 array."""
        return np.asarray(self.xmat, dtype=np.float64).reshape(3, 3)


def nominal_camera(width: int = 128, height: int = 128) -> CameraModel:
    """The nominal overhead camera, the one a policy may assume whatever the camera perturbation."""
    mat = quat_to_mat(NOMINAL_CAMERA_QUAT)
    return CameraModel(NOMINAL_CAMERA_FOVY, NOMINAL_CAMERA_POS, tuple(float(v) for v in mat.ravel()), width, height)


def _gantry() -> str:
    g = fvec(*GRIPPER_RGBA)
    pad = f'type="box" size="0.015 0.005 {fnum(FINGER_LENGTH / 2)}" condim="4" mass="0.05" rgba="{g}"'
    lo, hi = WORKSPACE_LOW, WORKSPACE_HIGH
    # Joint ranges a little wider than the clipped targets so that limits never fight the position servos.
    return f"""
    <body name="gantry_x" gravcomp="1">
      <joint name="x" type="slide" axis="1 0 0" range="{fnum(lo[0] - 0.02)} {fnum(hi[0] + 0.02)}"/>
      <inertial pos="0 0 0" mass="0.5" diaginertia="0.01 0.01 0.01"/>
      <body name="gantry_y" gravcomp="1">
        <joint name="y" type="slide" axis="0 1 0" range="{fnum(lo[1] - 0.02)} {fnum(hi[1] + 0.02)}"/>
        <inertial pos="0 0 0" mass="0.5" diaginertia="0.01 0.01 0.01"/>
        <body name="gantry_z" gravcomp="1">
          <joint name="z" type="slide" axis="0 0 1" range="-0.01 {fnum(hi[2] + 0.02)}"/>
          <inertial pos="0 0 0" mass="0.5" diaginertia="0.01 0.01 0.01"/>
          <body name="hand" gravcomp="1">
            <joint name="yaw" type="hinge" axis="0 0 1" range="-1.65 1.65" armature="0.005"/>
            <geom name="palm" type="box" pos="0 0 {fnum(FINGER_LENGTH + 0.01)}" size="0.03 0.1 0.01"
                  contype="0" conaffinity="0" mass="0.3" rgba="{g}"/>
            <body name="finger_l" gravcomp="1">
              <joint name="finger_l" type="slide" axis="0 1 0" range="0 {fnum(FINGER_TRAVEL)}"/>
              <geom name="pad_l" pos="0 0.005 {fnum(FINGER_LENGTH / 2)}" {pad}/>
            </body>
            <body name="finger_r" gravcomp="1">
              <joint name="finger_r" type="slide" axis="0 -1 0" range="0 {fnum(FINGER_TRAVEL)}"/>
              <geom name="pad_r" pos="0 -0.005 {fnum(FINGER_LENGTH / 2)}" {pad}/>
            </body>
          </body>
        </body>
      </body>
    </body>"""


def _actuators() -> str:
    lo, hi = WORKSPACE_LOW, WORKSPACE_HIGH
    xyz = 'kp="3000" kv="150" forcerange="-300 300"'
    finger = f'kp="300" kv="5" forcerange="-8 8" ctrlrange="0 {fnum(FINGER_TRAVEL)}"'
    return f"""
  <actuator>
    <position name="x" joint="x" {xyz} ctrlrange="{fnum(lo[0])} {fnum(hi[0])}"/>
    <position name="y" joint="y" {xyz} ctrlrange="{fnum(lo[1])} {fnum(hi[1])}"/>
    <position name="z" joint="z" {xyz} ctrlrange="{fnum(lo[2])} {fnum(hi[2])}"/>
    <position name="yaw" joint="yaw" kp="20" kv="2" forcerange="-5 5" ctrlrange="{fnum(lo[3])} {fnum(hi[3])}"/>
    <position name="finger_l" joint="finger_l" {finger}/>
    <position name="finger_r" joint="finger_r" {finger}/>
  </actuator>"""


def build_mjcf(layout: Layout, visuals: Visuals) -> str:
    """The full MJCF text of the scene; a pure function of its arguments (fixed float formatting).

    Objects are free bodies at the layout's poses; the gripper's initial pose is applied by the environment at reset
    (joint values are not part of the model).
    """
    v = visuals
    bodies = [body_xml(p.instance, p.spec, (p.x, p.y, layout.base_z(p.instance)), p.yaw) for p in layout.objects]
    tx, ty = TABLE_HALF
    legs = "\n".join(
        f'    <geom type="box" pos="{fvec(sx * (tx - 0.04), sy * (ty - 0.04), -0.39)}" size="0.025 0.025 0.36" '
        f'rgba="{fvec(*v.table_rgba)}" contype="0" conaffinity="0"/>'
        for sx in (-1, 1)
        for sy in (-1, 1)
    )
    return f"""<mujoco model="town_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth="{OFFSCREEN}" offheight="{OFFSCREEN}"/>
    <quality offsamples="0"/>
    <headlight ambient="{fvec(*v.headlight_ambient)}" diffuse="{fvec(*v.headlight_diffuse)}" specular="0 0 0"/>
    <map znear="0.05" zfar="10"/>
  </visual>
  <default>
    <geom friction="1 0.01 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001"/>
  </default>
  <worldbody>
    <light name="top" directional="true" pos="0 0 2" dir="{fvec(*v.light_dir)}" diffuse="{fvec(*v.light_diffuse)}"
           specular="0 0 0" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" rgba="{fvec(*v.floor_rgba)}"/>
    <geom name="table" type="box" pos="0 0 -0.025" size="{fvec(tx, ty, 0.025)}" rgba="{fvec(*v.table_rgba)}"/>
{legs}
    <camera name="overhead" pos="{fvec(*v.camera_pos)}" quat="{fvec(*v.camera_quat)}" fovy="{fnum(v.camera_fovy)}"/>
    <camera name="front" pos="0 -0.95 0.75" xyaxes="1 0 0 0 0.593 0.805" fovy="45"/>
{_gantry()}
{chr(10).join(bodies)}
  </worldbody>
  <contact>
    <exclude body1="finger_l" body2="finger_r"/>
  </contact>
{_actuators()}
</mujoco>
"""
