"""Reuse across episodes: one renderer per worker gives what a fresh one gives; success checks; replay after eval."""

from __future__ import annotations

import math
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest

from replay.sim.axes import CELL_AXES
from replay.sim.env import REST_SPEED, REST_SPIN, TabletopEnv
from replay.sim.perception import detect
from replay.sim.render import FrameRenderer
from replay.sim.scripted import PickPlaceController, Target
from replay.sim.tasks import SUITES, task_by_name, tasks
from schema.io import read_trace
from town_cli.main import main


def _fresh(env: TabletopEnv, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What the environment rendered before FrameRenderer: a new mujoco.Renderer, RGB then depth."""
    r = mujoco.Renderer(env.model, env.image_size, env.image_size)
    try:
        data = env._scene_data(qpos)
        r.update_scene(data, "overhead")
        image = np.array(r.render(), dtype=np.uint8)
        r.enable_depth_rendering()
        r.update_scene(data, "overhead")
        return image, np.array(r.render(), dtype=np.float32)
    finally:
        r.close()


def test_one_renderer_across_every_kind_of_scene_renders_what_a_fresh_one_does() -> None:
    shared = FrameRenderer(128, 128)
    try:
        for k, (suite, axis) in enumerate((s, a) for s in SUITES for a in CELL_AXES):
            family = tasks(suite)
            env = TabletopEnv(family[k % len(family)], axis, 300 + k, renderer=shared)
            obs = env.reset()
            for _ in range(k % 3):
                obs = env.step((0.05 * (k % 5 - 2), 0.02, 0.12, 0.3, 0.5))
            qpos = env.data.qpos.copy()
            image, depth = obs["image"], obs["depth"]  # through the shared renderer, noise included
            fresh_image, fresh_depth = _fresh(env, qpos)
            clean_image, clean_depth = shared.render(env.model, env._scene_data(qpos), "overhead")
            assert np.array_equal(clean_image, fresh_image) and np.array_equal(clean_depth, fresh_depth), (suite, axis)
            if env.perturbation.noise_sigma == 0 and env.perturbation.depth_noise_sigma == 0:
                assert np.array_equal(image, fresh_image) and np.array_equal(depth, fresh_depth)
                assert detect(image, depth, env.camera) == detect(fresh_image, fresh_depth, env.camera)
            env.close()  # a shared renderer stays open
        assert shared.contexts_built == 1, "the tabletop's scenes share one rendering context"
    finally:
        shared.close()


def test_switching_models_sets_what_a_fresh_context_takes_from_the_model() -> None:
    shared = FrameRenderer(128, 128)
    envs = [TabletopEnv(tasks(s)[0], a, 7, renderer=shared) for s, a in (("object", "layout"), ("long", "none"))]
    try:
        for env in (*envs, envs[0]):
            _ = env.reset()["image"]
            assert shared._model is env.model
            gl = mujoco.GLContext(128, 128)
            gl.make_current()
            fresh = mujoco.MjrContext(env.model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
            try:
                for name in ("lineWidth", "shadowClip", "shadowScale", "fogStart", "fogEnd", "shadowSize", "offWidth",
                             "offHeight", "offSamples", "fontScale", "ntexture", "nskin", "rangePlane",
                             "rangeMesh", "rangeHField", "rangeBuiltin"):  # fmt: skip
                    assert getattr(shared._context, name) == getattr(fresh, name), name
                assert np.array_equal(shared._context.fogRGBA, fresh.fogRGBA)
            finally:
                fresh.free()
                gl.free()
        assert shared.contexts_built == 1
    finally:
        shared.close()
    with pytest.raises(RuntimeError, match="after close"):
        shared.render(envs[0].model, envs[0].data, "overhead")


def test_the_front_view_is_what_a_fresh_renderer_shows() -> None:
    env = TabletopEnv(tasks("long")[0], "light", 2)
    env.reset()
    env.step((0.1, 0.0, 0.2, 0.0, 0.0))
    image = env.render_front()
    r = mujoco.Renderer(env.model, 240, 320)
    r.update_scene(env._scene_data(env.data.qpos.copy()), "front")
    assert image.shape == (240, 320, 3) and np.array_equal(image, r.render())
    r.close()
    env.close()


def test_a_renderer_of_another_size_is_refused() -> None:
    with pytest.raises(ValueError, match="renderer is 96x96"):
        TabletopEnv(tasks("spatial")[0], "none", 0, renderer=FrameRenderer(96, 96))


def _reference_holds(env: TabletopEnv, relation: str, obj: str, target: str) -> bool:
    """The success predicate written out plainly (contacts by loop, every condition in turn)."""
    d, body = env.data, env.model.geom_bodyid
    contacts = set()
    for i in range(d.ncon):
        a, b = int(body[d.contact[i].geom1]), int(body[d.contact[i].geom2])
        contacts |= {(a, b), (b, a)}
    bid = env.model.body(obj).id
    vel = np.zeros(6)
    mujoco.mj_objectVelocity(env.model, d, mujoco.mjtObj.mjOBJ_BODY, bid, vel, 0)
    if np.linalg.norm(vel[3:]) > REST_SPEED or np.linalg.norm(vel[:3]) > REST_SPIN:
        return False
    if any((bid, env.model.body(f).id) in contacts for f in ("finger_l", "finger_r")):
        return False
    tc, oc = env._classes[target], env._classes[obj]
    tid = env.model.body(target).id
    rot, origin = d.xmat[tid].reshape(3, 3), d.xpos[tid]
    lx, ly, lz = rot.T @ (d.xpos[bid] + d.xmat[bid].reshape(3, 3)[:, 2] * (oc.height / 2) - origin)
    if relation == "On":
        bx, by, _ = rot.T @ (d.xpos[bid] - origin)
        inside = math.hypot(bx, by) <= tc.half_x if tc.round else (abs(bx) <= tc.half_x and abs(by) <= tc.half_y)
        return bool(inside and (bid, tid) in contacts and lz > tc.height * 0.5)
    ix, iy = tc.inner_half
    inside = math.hypot(lx, ly) <= ix if tc.round else (abs(lx) <= ix and abs(ly) <= iy)
    return bool(inside and tc.floor - 0.005 <= lz <= tc.height)


@pytest.mark.parametrize("name", ["put_the_bowl_on_the_plate", "pick_up_the_butter_and_place_it_in_the_basket"])
def test_success_agrees_with_the_plain_predicate_at_every_step(name: str) -> None:
    task = task_by_name(name)
    env = TabletopEnv(task, "none", 1)
    env.reset()
    gt, cls = env.ground_truth(), {p.instance: p.cls for p in env.layout.objects}
    rel, obj, target = task.goal[0]
    ctrl = PickPlaceController(Target(*gt[obj], cls[obj]), Target(*gt[target], cls[target], rel))
    obs, seen = env.observe(), []
    for _ in range(task.max_steps):
        obs = env.step(ctrl.action(obs["proprio"]))
        seen.append(env.success())
        assert seen[-1] == all(_reference_holds(env, *g) for g in task.goal)
        assert env.holds(rel, obj, target) == _reference_holds(env, rel, obj, target)
    assert any(seen) and not seen[0]


def test_replay_of_a_fresh_small_eval_is_identical(tmp_path: Path) -> None:
    out = tmp_path / "eval"
    argv = ["eval", "--out", str(out), "--suites", "spatial", "--axes", "none,layout", "--methods", "base",
            "--episodes-per-cell", "2"]  # fmt: skip
    assert main(argv) == 0
    episodes = read_trace(out / "eval-base-s0.mcap").episodes
    assert len(episodes) == 4 and len({e.initial_state_sha256 for e in episodes}) == 4
    assert main(["replay", str(out)]) == 0
