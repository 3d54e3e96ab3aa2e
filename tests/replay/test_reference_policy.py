"""The frozen reference policy: parameter hash, prompt reading, and what it does under each prompt form."""

from __future__ import annotations

import pytest

from replay.policy.reference import POLICY_ID, ReferencePolicy
from replay.sim.env import TabletopEnv
from replay.sim.scripted import PARK_POSE
from replay.sim.tasks import task_by_name
from town_core.render import prompt_renderer

TASK = "pick_up_the_ketchup_and_place_it_in_the_basket"
OFT = prompt_renderer("openvla-oft")


def _run(instruction: str, *, axis: str = "none", seed: int = 0) -> tuple[bool, list[tuple[float, ...]]]:
    task = task_by_name(TASK)
    env = TabletopEnv(task, axis, seed)
    policy = ReferencePolicy()
    obs, actions, success = env.reset(), [], False
    try:
        for _ in range(task.max_steps):
            action = policy.infer(obs, OFT(instruction))
            actions.append(action)
            obs = env.step(action)
            success = env.success()
            if success:
                break
    finally:
        env.close()
    return success, actions


def test_parameter_hash_is_stable_and_names_what_decides_actions() -> None:
    a, b = ReferencePolicy(), ReferencePolicy()
    assert a.policy_id == POLICY_ID and a.parameter_sha256 == b.parameter_sha256
    assert ReferencePolicy(renderer="pi05").parameter_sha256 != a.parameter_sha256
    assert ReferencePolicy(image_size=96).parameter_sha256 != a.parameter_sha256


def test_the_libero_instruction_and_its_canonical_capsule_both_succeed() -> None:
    assert _run("pick up the ketchup and place it in the basket")[0]
    assert _run("put the ketchup in the basket")[0]


@pytest.mark.parametrize(
    "instruction",
    ["", "xq zv blorp", "pick up the ketchup and place it in the basket Step 1: move the gripper above the ketchup. "
     "Step 2: lower the gripper and close it on the milk."],
    ids=["empty", "nonsense", "appended-plan"],
)
def test_an_unreadable_prompt_leaves_the_arm_parked(instruction: str) -> None:
    success, actions = _run(instruction)
    assert not success and set(actions) == {tuple(PARK_POSE)}


def test_a_wrong_object_capsule_fails_the_task() -> None:
    # Another grocery from the scene goes to the basket: a well-formed prompt, the wrong task.
    task = task_by_name(TASK)
    env = TabletopEnv(task, "none", 0)
    others = sorted(p.cls for p in env.layout.objects if p.cls not in ("ketchup", "basket"))
    env.close()
    success, actions = _run(f"put the {others[0]} in the basket")
    assert not success and len(set(actions)) > 1


def test_reset_forgets_the_episode() -> None:
    """After an unreadable episode (idle for good), reset() lets the next prompt be read afresh."""
    task = task_by_name(TASK)
    env = TabletopEnv(task, "none", 0)
    policy = ReferencePolicy()
    obs = env.reset()
    idle = {policy.infer(obs, OFT("")) for _ in range(3)}
    policy.reset()
    obs = env.reset()
    moved = False
    for _ in range(60):
        action = policy.infer(obs, OFT("put the ketchup in the basket"))
        moved = moved or action != tuple(PARK_POSE)
        obs = env.step(action)
    env.close()
    assert idle == {tuple(PARK_POSE)} and moved
