"""The tabletop simulator: scripted success per task, failure of wrong placements, determinism, axes, bad input."""

from __future__ import annotations

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from replay.sim.axes import AXES, CELL_AXES, perturbation
from replay.sim.env import TabletopEnv
from replay.sim.scripted import PARK_POSE, PickPlaceController, Target
from replay.sim.tasks import SUITES, SimTask, task_by_name, tasks

ALL_TASKS = [t for s in SUITES for t in tasks(s)]
SPATIAL = tasks("spatial")[0]


def _yaw(env: TabletopEnv, inst: str) -> float:
    w, _, _, z = (float(v) for v in env.data.xquat[env.model.body(inst).id])
    return 2 * math.atan2(z, w)


def pick_place(env: TabletopEnv, obj: str, target: str, relation: str, *, dx: float = 0.0, budget: int = 400) -> int:
    """Move `obj` onto/into `target` with the scripted controller fed ground-truth poses; returns steps used."""
    gt = env.ground_truth()
    cls = {p.instance: p.cls for p in env.layout.objects}
    (px, py, pz), (qx, qy, qz) = gt[obj], gt[target]
    ctrl = PickPlaceController(Target(px, py, pz, cls[obj], yaw=_yaw(env, obj)),
                               Target(qx + dx, qy, qz, cls[target], relation))  # fmt: skip
    obs = env.observe()
    n = 0
    while not ctrl.done and n < budget:
        obs = env.step(ctrl.action(obs["proprio"]))
        n += 1
    return n


def solve(env: TabletopEnv, task: SimTask) -> int:
    """Run the task's goal predicates one after another; two items into one container go to either side."""
    steps = 0
    for k, (rel, obj, target) in enumerate(task.goal):
        shared = sum(1 for g in task.goal if g[2] == target) > 1 and rel == "In"
        steps += pick_place(env, obj, target, rel, dx=(-0.045 if k == 0 else 0.045) if shared else 0.0)
    return steps


@pytest.mark.slow
@pytest.mark.parametrize("task", ALL_TASKS, ids=lambda t: t.name[:60])
def test_scripted_ground_truth_control_succeeds(task: SimTask) -> None:
    for seed in (0, 1):
        env = TabletopEnv(task, "none", seed)
        env.reset()
        assert not env.success(), "the goal must not hold at the start"
        steps = solve(env, task)
        assert steps <= task.max_steps
        assert env.success(), f"{task.name} seed {seed}: scripted ground-truth control failed"
        env.close()


@pytest.mark.parametrize(
    ("name", "obj", "target", "rel"),
    [
        (SPATIAL.name, "black_bowl_2", "plate_1", "On"),  # the other bowl
        ("pick_up_the_milk_and_place_it_in_the_basket", None, "basket_1", "In"),  # a distractor, not the milk
        ("put_the_bowl_on_the_plate", "black_bowl_1", "stove_1", "On"),  # the wrong target
        (
            "put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate",
            "white_mug_1",
            "plate_2",
            "On",
        ),  # the wrong side
    ],  # fmt: skip
)
def test_wrong_placement_is_a_failure(name: str, obj: str | None, target: str, rel: str) -> None:
    task = task_by_name(name)
    env = TabletopEnv(task, "none", 3)
    env.reset()
    if obj is None:
        obj = next(p.instance for p in env.layout.objects if p.instance not in (task.goal[0][1], target))
    pick_place(env, obj, target, rel)
    assert env.holds(rel, obj, target), "the wrong placement itself must have worked"
    assert not env.success()


@pytest.mark.parametrize("task", ALL_TASKS[::3], ids=lambda t: t.name[:60])
def test_no_action_is_a_failure(task: SimTask) -> None:
    env = TabletopEnv(task, "none", 0)
    env.reset()
    for _ in range(20):
        env.step(PARK_POSE)
    assert not env.success()


def _actions(n: int) -> list[tuple[float, float, float, float, float]]:
    rng = np.random.default_rng(0)
    return [(float(x), float(y), float(z), float(w), float(g))
            for x, y, z, w, g in rng.uniform([-0.3, -0.3, 0.02, -1, 0], [0.3, 0.3, 0.3, 1, 1], (n, 5))]  # fmt: skip


def test_same_inputs_give_bit_identical_episodes_whether_rendered_or_not() -> None:
    a, b = TabletopEnv(SPATIAL, "light", 11), TabletopEnv(SPATIAL, "light", 11)
    assert a.model_sha256 == b.model_sha256
    a.reset()
    b.reset()
    assert a.initial_state_sha256 == b.initial_state_sha256 == a.state_sha256()
    for k, act in enumerate(_actions(50)):
        oa = a.step(act)
        b.step(act)
        if k % 7 == 0:
            assert oa["image"].shape == (128, 128, 3) and oa["depth"].dtype == np.float32  # only `a` renders
        assert a.state_sha256() == b.state_sha256()
    assert np.array_equal(a.observe()["image"], b.observe()["image"])


