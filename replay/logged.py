"""Replaying logged real-robot episodes (imported LeRobot datasets) on the PiPER arm model.

A logged episode has no simulator seed: what can be re-executed is its command stream. The
replayer feeds the logged joint commands to the MuJoCo model of the AgileX PiPER arm
(`replay.piper`), deterministically, and compares the replayed joint states with the logged ones;
it also checks every logged state against its logged hash, every step's prompt hash against the
episode's route, the commands against the joint limits, and reports velocity and acceleration
spikes, joint and end-effector errors, and (optionally) a plot of the end-effector path.

A real arm never follows a model bit for bit: the replay reports its tracking error against a physical
tolerance (`TRACKING_TOLERANCE`, `EE_TOLERANCE`) and says "tracked" when every step is within it, "diverged"
from the first step that is not. "identical" stays what it means for simulated episodes: every replayed
state equal to the logged one, bit for bit.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from replay.divergence import Divergence
from schema.errors import DataError, UsageError
from schema.hashing import sha256_bytes
from schema.records import Episode, Route, RunHeader, Step
from town_core.policy import FrozenPolicy
from town_core.recording import flat_action

if TYPE_CHECKING:
    from replay.piper import PiperModel


# The physical tolerance of a logged episode's replay on the arm model, per 7-layout column: 2 mrad per arm
# joint (at the PiPER's reach of about half a metre, 2 mrad moves the hand by about 1 mm) and 1 mm of gripper
# opening. A real PiPER log tracks its model within about 0.6 mrad and 0.1 mm; an error past these is a
# command the arm did not follow (a collision, a dropped frame, an edited log), not servo lag.
ARM_JOINT_TOLERANCE = 2e-3  # rad
GRIPPER_TOLERANCE = 1e-3  # m
TRACKING_TOLERANCE = (ARM_JOINT_TOLERANCE,) * 6 + (GRIPPER_TOLERANCE,)
# The same tolerance at the end effector: the distance between the logged and the replayed hand.
EE_TOLERANCE = 1e-3  # m
# Values a frame of the PiPER's 7-layout (joint1..joint6, then the gripper's opening), and what a LeRobot
# `robot_type` naming it contains.
PIPER_WIDTH = 7
PIPER_ROBOT_TYPE = "piper"


@dataclass(frozen=True)
class LoggedOptions:
    """How logged episodes are replayed."""

    # MJCF of the arm; None means piper-control's model with actuators added in code.
    model_path: str | None = None
    # Largest |logged - replayed| joint difference (rad; m for the gripper) a tracked step may have, for every
    # column; None means the physical tolerance (TRACKING_TOLERANCE per column and EE_TOLERANCE at the hand).
    joint_tolerance: float | None = None
    # Folder for end-effector path plots; None writes none.
    plot_dir: str | None = None
    # A deterministic policy to re-infer every logged action from its logged observation, or None.
    policy: FrozenPolicy | None = None
    # Largest |logged - re-inferred| action difference still counted identical (datasets store float32).
    action_tolerance: float = 1e-6


def reinfer(route: Route, logged: list[Step], header: RunHeader, options: LoggedOptions) -> Divergence | None:
    """The first logged action the supplied policy does not reproduce from its logged observation.

    The policy sees what a LeRobot policy sees: `observation.state` (the logged joint state),
    `timestamp` and `frame_index`, under the route's resolved prompt. It must be the policy the
    header names (id and parameter hash), else the episode cannot be re-inferred here.
    """
    policy = options.policy
    assert policy is not None
    named = header.policy
    if named is None or (policy.policy_id, policy.parameter_sha256) != (named.policy_id, named.parameter_sha256):
        said = "no policy" if named is None else f"{named.policy_id} ({named.parameter_sha256[:12]}...)"
        raise ValueError(f"the supplied policy {policy.policy_id} ({policy.parameter_sha256[:12]}...) is not the "
                         f"logged one: the header names {said}")  # fmt: skip
    policy.reset()
    for step in logged:
        observation = {"observation.state": np.asarray(step.proprio, dtype=np.float32),
                       "timestamp": step.timestamp, "frame_index": step.t}  # fmt: skip
        values, shape = flat_action(policy.infer(observation, route.resolved_prompt))
        action, wanted = np.asarray(values), np.asarray(step.action, dtype=np.float64)
        if shape != step.action_shape or action.shape != wanted.shape:
            inferred, recorded = list(shape or action.shape), list(step.chunk_shape)
            return Divergence(step.t, "action", f"re-inferred an action of shape {inferred}, logged {recorded}")
        gap = float(np.max(np.abs(action - wanted))) if action.size else 0.0
        if not gap <= options.action_tolerance:
            i = int(np.argmax(np.abs(action - wanted)))
            return Divergence(step.t, "action", f"action[{i}] logged {wanted[i]!r}, re-inferred {action[i]!r}", gap)
    return None


def is_logged(episode: Episode) -> bool:
    """Whether `episode` is an imported LeRobot episode (replayed on the arm model, not a simulator)."""
    return episode.backend == "lerobot" or episode.backend.startswith("lerobot:")


@dataclass(frozen=True)
class LoggedReplay:
    """The outcome of replaying one logged episode on the arm model."""

    # The first step beyond the tolerance (or another difference), None when every step is within it.
    divergence: Divergence | None
    # Report lines: errors, joint limits, spikes, plots.
    lines: list[str]
    seconds: float
    # Whether every replayed state equals the logged one exactly (the replay is then "identical").
    exact: bool = False
    # The tolerance the states were compared with, for the report ("" when no state was compared).
    tolerance: str = ""


def tolerance_text(options: LoggedOptions) -> str:
    """The tolerance `options` compare logged and replayed states with, in words."""
    if options.joint_tolerance is None:
        return (f"{ARM_JOINT_TOLERANCE * 1e3:g} mrad per joint, {GRIPPER_TOLERANCE * 1e3:g} mm gripper, "
                f"{EE_TOLERANCE * 1e3:g} mm end effector")  # fmt: skip
    return f"{options.joint_tolerance:g} per joint"


def is_piper_robot_type(robot_type: str | None) -> bool:
    """Whether a LeRobot `robot_type` names the AgileX PiPER (`PIPER_ROBOT_TYPE` in it, any case: "piper",
    "agilex_piper", "piper_follower"); None (a dataset that does not say) is taken to be one."""
    return robot_type is None or PIPER_ROBOT_TYPE in robot_type.lower()


def not_piper_reason(episode: Episode, logged: list[Step]) -> str | None:
    """Why `episode` is not a PiPER episode the arm model can replay (its robot type, or a step whose state or
    command is not the PiPER's 7 joint values), or None."""
    robot_type = episode.backend_config.get("robot_type")
    if robot_type is None and episode.backend.startswith("lerobot:"):
        robot_type = episode.backend[len("lerobot:"):]
    if not is_piper_robot_type(None if robot_type is None else str(robot_type)):
        return (f"robot_type {str(robot_type)!r} is not the AgileX PiPER, the only arm this replayer models "
                "(its episodes verify and report as any other)")  # fmt: skip
    for step in logged:
        widths = {len(step.action), len(step.proprio) if step.proprio is not None else 0}
        if widths != {PIPER_WIDTH}:
            state = "no state" if step.proprio is None else f"{len(step.proprio)} state values"
            return (f"step t={step.t} logs {state} and {len(step.action)} command values: the PiPER model "
                    f"replays its {PIPER_WIDTH} joint values (joint1..joint6, gripper)")  # fmt: skip
    return None


def foreign_route(route: Route, episode: Episode) -> str | None:
    """Why an imported episode's route was decided for another dataset episode (as `town verify` checks under I2:
    the importer gives dataset episode N's route input id "N", and a re-resolved route the logged task as its
    instruction), or None."""
    index = episode.backend_config.get("episode_index")
    if episode.route_origin is None or not isinstance(index, int) or isinstance(index, bool):
        return None
    if route.input_id != str(index):
        return (f"route {route.route_id} was decided for input_id {route.input_id!r}, not for dataset episode "
                f"{index} (input_id '{index}')")  # fmt: skip
    if episode.route_origin == "re_resolved" and route.instruction != episode.task:
        return (f"re-resolved route {route.route_id} resolved {route.instruction!r}, not the logged task "
                f"{episode.task!r}")  # fmt: skip
    return None


def replay_logged(route: Route, episode: Episode, logged: list[Step], piper: PiperModel, options: LoggedOptions,
                  header: RunHeader) -> LoggedReplay:  # fmt: skip
    """Replay one logged episode: hashes and prompts, re-inferred actions (with a policy), then its commands.

    Raises ValueError when it cannot be replayed here (an episode of another robot or of other than the PiPER's 7
    values a frame, a supplied policy that is not the logged one, steps holding action chunks, which the arm cannot
    take as one command per frame, a one-frame episode, whose only state precedes its only command, an fps the
    model's timestep cannot follow).
    """
    from replay.piper import plot_ee_path
    from replay.piper import replay_logged as replay_commands

    start = time.perf_counter()
    chunked = next((s for s in logged if s.action_shape is not None), None)
    if chunked is not None:
        raise ValueError(f"step t={chunked.t} holds an action chunk of shape {list(chunked.chunk_shape)}: the arm "
                         "model replays one command per frame")  # fmt: skip
    other = not_piper_reason(episode, logged)
    if other is not None:
        raise ValueError(other)
    foreign = foreign_route(route, episode)
    if foreign is not None:
        return LoggedReplay(Divergence(-1, "route", foreign), [], time.perf_counter() - start)
    for step in logged:
        if step.prompt_sha256 != route.resolved_prompt_sha256:
            detail = f"logged {step.prompt_sha256[:12]}..., route p* {route.resolved_prompt_sha256[:12]}..."
            return LoggedReplay(Divergence(step.t, "prompt", detail), [], time.perf_counter() - start)
        if sha256_bytes(np.asarray(step.proprio, dtype="<f8").tobytes()) != step.state_sha256:
            return LoggedReplay(Divergence(step.t, "state", "the logged state does not hash to its state_sha256"), [],
                                time.perf_counter() - start)  # fmt: skip
    if options.policy is not None and logged:
        inferred = reinfer(route, logged, header, options)
        if inferred is not None:
            return LoggedReplay(inferred, [], time.perf_counter() - start)
    if not logged and episode.steps:
        return LoggedReplay(None, [], time.perf_counter() - start)  # the replayer reports the missing steps
    if len(logged) < 2:
        # A command's effect shows in the state logged with the next frame: with one frame (or none) no command
        # is ever compared with a state, and "identical" would claim what was not checked.
        raise ValueError(f"an episode of {len(logged)} frame{'' if len(logged) == 1 else 's'}: its only state "
                         "precedes its only command, so no command can be compared with a logged state (prompt "
                         "and state hashes checked)" if logged else "an episode of no frames: nothing to replay")
    fps = episode.backend_config.get("fps")
    if not isinstance(fps, int | float) or isinstance(fps, bool) or fps <= 0:
        return LoggedReplay(Divergence(-1, "backend_config", f"fps is {fps!r}, not a positive number"), [], 0.0)
    actions = np.array([s.action for s in logged], dtype=np.float64)
    states = np.array([s.proprio for s in logged], dtype=np.float64)
    physical = options.joint_tolerance is None
    tolerance = TRACKING_TOLERANCE if options.joint_tolerance is None else options.joint_tolerance
    try:
        report = replay_commands(piper, actions, states, float(fps), joint_tolerance=tolerance,
                                 ee_tolerance=EE_TOLERANCE if physical else None)  # fmt: skip
    except (UsageError, DataError) as err:  # e.g. an fps beyond the model's timestep: this episode's problem
        raise ValueError(str(err)) from None
    arm = max(report.joint_error_max[:6])
    lines = [
        f"tracking error: arm joints max {arm * 1e3:.3g} mrad (mean {np.mean(report.joint_error_mean[:6]) * 1e3:.3g}"
        f" mrad), gripper max {report.joint_error_max[6] * 1e3:.3g} mm; end effector error max "
        f"{report.ee_error_max * 1e3:.3g} mm (mean {report.ee_error_mean * 1e3:.3g} mm); tolerance "
        f"{tolerance_text(options)}",
    ]
    for v in report.joint_limit_violations:
        lines.append(f"joint limit ({v.source}): {v.joint} outside its range from step {v.first_t} "
                     f"({v.count} steps, worst by {v.worst:.3g})")  # fmt: skip
    for kind, spikes in (("velocity", report.velocity_spikes), ("acceleration", report.acceleration_spikes)):
        for s in spikes[:5]:
            lines.append(f"{kind} spike: {s.joint} at step {s.t}: {s.value:.3g}")
        if len(spikes) > 5:
            lines.append(f"... {len(spikes) - 5} more {kind} spikes")
    if options.plot_dir is not None:
        from replay.piper import simulate

        replayed = simulate(piper, actions, float(fps), initial_state=states[0])
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", episode.episode_id) + "_ee_path.png"
        path = plot_ee_path(piper, states, replayed, Path(options.plot_dir) / name, f"episode {episode.episode_id}")
        lines.append(f"end-effector path: {path}")
    if options.policy is not None:
        lines.append(f"every action re-inferred by {options.policy.policy_id} within {options.action_tolerance:g}")
    # The last command's effect would show in a state logged after it, and the episode ends there.
    lines.append(f"last command (step {logged[-1].t}) followed by no logged state: checked against the joint limits "
                 "and for spikes only")  # fmt: skip
    divergence = None
    if report.first_divergent_step is not None:
        beyond = f" (beyond the tolerance: {tolerance_text(options)})"
        divergence = Divergence(report.first_divergent_step, "state", (report.divergent_quantity or "joint state")
                                + beyond, report.divergence_size)  # fmt: skip
    exact = max(report.joint_error_max) == 0.0 and report.ee_error_max == 0.0
    return LoggedReplay(divergence, lines, time.perf_counter() - start, exact, tolerance_text(options))
