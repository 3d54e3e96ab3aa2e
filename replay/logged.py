"""Replaying logged real-robot episodes (imported LeRobot datasets) on the PiPER arm model.

A logged episode has no simulator seed: what can be re-executed is its command stream. The
replayer feeds the logged joint commands to the MuJoCo model of the AgileX PiPER arm
(`replay.piper`), deterministically, and compares the replayed joint states with the logged ones;
it also checks every logged state against its logged hash, every step's prompt hash against the
episode's route, the commands against the joint limits, and reports velocity and acceleration
spikes, joint and end-effector errors, and (optionally) a plot of the end-effector path.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from replay.divergence import Divergence
from schema.hashing import sha256_bytes
from schema.records import Episode, Route, RunHeader, Step
from town_core.policy import FrozenPolicy

if TYPE_CHECKING:
    from replay.piper import PiperModel


@dataclass(frozen=True)
class LoggedOptions:
    """How logged episodes are replayed."""

    # MJCF of the arm; None means piper-control's model with actuators added in code.
    model_path: str | None = None
    # Largest |logged - replayed| joint difference (rad; m for the gripper) still counted identical.
    joint_tolerance: float = 1e-4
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
        action = np.asarray(policy.infer(observation, route.resolved_prompt), dtype=np.float64)
        wanted = np.asarray(step.action, dtype=np.float64)
        if action.shape != wanted.shape:
            return Divergence(step.t, "action", f"re-inferred {action.size} values, logged {wanted.size}")
        gap = float(np.max(np.abs(action - wanted))) if action.size else 0.0
        if not gap <= options.action_tolerance:
            i = int(np.argmax(np.abs(action - wanted)))
            return Divergence(step.t, "action", f"action[{i}] logged {wanted[i]!r}, re-inferred {action[i]!r}", gap)
    return None


def is_logged(episode: Episode) -> bool:
    """Whether `episode` is an imported LeRobot episode (replayed on the arm model, not a simulator)."""
    return episode.backend == "lerobot" or episode.backend.startswith("lerobot:")


def replay_logged(route: Route, episode: Episode, logged: list[Step], piper: PiperModel, options: LoggedOptions,
                  header: RunHeader) -> tuple[Divergence | None, list[str], float]:  # fmt: skip
    """(first divergence or None, report lines, seconds) of one logged episode."""
    from replay.piper import plot_ee_path
    from replay.piper import replay_logged as replay_commands

    start = time.perf_counter()
    for step in logged:
        if step.prompt_sha256 != route.resolved_prompt_sha256:
            detail = f"logged {step.prompt_sha256[:12]}..., route p* {route.resolved_prompt_sha256[:12]}..."
            return Divergence(step.t, "prompt", detail), [], time.perf_counter() - start
        if sha256_bytes(np.asarray(step.proprio, dtype="<f8").tobytes()) != step.state_sha256:
            return Divergence(step.t, "state", "the logged state does not hash to its state_sha256"), [], 0.0
    if not logged:
        return None, ["no steps"], time.perf_counter() - start
    if options.policy is not None:
        inferred = reinfer(route, logged, header, options)
        if inferred is not None:
            return inferred, [], time.perf_counter() - start
    fps = episode.backend_config.get("fps")
    if not isinstance(fps, int | float) or isinstance(fps, bool) or fps <= 0:
        return Divergence(-1, "backend_config", f"fps is {fps!r}, not a positive number"), [], 0.0
    actions = np.array([s.action for s in logged], dtype=np.float64)
    states = np.array([s.proprio for s in logged], dtype=np.float64)
    report = replay_commands(piper, actions, states, float(fps), joint_tolerance=options.joint_tolerance)
    lines = [
        f"joint error max {max(report.joint_error_max):.3g} (mean {np.mean(report.joint_error_mean):.3g}); "
        f"end effector error max {report.ee_error_max * 1e3:.3g} mm (mean {report.ee_error_mean * 1e3:.3g} mm)",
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
    divergence = None
    if report.first_divergent_step is not None:
        divergence = Divergence(report.first_divergent_step, "state", report.divergent_quantity or "joint state",
                                report.divergence_size)  # fmt: skip
    return divergence, lines, time.perf_counter() - start
