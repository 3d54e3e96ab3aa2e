"""The PiPER arm: model loading, deterministic dynamic replay, tracking, replay reports, the end-effector plot."""

from __future__ import annotations

import importlib.resources
from pathlib import Path

import numpy as np
import pytest

from replay.piper import (
    GRIPPER_MAX,
    JOINT_LIMITS,
    PIPER_JOINTS,
    SPEED_LIMITS,
    STATE_NAMES,
    PiperModel,
    forward_kinematics,
    load_piper_model,
    plot_ee_path,
    replay_logged,
    simulate,
)
from schema.errors import DataError, UsageError

FPS = 30.0
STEPS = 600  # 20 s at 30 Hz: a typical LeRobot episode
# A pose well inside every range (joint2 and joint3 are one-sided), gripper half open.
Episode = tuple[np.ndarray, np.ndarray]  # (actions, states)
HOME = np.array([0.0, 0.6, -0.6, 0.0, 0.0, 0.0, 0.04])
GOAL = np.array([1.0, 1.7, -1.5, 0.8, -0.7, 1.1, 0.07])


@pytest.fixture(scope="module")
def piper() -> PiperModel:
    return load_piper_model()


def minimum_jerk(start: np.ndarray, goal: np.ndarray, steps: int, fps: float, *, hold: float = 2.0,
                 duration: float = 8.0) -> np.ndarray:  # fmt: skip
    """steps x 7 commands: rest at `start` for `hold` s, a minimum-jerk move to `goal` over `duration` s, rest."""
    s = np.clip((np.arange(steps) / fps - hold) / duration, 0.0, 1.0)[:, None]
    commands: np.ndarray = start + (goal - start) * (10 * s**3 - 15 * s**4 + 6 * s**5)
    return commands


@pytest.fixture(scope="module")
def episode(piper: PiperModel) -> Episode:
    """(actions, states) of a smooth episode recorded from the model itself."""
    actions = minimum_jerk(HOME, GOAL, STEPS, FPS)
    return actions, simulate(piper, actions, FPS)


# --- the model ---------------------------------------------------------------------------------------------------


def test_default_model_loads_offline_with_servos_coupled_fingers_and_ee_site(piper: PiperModel) -> None:
    model = piper.model
    assert model.nq == 8 and model.nu == 7
    assert [model.actuator(i).name for i in range(model.nu)] == [*PIPER_JOINTS, "gripper"]
    assert model.neq == 1  # joint8 follows joint7
    assert model.site(piper.ee_site).id >= 0
    assert piper.source.startswith("piper-control ")
    assert piper.limits == JOINT_LIMITS and piper.limits["gripper"] == (0.0, GRIPPER_MAX)


def test_sha256_is_stable_across_loads_and_follows_the_timestep(piper: PiperModel) -> None:
    assert len(piper.sha256) == 64
    assert load_piper_model().sha256 == piper.sha256
    assert load_piper_model(timestep=1 / 240).sha256 != piper.sha256


@pytest.mark.parametrize("content", [None, "not xml at all", "<mujoco><worldbody/></mujoco>"])
def test_a_bad_model_path_is_a_one_line_usage_error(tmp_path: Path, content: str | None) -> None:
    path = tmp_path / "arm.xml"
    if content is not None:
        path.write_text(content)
    with pytest.raises(UsageError) as info:
        load_piper_model(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)


def test_another_mjcf_is_accepted_and_its_finger_signs_are_read_from_the_ranges(tmp_path: Path) -> None:
    # A variant whose first finger opens towards negative q: the 7-layout still means total opening.
    text = importlib.resources.files("piper_control").joinpath("models/piper_grav_comp.xml").read_text()
    flipped = text.replace('axis="0 0 -1" type="slide" range="0 0.04"', 'axis="0 0 1" type="slide" range="-0.04 0"', 1)
    assert flipped != text
    path = tmp_path / "flipped.xml"
    path.write_text(flipped)
    other = load_piper_model(path)
    assert other.source == str(path) and other.finger_signs == (-1.0, 1.0)
    assert other.limits["gripper"] == (0.0, GRIPPER_MAX)
    actions = minimum_jerk(HOME, GOAL, 120, FPS, hold=0.5, duration=2.0)
    states = simulate(other, actions, FPS)
    np.testing.assert_allclose(states[-1, 6], GOAL[6], atol=1e-3)
    assert other.model.qpos0[other.finger_qpos[0]] == 0.0
    report = replay_logged(other, actions, states, FPS)
    assert report.first_divergent_step is None


