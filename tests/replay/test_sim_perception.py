"""Colour-threshold perception: accuracy against ground truth, blob splitting, and a perception-driven episode."""

from __future__ import annotations

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from replay.sim.env import TabletopEnv
from replay.sim.perception import NOMINAL_PALETTE, Detection, components, detect
from replay.sim.scripted import PickPlaceController, Target
from replay.sim.tasks import SUITES, SimTask, task_by_name, tasks

ALL_TASKS = [t for s in SUITES for t in tasks(s)]


def _nearest(dets: list[Detection], cls: str, x: float, y: float) -> tuple[float, Detection | None]:
    best = min(((math.hypot(d.x - x, d.y - y), d) for d in dets if d.cls == cls), default=(math.inf, None),
               key=lambda c: c[0])  # fmt: skip
    return best


@pytest.mark.parametrize("task", ALL_TASKS, ids=lambda t: t.name[:60])
def test_every_visible_object_is_detected_within_a_centimetre(task: SimTask) -> None:
    env = TabletopEnv(task, "none", 4)
    obs = env.reset()
    dets = detect(obs["image"], obs["depth"], env.camera, NOMINAL_PALETTE)
    supports = {p.on for p in env.layout.objects if p.on is not None}  # hidden under what stands on them
    for p in env.layout.objects:
        if p.instance in supports:
            continue
        x, y, z_top = env.ground_truth()[p.instance]
        err, det = _nearest(dets, p.cls, x, y)
        assert det is not None, f"{p.instance} not detected"
        assert err < (0.02 if p.cls == "basket" else 0.01), f"{p.instance}: {err * 1000:.1f} mm off"
        assert abs(det.z_top - z_top) < 0.01
    if task.suite == "spatial":
        assert sum(d.cls == "black bowl" for d in dets) == 2, "the two black bowls are two detections"
    env.close()


def test_components_split_equal_labels_and_keep_classes_apart() -> None:
    labels = -np.ones((6, 8), dtype=np.int64)
    labels[0:2, 0:2] = 0
    labels[4:6, 0:3] = 0
    labels[0:3, 5:8] = 1
    labels[2, 4] = 0  # touches class 1 but is not part of it
    comp = components(labels)
    assert len(np.unique(comp[comp >= 0])) == 4
    assert comp[0, 0] == comp[1, 1] != comp[5, 2]
    assert (comp[labels < 0] == -1).all()


def test_perturbed_camera_shows_up_as_detection_error() -> None:
    task = task_by_name("put_the_bowl_on_the_plate")
    errors = []
    for axis in ("none", "camera"):
        env = TabletopEnv(task, axis, 9)
        obs = env.reset()
        dets = detect(obs["image"], obs["depth"], env.camera)
        x, y, _ = env.ground_truth()["plate_1"]
        errors.append(_nearest(dets, "plate", x, y)[0])
    assert errors[1] > errors[0] + 0.003


def _target(dets: list[Detection], cls: str, relation: str = "On") -> Target:
    d = max((d for d in dets if d.cls == cls), key=lambda d: d.pixels)
    return Target(d.x, d.y, d.z_top, cls, relation, yaw=d.yaw)


@pytest.mark.parametrize(
    ("name", "obj", "target", "rel"),
    [
        ("put_the_bowl_on_the_plate", "black bowl", "plate", "On"),
        ("pick_up_the_butter_and_place_it_in_the_basket", "butter", "basket", "In"),
        ("put_the_wine_bottle_on_top_of_the_cabinet", "wine bottle", "wooden cabinet", "On"),
    ],  # fmt: skip
)
def test_perception_driven_pick_and_place_succeeds(name: str, obj: str, target: str, rel: str) -> None:
    task = task_by_name(name)
    for seed in (0, 1):
        env = TabletopEnv(task, "layout", seed)
        obs = env.reset()
        dets = detect(obs["image"], obs["depth"], env.camera)
        ctrl = PickPlaceController(_target(dets, obj), _target(dets, target, rel))
        for _ in range(task.max_steps):
            obs = env.step(ctrl.action(obs["proprio"]))
            if env.success():
                break
        assert env.success(), f"{name} seed {seed}"
