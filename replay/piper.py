"""The AgileX PiPER arm in MuJoCo: the model, deterministic command replay, forward kinematics, and replay reports.

A logged PiPER episode (a LeRobot dataset imported into a town trace) gives per frame a command `action` and a
measured `observation.state`, both in the *7-layout*: joint1..joint6 in rad, then the gripper's total opening in m
(0..`GRIPPER_MAX`). `simulate` holds each command for one frame on position servos and returns the state a robot
would have logged with each command; `replay_logged` compares that with the logged states and checks the commands
(joint limits, velocity and acceleration spikes). The default model is piper-control's inertial MJCF (no geoms, no
actuators), completed here in code; `load_piper_model(path)` accepts another MJCF of the same arm (e.g. MuJoCo
Menagerie's `agilex_piper`), whose own actuators are replaced by the same servos so every model replays alike.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.resources
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from replay.piper_report import (
    ACCELERATION_LIMIT,
    GRIPPER_MAX,
    JOINT_LIMITS,
    PIPER_JOINTS,
    SPEED_LIMITS,
    STATE_NAMES,
    LimitViolation,
    Spike,
    limit_violations,
    plot_paths,
    spikes,
)
from schema.errors import DataError, UsageError

__all__ = [
    "ACCELERATION_LIMIT",
    "GRIPPER_MAX",
    "JOINT_LIMITS",
    "PIPER_JOINTS",
    "SPEED_LIMITS",
    "STATE_NAMES",
    "LimitViolation",
    "PiperModel",
    "PiperReplayReport",
    "Spike",
    "ee_poses",
    "forward_kinematics",
    "load_piper_model",
    "plot_ee_path",
    "replay_logged",
    "simulate",
]

# The two finger slides; the 7-layout's last value is their summed opening.
FINGER_JOINTS = ("joint7", "joint8")

DEFAULT_TIMESTEP = 1 / 480  # s: 16 substeps per 30 Hz frame
# Position-servo stiffness (N m/rad; N/m for the finger slide). The shoulder and elbow carry the arm, the wrist only
# the hand; with critical damping these track a smooth command within ~1 mm at the end effector. The finger slide is
# driven through joint7 and joint8 follows by an equality, so its servo moves both fingers' armature.
ARM_KP = (3000.0, 3000.0, 3000.0, 1500.0, 1500.0, 1500.0)
GRIPPER_KP = 1500.0
SERVO_DAMPRATIO = 1.0  # critically damped: no overshoot past a commanded position (or a joint limit)
# The arm's own controller holds its pose against gravity; a bare P servo would sag by torque/kp (~1 mrad at the
# shoulder), which real logged states do not show. MuJoCo's body gravcomp cancels gravity exactly.
GRAVITY_COMPENSATION = 1.0
# The end-effector site: between the fingertips, 13.5 cm along the flange axis (the fingers' bodies sit at 0.13503).
EE_SITE = "ee_site"
EE_BODY = "gripper"  # piper-control's hand body; a model without it gets the site on joint6's body (same frame here)
EE_OFFSET = (0.0, 0.0, 0.135)
# Finger tolerance for the 7-layout limit checks of logged states: MuJoCo limits are soft, and encoders jitter.
STATE_LIMIT_SLACK_RAD = 0.01
STATE_LIMIT_SLACK_M = 0.001
_DEFAULT_RESOURCE = ("piper_control", "models/piper_grav_comp.xml")


@dataclass(frozen=True)
class PiperModel:
    """A compiled PiPER model ready for replay, and how the 7-layout maps onto its qpos and controls."""

    model: Any  # mujoco.MjModel
    # sha256 of the final model's MJCF text (the edited spec's to_xml()): equal hashes replay identically.
    sha256: str
    # Where the MJCF came from: "piper-control <version>: <resource>" or the file's path.
    source: str
    ee_site: str
    # qpos addresses of joint1..joint6, then of the finger slides present (0, 1 or 2 of joint7, joint8).
    arm_qpos: tuple[int, ...] = ()
    finger_qpos: tuple[int, ...] = ()
    # +1 or -1 per finger: finger q = sign * opening / 2 (a finger whose range is negative opens with negative q).
    finger_signs: tuple[float, ...] = ()
    # 7-layout limits of this model's limited joints (the gripper's in opening terms: both fingers alike).
    limits: dict[str, tuple[float, float]] = field(default_factory=dict)

    @property
    def has_gripper(self) -> bool:
        """Whether the model has finger slides (if not, the gripper column is neither driven nor compared)."""
        return bool(self.finger_qpos)


def _default_path() -> tuple[Path, str]:
    package, resource = _DEFAULT_RESOURCE
    path = Path(str(importlib.resources.files(package).joinpath(resource)))
    version = importlib.metadata.version("piper-control")
    return path, f"piper-control {version}: {package}/{resource}"


def _one_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return text[0] if text else type(error).__name__


def _finger_sign(joint_range: Sequence[float]) -> float:
    # A finger whose range lies at or below 0 opens towards negative q; any other range (piper-control's 0..0.04,
    # or a symmetric one) opens towards positive q.
    low, high = float(joint_range[0]), float(joint_range[1])
    return -1.0 if high <= 0.0 < high - low else 1.0


def _limit_to_range(servo: Any, joint: Any) -> None:
    # Like the real controller, a servo never targets beyond its joint's range (a range low < high means limited).
    low, high = (float(x) for x in joint.range)
    if low < high and joint.limited != mujoco.mjtLimited.mjLIMITED_FALSE:
        servo.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        servo.ctrlrange = [low, high]


def load_piper_model(path: str | Path | None = None, *, timestep: float = DEFAULT_TIMESTEP) -> PiperModel:
    """Load and complete a PiPER MJCF (default: piper-control's) into a replayable model.

    Promises: the model has one position servo per arm joint (named like the joint, in joint1..joint6 order) and,
    when finger slides exist, one `gripper` servo on joint7 with joint8 coupled to it by an equality; any actuators
    the file had are replaced; the `ee_site` site exists; gravity is compensated; the integrator is implicitfast
    with `timestep`. The same file and timestep give the same `sha256`. Raises `UsageError` (one line) when the path
    does not exist, is not a loadable MJCF, or lacks a hinge named joint1..joint6.
    """
    if not timestep > 0:
        raise UsageError(f"piper model: timestep must be positive, got {timestep!r}")
    if path is None:
        file, source = _default_path()
    else:
        file, source = Path(path), str(path)
        if not file.is_file():
            raise UsageError(f"piper model '{path}': no such file")
    try:
        spec = mujoco.MjSpec.from_file(str(file))
    except ValueError as error:  # mujoco reports parse and compile errors as ValueError
        raise UsageError(f"piper model '{source}': not a loadable MJCF: {_one_line(error)}") from None
    joints = {j.name: j for j in spec.joints}
    missing = [name for name in PIPER_JOINTS if name not in joints or joints[name].type != mujoco.mjtJoint.mjJNT_HINGE]
    if missing:
        raise UsageError(f"piper model '{source}': no hinge joint {', '.join(missing)} (a PiPER MJCF names its arm "
                         "hinges joint1..joint6)")  # fmt: skip
    fingers = [name for name in FINGER_JOINTS if name in joints and joints[name].type == mujoco.mjtJoint.mjJNT_SLIDE]
    if fingers and fingers[0] != FINGER_JOINTS[0]:
        fingers = []  # joint8 alone has nothing to follow; the gripper is then not modelled

    for actuator in list(spec.actuators):  # one drive for every model: the same servos whatever the file had
        spec.delete(actuator)
    for name, kp in zip(PIPER_JOINTS, ARM_KP, strict=True):
        servo = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        servo.set_to_position(kp=kp, dampratio=SERVO_DAMPRATIO)
        _limit_to_range(servo, joints[name])
    signs = [_finger_sign(joints[name].range) for name in fingers]
    if fingers:
        servo = spec.add_actuator(name="gripper", target=fingers[0], trntype=mujoco.mjtTrn.mjTRN_JOINT)
        servo.set_to_position(kp=GRIPPER_KP, dampratio=SERVO_DAMPRATIO)
        _limit_to_range(servo, joints[fingers[0]])
    if len(fingers) == 2:
        # joint8 = (s7 * s8) * joint7: both fingers at the same opening (polycoef a0 + a1 q, rest unused).
        spec.add_equality(type=mujoco.mjtEq.mjEQ_JOINT, name1=fingers[1], name2=fingers[0],
                          data=[0.0, signs[0] * signs[1]] + [0.0] * 10)  # fmt: skip
    for body in spec.bodies:
        body.gravcomp = GRAVITY_COMPENSATION
    ee_body = spec.body(EE_BODY) or joints[PIPER_JOINTS[-1]].parent
    if spec.site(EE_SITE) is None:
        ee_body.add_site(name=EE_SITE, pos=list(EE_OFFSET), size=[0.005, 0.005, 0.005])
    spec.option.timestep = timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    try:
        model = spec.compile()
    except ValueError as error:
        raise UsageError(f"piper model '{source}': does not compile: {_one_line(error)}") from None
    digest = hashlib.sha256(spec.to_xml().encode("utf-8")).hexdigest()

    # Only limited joints have a range to check (every PiPER hinge is limited; a foreign file may differ).
    limits = {name: (float(model.jnt_range[model.joint(name).id][0]), float(model.jnt_range[model.joint(name).id][1]))
              for name in PIPER_JOINTS if model.jnt_limited[model.joint(name).id]}  # fmt: skip
    if fingers:
        # Each finger opens sign * q, and the equality keeps them at the same opening, so the total opening can
        # range over twice the intersection of the fingers' spans.
        ranges = [model.jnt_range[model.joint(name).id] for name in fingers]
        spans = [sorted(sign * float(x) for x in r) for r, sign in zip(ranges, signs, strict=True)]
        limits["gripper"] = (2.0 * max(lo for lo, _ in spans), 2.0 * min(hi for _, hi in spans))
    return PiperModel(
        model=model,
        sha256=digest,
        source=source,
        ee_site=EE_SITE,
        arm_qpos=tuple(int(model.jnt_qposadr[model.joint(n).id]) for n in PIPER_JOINTS),
        finger_qpos=tuple(int(model.jnt_qposadr[model.joint(n).id]) for n in fingers),
        finger_signs=tuple(signs),
        limits=limits,
    )


def _rows(values: Sequence[Sequence[float]] | Sequence[float] | np.ndarray, what: str) -> np.ndarray:
    # The 7-layout as a float64 T x 7 array; shape is the caller's business, non-finite numbers the data's.
    array = np.asarray(values, dtype=np.float64)
    if array.ndim == 1 and array.shape[0] == len(STATE_NAMES):
        array = array[None, :]
    if array.ndim != 2 or array.shape[1] != len(STATE_NAMES) or array.shape[0] == 0:
        raise UsageError(f"{what}: expected T x {len(STATE_NAMES)} values (T >= 1), got shape {array.shape}")
    if not np.isfinite(array).all():
        t = int(np.flatnonzero(~np.isfinite(array).all(axis=1))[0])
        raise DataError(f"{what}: step {t} has a non-finite value")
    return array


def _substeps(piper: PiperModel, fps: float) -> int:
    if not (math.isfinite(fps) and fps > 0):
        raise UsageError(f"fps must be a positive number, got {fps!r}")
    substeps = round(1.0 / (fps * float(piper.model.opt.timestep)))
    if substeps < 1:
        raise UsageError(f"fps {fps} is faster than the model's timestep {piper.model.opt.timestep} allows")
    return int(substeps)


def _set_qpos(piper: PiperModel, qpos: np.ndarray, state: np.ndarray) -> None:
    qpos[list(piper.arm_qpos)] = state[:6]
    for address, sign in zip(piper.finger_qpos, piper.finger_signs, strict=True):
        qpos[address] = sign * (state[6] / 2.0)  # halving is exact, so the round trip below is too


def _states_of(piper: PiperModel, qpos: np.ndarray) -> np.ndarray:
    # T x nq -> T x 7; the gripper is the summed finger openings (twice the one finger's if only joint7 exists).
    states = np.zeros((qpos.shape[0], len(STATE_NAMES)))
    states[:, :6] = qpos[:, list(piper.arm_qpos)]
    if piper.finger_qpos:
        openings = [sign * qpos[:, address] for address, sign in zip(piper.finger_qpos, piper.finger_signs,
                                                                       strict=True)]  # fmt: skip
        states[:, 6] = openings[0] + openings[1] if len(openings) == 2 else 2.0 * openings[0]
    return states


def simulate(piper: PiperModel, actions: Sequence[Sequence[float]] | np.ndarray, fps: float, *,
             initial_state: Sequence[float] | np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """Dynamic replay: hold each 7-layout command for 1/fps s on the position servos; return the T x 7 states.

    Promises: `state[t]` is the joint state *before* `action[t]` is applied (what a robot logs with `action[t]`), so
    `state[0]` is the initial state: `initial_state` (7-layout) if given, else the first action, at rest. Each
    frame is round(1 / (fps * timestep)) physics steps. Commands beyond a joint's range are clipped by the servo, as
    the real controller does. Bit-for-bit deterministic: a fresh MjData per call, no randomness, no clock.
    """
    commands = _rows(actions, "actions")
    start = commands[0] if initial_state is None else _rows(initial_state, "initial_state")[0]
    substeps = _substeps(piper, fps)
    model = piper.model
    data = mujoco.MjData(model)
    _set_qpos(piper, data.qpos, start)
    data.qvel[:] = 0.0
    ctrl = np.zeros((commands.shape[0], model.nu))
    ctrl[:, [model.actuator(name).id for name in PIPER_JOINTS]] = commands[:, :6]
    if piper.has_gripper:
        ctrl[:, model.actuator("gripper").id] = piper.finger_signs[0] * (commands[:, 6] / 2.0)
    qpos = np.empty((commands.shape[0], model.nq))
    for t in range(commands.shape[0]):
        qpos[t] = data.qpos
        data.ctrl[:] = ctrl[t]
        mujoco.mj_step(model, data, substeps)
    return _states_of(piper, qpos)


def forward_kinematics(piper: PiperModel, states: Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
    """World positions (T x 3, m) of the end-effector site for T 7-layout joint states (one state gives 1 x 3).

    Promises: pure kinematics (no dynamics, no velocity), joints outside the state (none for the PiPER) at qpos0.
    """
    return ee_poses(piper, states)[0]


def ee_poses(piper: PiperModel, states: Sequence[Sequence[float]] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World poses of the end-effector site for T 7-layout joint states: positions (T x 3, m) and unit
    quaternions (T x 4, MuJoCo's w, x, y, z order).

    Promises: the positions are exactly `forward_kinematics`'s (it is this function); the quaternion is the site's
    world orientation (`site_xmat`; the site `load_piper_model` adds sits on the hand's body unrotated).
    """
    rows = _rows(states, "states")
    model = piper.model
    data = mujoco.MjData(model)
    site = model.site(piper.ee_site).id
    positions = np.empty((rows.shape[0], 3))
    quaternions = np.empty((rows.shape[0], 4))
    for t, state in enumerate(rows):
        _set_qpos(piper, data.qpos, state)
        mujoco.mj_kinematics(model, data)
        positions[t] = data.site_xpos[site]
        mujoco.mju_mat2Quat(quaternions[t], data.site_xmat[site])
    return positions, quaternions


@dataclass(frozen=True)
class PiperReplayReport:
    """How a logged PiPER episode's commands replay on the model, and what is wrong with the commands."""

    steps: int
    joint_limit_violations: tuple[LimitViolation, ...]
    velocity_spikes: tuple[Spike, ...]
    acceleration_spikes: tuple[Spike, ...]
    # Per 7-layout column (`joints` order) |logged - replayed| (rad; m for the gripper; 0 if the model has none).
    joint_error_max: tuple[float, ...]
    joint_error_mean: tuple[float, ...]
    # |FK(logged) - FK(replayed)| of the end-effector site, m.
    ee_error_max: float
    ee_error_mean: float
    # First step where some column differs by more than the tolerance; the worst such column there.
    first_divergent_step: int | None
    divergent_joint: str | None
    divergent_quantity: str | None  # one line: "joint3: logged 0.5, replayed 0.48"
    divergence_size: float | None
    joints: tuple[str, ...] = STATE_NAMES
    seconds: float = field(default=0.0, compare=False)  # wall time of the replay; not part of equality


def replay_logged(piper: PiperModel, actions: np.ndarray, states: np.ndarray, fps: float, *,
                  joint_tolerance: float | Sequence[float] = 1e-4,
                  ee_tolerance: float | None = None) -> PiperReplayReport:  # fmt: skip
    """Replay logged commands from the first logged state and compare every replayed state with the logged one.

    Promises: data that `simulate` produced from this model replays with all errors exactly 0 and no divergence;
    if action k is altered, the first divergent step is k + 1 (state[t] precedes action[t]). Limits are checked on
    the commands (strictly) and the logged states (with `STATE_LIMIT_SLACK_*`, as MuJoCo's limits are soft);
    velocity and acceleration spikes are finite differences of the commanded arm joints (the gripper is often
    commanded open/closed in one frame, so it is not checked). `joint_tolerance` applies to every column (rad; m
    for the gripper), or is one value per 7-layout column; with `ee_tolerance` (m), a step whose end effector is
    farther than that from the logged one diverges too.
    """
    begin = time.perf_counter()
    commands = _rows(actions, "actions")
    logged = _rows(states, "states")
    if logged.shape != commands.shape:
        raise UsageError(f"states: shape {logged.shape} differs from the actions' {commands.shape}")
    tolerance = np.broadcast_to(np.asarray(joint_tolerance, dtype=np.float64), (len(STATE_NAMES),))
    if not (tolerance >= 0).all() or not (ee_tolerance is None or ee_tolerance >= 0):
        raise UsageError(f"tolerances must be >= 0, got {joint_tolerance!r} and {ee_tolerance!r}")
    replayed = simulate(piper, commands, fps, initial_state=logged[0])
    compared = len(STATE_NAMES) if piper.has_gripper else len(PIPER_JOINTS)
    error = np.zeros_like(logged)
    error[:, :compared] = np.abs(logged[:, :compared] - replayed[:, :compared])
    ee = np.linalg.norm(forward_kinematics(piper, logged) - forward_kinematics(piper, replayed), axis=1)

    first: int | None = None
    joint: str | None = None
    quantity: str | None = None
    size: float | None = None
    beyond = error > tolerance
    far = ee > ee_tolerance if ee_tolerance is not None else np.zeros(len(ee), dtype=bool)
    divergent = np.flatnonzero(beyond.any(axis=1) | far)
    if divergent.size:
        first = int(divergent[0])
        if beyond[first].any():
            column = int(np.argmax(np.where(beyond[first], error[first] / np.maximum(tolerance, 1e-300), -1.0)))
            joint, size = STATE_NAMES[column], float(error[first, column])
            unit = "m" if joint == "gripper" else "rad"
            quantity = (f"{joint}: logged {logged[first, column]:.6g}, replayed {replayed[first, column]:.6g} "
                        f"(differ by {size:.3g} {unit})")  # the values alone print alike under a tiny tolerance
        else:
            joint, size = "end effector", float(ee[first])
            quantity = f"end effector {size * 1e3:.3g} mm from the logged one"

    limits = piper.limits
    slack = {name: STATE_LIMIT_SLACK_RAD for name in PIPER_JOINTS} | {"gripper": STATE_LIMIT_SLACK_M}
    violations = (limit_violations(commands, STATE_NAMES, limits, "action")
                  + limit_violations(logged, STATE_NAMES, limits, "state", slack))  # fmt: skip
    velocity, acceleration = spikes(commands, STATE_NAMES, fps)
    return PiperReplayReport(
        steps=int(commands.shape[0]),
        joint_limit_violations=tuple(violations),
        velocity_spikes=tuple(velocity),
        acceleration_spikes=tuple(acceleration),
        joint_error_max=tuple(float(x) for x in error.max(axis=0)),
        joint_error_mean=tuple(float(x) for x in error.mean(axis=0)),
        ee_error_max=float(ee.max()),
        ee_error_mean=float(ee.mean()),
        first_divergent_step=first,
        divergent_joint=joint,
        divergent_quantity=quantity,
        divergence_size=size,
        seconds=time.perf_counter() - begin,
    )


def plot_ee_path(piper: PiperModel, logged_states: np.ndarray, replayed_states: np.ndarray, out: Path,
                 title: str) -> Path:  # fmt: skip
    """Write a PNG of the logged and replayed end-effector paths (x-y and x-z views, metres) to `out`; return it."""
    return plot_paths(forward_kinematics(piper, logged_states), forward_kinematics(piper, replayed_states),
                      Path(out), title)  # fmt: skip