def test_restore_continues_bit_identically() -> None:
    env = TabletopEnv(SPATIAL, "none", 5)
    env.reset()
    acts = _actions(40)
    for act in acts[:20]:
        env.step(act)
    saved, t = env.state_vector(), env.t
    image = env.observe()["image"]
    for act in acts[20:]:
        env.step(act)
    final = env.state_sha256()
    env.restore(saved)
    assert env.t == t
    assert np.array_equal(env.observe()["image"], image)
    for act in acts[20:]:
        env.step(act)
    assert env.state_sha256() == final


def test_observation_is_read_only_and_lazy() -> None:
    env = TabletopEnv(SPATIAL, "noise", 2)
    obs = env.reset()
    assert set(obs) == {"t", "proprio", "image", "depth"} and obs["t"] == 0
    old = env.step(PARK_POSE)
    env.step(PARK_POSE)
    assert old["t"] == 1 and env.t == 2
    replay = TabletopEnv(SPATIAL, "noise", 2)
    replay.reset()
    assert np.array_equal(old["image"], replay.step(PARK_POSE)["image"]), "a stale observation shows its own step"
    with pytest.raises(ValueError):
        obs["proprio"][0] = 1.0


def _initial(task: SimTask, axis: str, seed: int) -> TabletopEnv:
    env = TabletopEnv(task, axis, seed)
    env.reset()
    return env


@pytest.mark.parametrize("axis", AXES)
def test_each_axis_changes_what_it_claims(axis: str) -> None:
    seed = 7
    task = task_by_name("put_the_bowl_on_the_plate")
    base, env = _initial(task, "none", seed), _initial(task, axis, seed)
    same_physics = env.initial_state_sha256 == base.initial_state_sha256
    same_image = np.array_equal(env.observe()["image"], base.observe()["image"])
    change = perturbation(axis, seed).as_dict()
    if axis in ("camera", "light", "background", "noise"):
        assert same_physics and not same_image, change
        assert len(change) > 3
    elif axis == "robot":
        assert not np.allclose(env.observe()["proprio"], base.observe()["proprio"], atol=0.02)
        gt, base_gt = env.ground_truth(), base.ground_truth()
        assert all(math.dist(gt[k], base_gt[k]) < 2e-3 for k in base_gt)
    elif axis == "layout":
        moved = [k for k, v in base.ground_truth().items() if math.dist(v[:2], env.ground_truth()[k][:2]) > 0.02]
        assert len(moved) >= 3 and len(env.ground_truth()) > len(base.ground_truth())
    else:
        assert env.model_sha256 == base.model_sha256 and same_physics and same_image
        assert change == {"axis": "language", "seed": seed, "severity": 0.0}


def test_severities_span_a_range() -> None:
    sev = [perturbation("camera", s).severity for s in range(40)]
    assert min(sev) < 0.35 and max(sev) > 0.8
    tilt = [perturbation("camera", s).camera_tilt_deg for s in range(40)]
    assert 1.0 < max(tilt) <= 5.0


def test_unknown_axis_is_a_value_error_listing_valid_axes() -> None:
    with pytest.raises(ValueError, match="valid axes: " + ", ".join(CELL_AXES)):
        TabletopEnv(SPATIAL, "gravity", 0)


@pytest.mark.parametrize("action", [(0, 0, 0.1, 0, math.nan), (0, 0, 0.1, 0), (0, 0, 0.1, 0, 0, 1), ("a",) * 5,
                                    (0, 0, math.inf, 0, 0)])  # fmt: skip
def test_bad_action_is_a_value_error(action: tuple[object, ...]) -> None:
    env = TabletopEnv(SPATIAL, "none", 0)
    env.reset()
    with pytest.raises(ValueError, match="5 finite numbers"):
        env.step(action)  # type: ignore[arg-type]


def test_unknown_task_lists_nearest_names() -> None:
    with pytest.raises(KeyError, match="put_the_bowl_on_the_plate"):
        task_by_name("put_the_bowl_on_plate")


def test_spatial_clause_picks_exactly_one_bowl_in_every_layout() -> None:
    from replay.sim.layouts import _holds, sample_layout
    from replay.sim.tasks import _REGISTRY, layout_rng

    for task in tasks("spatial"):
        clause = _REGISTRY[task.name][1].clause
        for seed in range(3):
            for wide in (False, True):
                by_id = {p.instance: p for p in sample_layout(task, layout_rng(task, seed), wide=wide).objects}
                assert _holds(clause, by_id["black_bowl_1"], by_id, strict=True)
                assert _holds(clause, by_id["black_bowl_2"], by_id, strict=False)


def test_loading_the_text_encoder_after_a_first_render_does_not_crash() -> None:
    """Regression: triton imported after Mesa's EGL context segfaulted the process (both bring an LLVM)."""
    import subprocess
    import sys

    code = (
        "from replay.sim.env import TabletopEnv\n"
        "from replay.sim.tasks import tasks\n"
        "env = TabletopEnv(tasks('object')[0], 'none', 0)\n"
        "env.reset()['image']\n"
        "env.close()\n"
        "import triton\n"
        "print('alive')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and done.stdout.strip() == "alive", done.stderr[-500:]