# --- simulate and forward kinematics ------------------------------------------------------------------------------


def test_simulate_is_bit_for_bit_deterministic(piper: PiperModel, episode: Episode) -> None:
    actions, states = episode
    again = simulate(piper, actions, FPS)
    assert again.shape == (STEPS, len(STATE_NAMES))
    assert again.tobytes() == states.tobytes()


def test_state_zero_is_the_initial_state(piper: PiperModel, episode: Episode) -> None:
    actions, states = episode
    assert states[0].tobytes() == actions[0].tobytes()  # from the first action, at rest
    start = np.array([0.3, 1.0, -1.0, 0.2, 0.1, -0.2, 0.01])
    assert simulate(piper, actions[:3], FPS, initial_state=start)[0].tobytes() == start.tobytes()


def test_forward_kinematics_at_zero_is_finite_and_reproducible(piper: PiperModel) -> None:
    zero = forward_kinematics(piper, np.zeros(7))
    assert zero.shape == (1, 3) and np.isfinite(zero).all()
    assert forward_kinematics(piper, np.zeros((2, 7))).tobytes() == np.vstack([zero, zero]).tobytes()
    # The arm folded at zero: the hand sits in front of the base, above the shoulder height of 0.123 m.
    assert 0.1 < zero[0, 0] < 0.3 and zero[0, 2] > 0.123
    # The gripper opening moves the fingers, not the end-effector site.
    assert forward_kinematics(piper, np.array([0, 0, 0, 0, 0, 0, GRIPPER_MAX])).tobytes() == zero.tobytes()


def test_a_smooth_trajectory_is_tracked_within_millimetres(piper: PiperModel, episode: Episode) -> None:
    actions, states = episode
    commanded, reached = forward_kinematics(piper, actions), forward_kinematics(piper, states)
    # state[t + 1] is where action[t] took the arm after one frame; state[t] also includes that frame's lag.
    after = np.linalg.norm(reached[1:] - commanded[:-1], axis=1)
    lagged = np.linalg.norm(reached - commanded, axis=1)
    print(f"\ntracking: end effector within {after.max() * 1e3:.3f} mm of the previous command "
          f"(mean {after.mean() * 1e3:.3f} mm), {lagged.max() * 1e3:.3f} mm of the current one; path length "
          f"{np.linalg.norm(np.diff(commanded, axis=0), axis=1).sum():.3f} m; joint error max "
          f"{np.abs(states[1:] - actions[:-1]).max():.2e} rad")  # fmt: skip
    assert after.max() < 2e-3 and lagged.max() < 6e-3
    assert np.abs(states[-1] - GOAL).max() < 1e-3  # settled at the goal


def test_bad_inputs_are_refused(piper: PiperModel) -> None:
    with pytest.raises(UsageError):
        simulate(piper, np.zeros((5, 6)), FPS)
    with pytest.raises(UsageError):
        simulate(piper, np.zeros((5, 7)), 0.0)
    with pytest.raises(UsageError):
        simulate(piper, np.zeros((5, 7)), 1e4)  # faster than one physics step per frame
    bad = np.tile(HOME, (5, 1))
    bad[3, 2] = np.nan
    with pytest.raises(DataError, match="step 3"):
        simulate(piper, bad, FPS)
    with pytest.raises(UsageError):
        replay_logged(piper, np.tile(HOME, (5, 1)), np.tile(HOME, (4, 1)), FPS)


# --- replay reports -----------------------------------------------------------------------------------------------


def test_its_own_simulated_data_replays_identically(piper: PiperModel, episode: Episode) -> None:
    actions, states = episode
    report = replay_logged(piper, actions, states, FPS)
    assert report.steps == STEPS
    assert report.joint_error_max == (0.0,) * 7 and report.joint_error_mean == (0.0,) * 7
    assert report.ee_error_max == 0.0 and report.ee_error_mean == 0.0
    assert report.first_divergent_step is None and report.divergent_joint is None
    assert report.divergent_quantity is None and report.divergence_size is None
    assert report.joint_limit_violations == () and report.velocity_spikes == () and report.acceleration_spikes == ()
    assert report == replay_logged(piper, actions, states, FPS)  # `seconds` is not compared


