"""The tabletop environment: a deterministic MuJoCo episode from (task, axis, seed).

Control runs at CONTROL_HZ with SUBSTEPS physics steps per action. The whole episode is a pure function of
(task, axis, seed, actions): the same inputs give bit-identical states, and rendering never touches the physics
(images come from a separate MjData set to the observed state).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import replace
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt

from replay.sim.axes import CELL_AXES, Perturbation, perturbation, visuals_for
from replay.sim.layouts import sample_layout
from replay.sim.objects import ObjectClass
from replay.sim.render import FrameRenderer
from replay.sim.scene import (
    FINGER_TRAVEL,
    WORKSPACE_HIGH,
    WORKSPACE_LOW,
    CameraModel,
    Layout,
    build_mjcf,
    nominal_camera,
)
from replay.sim.tasks import SimTask, layout_rng

PHYSICS_DT = 0.002
SUBSTEPS = 25
CONTROL_HZ = 20  # = 1 / (SUBSTEPS * PHYSICS_DT)
CONTROL_DT = SUBSTEPS * PHYSICS_DT
FINGER_RATE = 0.1  # m/s per finger: a slow close lets the pads settle on the object instead of striking it
SETTLE_SUBSTEPS = 150  # at reset, before t = 0
STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION  # mjSTATE_PHYSICS is not bit-exact on restore
REST_SPEED = 0.05  # m/s: faster than this, an object is not at rest
REST_SPIN = 1.0  # rad/s
FRONT_SIZE = (240, 320)  # height, width
_NOISE_STREAM = 5

Array = npt.NDArray[Any]


class Observation(Mapping[str, Any]):
    """A read-only observation: "t", "proprio" [x, y, z, yaw, finger_opening], "image" (uint8 HxWx3), "depth"
    (float32 HxW metres). Image and depth are rendered on first access, from the state of this step."""

    __slots__ = ("_t", "_proprio", "_render", "_frames")
    _KEYS = ("t", "proprio", "image", "depth")

    def __init__(self, t: int, proprio: npt.NDArray[np.float64], render: Callable[[], tuple[Array, Array]]) -> None:
        self._t = t
        self._proprio = proprio
        self._render = render
        self._frames: tuple[Array, Array] | None = None

    def __getitem__(self, key: str) -> Any:
        if key == "t":
            return self._t
        if key == "proprio":
            return self._proprio
        if key in ("image", "depth"):
            if self._frames is None:
                self._frames = self._render()
            return self._frames[0] if key == "image" else self._frames[1]
        raise KeyError(key)

    def __iter__(self) -> Iterator[str]:
        return iter(self._KEYS)

    def __len__(self) -> int:
        return len(self._KEYS)


def _readonly(a: Array) -> Array:
    a.setflags(write=False)
    return a


class TabletopEnv:
    """One initial state's simulator: build with (task, axis, seed), then reset() and step() with absolute targets.

    reset() may be called again for another episode from the same initial state (as paired evaluation does for each
    method): the model is compiled and the objects settled once. `renderer` is a FrameRenderer of image_size x
    image_size to share (one per process is enough); by default the environment makes its own, closed by close().
    """

    def __init__(self, task: SimTask, axis: str, seed: int, *, image_size: int = 128,
                 renderer: FrameRenderer | None = None) -> None:  # fmt: skip
        if axis not in CELL_AXES:
            raise ValueError(f"unknown axis {axis!r}; valid axes: {', '.join(CELL_AXES)}")
        if not 16 <= image_size <= 640:
            raise ValueError(f"image_size must be in [16, 640], got {image_size}")
        if renderer is not None and (renderer.height, renderer.width) != (image_size, image_size):
            raise ValueError(f"renderer is {renderer.height}x{renderer.width}, images are {image_size}x{image_size}")
        self.task, self.axis, self.seed, self.image_size = task, axis, seed, image_size
        self.perturbation: Perturbation = perturbation(axis, seed)
        layout = sample_layout(task, layout_rng(task, seed), wide=self.perturbation.wide_layout)
        if self.perturbation.robot_start is not None:
            layout = replace(layout, gripper=self.perturbation.robot_start)
        self.layout: Layout = layout
        self.model_xml: str = build_mjcf(layout, visuals_for(self.perturbation))
        self.model_sha256: str = hashlib.sha256(self.model_xml.encode("utf-8")).hexdigest()
        self.camera: CameraModel = nominal_camera(image_size, image_size)
        self.model: Any = mujoco.MjModel.from_xml_string(self.model_xml)
        self.data: Any = mujoco.MjData(self.model)
        m = self.model
        self._qadr = [int(m.jnt_qposadr[m.joint(n).id]) for n in ("x", "y", "z", "yaw", "finger_l", "finger_r")]
        self._fingers = {int(m.body(n).id) for n in ("finger_l", "finger_r")}
        self._bodies = {p.instance: int(m.body(p.instance).id) for p in layout.objects}
        self._classes = {p.instance: p.spec for p in layout.objects}
        self._geom_body = np.asarray(m.geom_bodyid, dtype=np.int64)
        self._state_size = int(mujoco.mj_stateSize(m, STATE_SPEC))
        self._renderer: FrameRenderer | None = renderer
        self._owns_renderer = renderer is None
        self._front: FrameRenderer | None = None
        self._rdata: Any = None
        self._initial: npt.NDArray[np.float64] | None = None
        self.t = 0
        self.initial_state_sha256 = ""

    # --- episode ------------------------------------------------------------------------------------------------------

    def reset(self) -> Observation:
        """Reset to the deterministic initial state of (task, axis, seed): objects settled, t = 0.

        The first call settles the objects and keeps the integration state; every call (the first included) then
        starts from that state through mj_setState, which restores it bit-exactly, so all episodes of an
        environment, and of every environment rebuilt from the same (task, axis, seed), start alike.
        """
        m, d = self.model, self.data
        if self._initial is None:
            mujoco.mj_resetData(m, d)
            x, y, z, yaw, opening = self.layout.gripper
            half = min(max(opening / 2, 0.0), FINGER_TRAVEL)
            for adr, v in zip(self._qadr, (x, y, z, yaw, half, half), strict=True):
                d.qpos[adr] = v
            d.ctrl[:] = (x, y, z, yaw, half, half)
            mujoco.mj_forward(m, d)
            mujoco.mj_step(m, d, SETTLE_SUBSTEPS)
            d.time = 0.0
            self._initial = self.state_vector()
            self.initial_state_sha256 = hashlib.sha256(self._initial.tobytes()).hexdigest()
        mujoco.mj_resetData(m, d)
        mujoco.mj_setState(m, d, self._initial, STATE_SPEC)
        mujoco.mj_forward(m, d)  # poses and contacts of the initial state (ground_truth, success); state unchanged
        self.t = 0
        return self.observe()

    def step(self, action: Sequence[float]) -> Observation:
        """Apply (x, y, z, yaw, grip) absolute targets (m, rad; grip 0 open .. 1 closed) for one control step.

        Targets are clipped to the workspace; ValueError unless `action` is 5 finite numbers.
        """
        try:
            values = [float(a) for a in action]
        except (TypeError, ValueError) as err:
            raise ValueError(f"action must be 5 finite numbers (x, y, z, yaw, grip), got {action!r}") from err
        if len(values) != 5 or not all(math.isfinite(v) for v in values):
            raise ValueError(f"action must be 5 finite numbers (x, y, z, yaw, grip), got {action!r}")
        m, d = self.model, self.data
        for i in range(4):
            d.ctrl[i] = min(max(values[i], WORKSPACE_LOW[i]), WORKSPACE_HIGH[i])
        want = FINGER_TRAVEL * (1.0 - min(max(values[4], 0.0), 1.0))
        limit = FINGER_RATE * PHYSICS_DT
        done = 0
        while done < SUBSTEPS and float(d.ctrl[4]) != want:  # finger command rate-limited per substep
            cur = float(d.ctrl[4])
            nxt = want if abs(want - cur) <= limit else cur + math.copysign(limit, want - cur)
            d.ctrl[4] = d.ctrl[5] = nxt
            mujoco.mj_step(m, d)
            done += 1
        if done < SUBSTEPS:
            mujoco.mj_step(m, d, SUBSTEPS - done)
        self.t += 1
        return self.observe()

    def observe(self) -> Observation:
        """The observation of the current state (image and depth rendered lazily, from this state)."""
        q = self.data.qpos
        a = self._qadr
        proprio = np.array([q[a[0]], q[a[1]], q[a[2]], q[a[3]], q[a[4]] + q[a[5]]], dtype=np.float64)
        qpos = self.data.qpos.copy()
        t = self.t
        return Observation(t, _readonly(proprio), lambda: self._render(qpos, t))

    # --- rendering ----------------------------------------------------------------------------------------------------

    def _scene_data(self, qpos: Array) -> Any:
        if self._rdata is None:
            self._rdata = mujoco.MjData(self.model)
        self._rdata.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self._rdata)
        mujoco.mj_camlight(self.model, self._rdata)
        return self._rdata

    def _render(self, qpos: Array, t: int) -> tuple[Array, Array]:
        if self._renderer is None:
            self._renderer = FrameRenderer(self.image_size, self.image_size)
        image, depth = self._renderer.render(self.model, self._scene_data(qpos), "overhead")
        p = self.perturbation
        if p.noise_sigma > 0 or p.depth_noise_sigma > 0:
            rng = np.random.default_rng([self.seed & 0xFFFFFFFFFFFFFFFF, t, _NOISE_STREAM])
            if p.noise_sigma > 0:
                noisy = image.astype(np.float64) + rng.normal(0.0, p.noise_sigma, image.shape)
                image = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
            if p.depth_noise_sigma > 0:
                depth = (depth + rng.normal(0.0, p.depth_noise_sigma, depth.shape)).astype(np.float32)
        return _readonly(image), _readonly(depth)

    def render_front(self) -> npt.NDArray[np.uint8]:
        """An RGB image of the current state from the front camera, for humans (no noise, 240x320)."""
        if self._front is None:
            self._front = FrameRenderer(*FRONT_SIZE)
        return self._front.render_rgb(self.model, self._scene_data(self.data.qpos.copy()), "front")

    # --- goal ---------------------------------------------------------------------------------------------------------

    def _contacts(self) -> set[tuple[int, int]]:
        n = self.data.ncon
        if n == 0:
            return set()
        bodies = self._geom_body[self.data.contact.geom[:n]]
        a, b = bodies[:, 0].tolist(), bodies[:, 1].tolist()
        return set(zip(a, b, strict=True)) | set(zip(b, a, strict=True))

    def _local(self, point: Array, frame: str) -> Array:
        bid = self._bodies[frame]
        rot = self.data.xmat[bid].reshape(3, 3)
        return np.asarray(rot.T @ (point - self.data.xpos[bid]), dtype=np.float64)

    def _at_rest_released(self, inst: str, contacts: set[tuple[int, int]]) -> bool:
        bid = self._bodies[inst]
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_BODY, bid, vel, 0)
        if float(np.linalg.norm(vel[3:])) > REST_SPEED or float(np.linalg.norm(vel[:3])) > REST_SPIN:
            return False
        return not any((bid, f) in contacts for f in self._fingers)

    def _placed(self, relation: str, obj: str, target: str) -> bool:
        """The geometric part of `holds`: where `obj` is relative to `target` (cheap, so tested first)."""
        tc: ObjectClass = self._classes[target]
        oc = self._classes[obj]
        bid = self._bodies[obj]
        centre = self.data.xpos[bid] + self.data.xmat[bid].reshape(3, 3)[:, 2] * (oc.height / 2)
        lx, ly, lz = self._local(centre, target)
        if relation == "On":
            bx, by, _ = self._local(self.data.xpos[bid], target)
            inside = math.hypot(bx, by) <= tc.half_x if tc.round else (abs(bx) <= tc.half_x and abs(by) <= tc.half_y)
            return inside and lz > tc.height * 0.5
        if relation == "In":
            ix, iy = tc.inner_half
            inside = math.hypot(lx, ly) <= ix if tc.round else (abs(lx) <= ix and abs(ly) <= iy)
            return inside and tc.floor - 0.005 <= lz <= tc.height
        raise ValueError(f"unknown relation {relation!r}; valid: On, In")

    def _settled(self, relation: str, obj: str, target: str, contacts: set[tuple[int, int]]) -> bool:
        """The rest of `holds`: `obj` at rest and released, and (On) touching `target`."""
        if not self._at_rest_released(obj, contacts):
            return False
        return relation == "In" or (self._bodies[obj], self._bodies[target]) in contacts

    def holds(self, relation: str, obj: str, target: str) -> bool:
        """Whether `relation` ("On" | "In") holds now between instances `obj` and `target` (at rest, released)."""
        return self._placed(relation, obj, target) and self._settled(relation, obj, target, self._contacts())

    def success(self) -> bool:
        """Whether every goal predicate of the task holds in the current physics state."""
        contacts: set[tuple[int, int]] | None = None  # found once, and only if some object is in place
        for rel, obj, target in self.task.goal:
            if not self._placed(rel, obj, target):
                return False
            if contacts is None:
                contacts = self._contacts()
            if not self._settled(rel, obj, target, contacts):
                return False
        return True

    def ground_truth(self) -> dict[str, tuple[float, float, float]]:
        """Instance -> (x, y, z_top) from the physics state. For tests and evaluation only: a policy must not use it."""
        out = {}
        for inst, bid in self._bodies.items():
            x, y, z = (float(v) for v in self.data.xpos[bid])
            out[inst] = (x, y, z + self._classes[inst].height)
        return out

    # --- state --------------------------------------------------------------------------------------------------------

    def state_vector(self) -> npt.NDArray[np.float64]:
        """The full integration state (mj_getState, mjSTATE_INTEGRATION) as float64: time, qpos, qvel, ctrl, ..."""
        out = np.empty(self._state_size, dtype=np.float64)
        mujoco.mj_getState(self.model, self.data, out, STATE_SPEC)
        return out

    def state_sha256(self) -> str:
        """sha256 of state_vector().tobytes()."""
        return hashlib.sha256(self.state_vector().tobytes()).hexdigest()

    def restore(self, state: npt.NDArray[np.float64]) -> None:
        """Set the state saved by state_vector(); the episode then continues bit-identically (t follows time)."""
        state = np.asarray(state, dtype=np.float64)
        size = mujoco.mj_stateSize(self.model, STATE_SPEC)
        if state.shape != (size,):
            raise ValueError(f"state must have shape ({size},), got {state.shape}")
        mujoco.mj_setState(self.model, self.data, state, STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)  # contacts and poses for success(); leaves the state unchanged
        self.t = int(round(float(self.data.time) / CONTROL_DT))

    def close(self) -> None:
        """Release the renderers this environment made (a shared one stays open); it must not render afterwards."""
        if self._renderer is not None and self._owns_renderer:
            self._renderer.close()
        if self._front is not None:
            self._front.close()
        self._renderer = self._front = None