@pytest.mark.parametrize(("k", "column", "delta"), [(100, 2, 0.01), (250, 4, -0.02), (0, 0, 0.05), (400, 6, 0.005)])
def test_one_altered_action_diverges_at_the_next_step(piper: PiperModel, episode: Episode,
                                                      k: int, column: int, delta: float) -> None:  # fmt: skip
    actions, states = episode
    altered = actions.copy()
    altered[k, column] += delta
    report = replay_logged(piper, altered, states, FPS)
    assert report.first_divergent_step == k + 1  # state[k] was logged before action[k] acted
    assert report.divergent_joint == STATE_NAMES[column]
    assert report.divergent_quantity is not None and report.divergent_quantity.startswith(STATE_NAMES[column])
    assert report.divergence_size is not None and report.divergence_size > 1e-4
    assert max(report.joint_error_max) > 0 and report.ee_error_max > 0


def test_an_altered_logged_state_diverges_at_that_step(piper: PiperModel, episode: Episode) -> None:
    actions, states = episode
    noisy = states.copy()
    noisy[300, 1] += 2e-4
    report = replay_logged(piper, actions, noisy, FPS)
    assert (report.first_divergent_step, report.divergent_joint) == (300, "joint2")
    assert report.divergence_size == pytest.approx(2e-4)
    assert replay_logged(piper, actions, noisy, FPS, joint_tolerance=1e-3).first_divergent_step is None


def test_an_action_outside_a_range_is_a_joint_limit_violation(piper: PiperModel, episode: Episode) -> None:
    actions, states = episode
    beyond = actions.copy()
    beyond[120:125, 4] = JOINT_LIMITS["joint5"][1] + 0.05  # five steps past joint5's upper limit
    report = replay_logged(piper, beyond, states, FPS)
    commanded = [v for v in report.joint_limit_violations if v.source == "action"]
    assert len(commanded) == 1
    (v,) = commanded
    assert (v.joint, v.first_t, v.count) == ("joint5", 120, 5)
    assert v.worst == pytest.approx(0.05)
    # The servo clips the command at the limit (soft limits let the joint sit a hair past it): no state violation.
    assert not [v for v in report.joint_limit_violations if v.source == "state"]
    assert report.first_divergent_step == 121


def test_a_logged_state_outside_a_range_is_reported(piper: PiperModel, episode: Episode) -> None:
    actions, states = episode
    wrong = states.copy()
    wrong[50, 6] = GRIPPER_MAX + 0.01
    (v,) = replay_logged(piper, actions, wrong, FPS).joint_limit_violations
    assert (v.joint, v.source, v.first_t, v.count) == ("gripper", "state", 50, 1)


def test_a_one_radian_step_at_30_hz_is_a_velocity_spike(piper: PiperModel, episode: Episode) -> None:
    actions, states = episode
    jumped = actions.copy()
    jumped[200:, 0] += 1.0  # joint1 jumps by 1 rad between steps 199 and 200: 30 rad/s
    report = replay_logged(piper, jumped, states, FPS)
    (spike,) = report.velocity_spikes
    assert (spike.joint, spike.t) == ("joint1", 200)
    moving = (actions[200, 0] - actions[199, 0]) * FPS  # the smooth move's own speed there
    assert spike.value == pytest.approx(30.0 + moving) and spike.value > SPEED_LIMITS["joint1"]
    # The same step is 900 rad/s^2 in, and out on the next step.
    assert [(s.joint, s.t) for s in report.acceleration_spikes] == [("joint1", 200), ("joint1", 201)]


def test_a_gripper_snap_is_not_a_spike(piper: PiperModel, episode: Episode) -> None:
    actions, states = episode
    snapped = actions.copy()
    snapped[300:, 6] = 0.0  # closed in one frame, as teleoperation often commands
    report = replay_logged(piper, snapped, states, FPS)
    assert report.velocity_spikes == () and report.acceleration_spikes == ()


# --- the plot -----------------------------------------------------------------------------------------------------


def test_plot_ee_path_writes_a_png(piper: PiperModel, episode: Episode, tmp_path: Path) -> None:
    actions, states = episode
    replayed = simulate(piper, actions, FPS, initial_state=states[0]) + np.array([0.02, 0, 0, 0, 0, 0, 0])
    out = plot_ee_path(piper, states, replayed, tmp_path / "plots" / "ee.png", "episode 0")
    assert out == tmp_path / "plots" / "ee.png"
    data = out.read_bytes()
    assert len(data) > 10_000 and data[:8] == b"\x89PNG\r\n\x1a\n"

