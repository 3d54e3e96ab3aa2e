"""Layout construction: valid by construction, a pure function of (task, axis, seed) across processes."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from replay.sim.axes import CELL_AXES
from replay.sim.env import TabletopEnv
from replay.sim.layouts import _TEMPLATE_STREAMS, _build, _template, _valid, sample_layout
from replay.sim.tasks import (
    _REGISTRY,
    JITTER_GAP,
    JITTER_XY,
    MIN_GAP,
    NOMINAL_REGION,
    WIDE_REGION,
    _name_seed,
    layout_rng,
)

NAMES = list(_REGISTRY)


@pytest.mark.parametrize("name", NAMES, ids=lambda n: n[:60])
def test_every_template_is_valid(name: str) -> None:
    scene = _REGISTRY[name][1]
    template = _template(name)
    assert [p.instance for p in template] == [e.inst for e in scene.entries]
    assert _valid(scene, list(template), NOMINAL_REGION, MIN_GAP)


def test_every_family_finds_its_template_within_a_few_streams() -> None:
    """A template is the first of its family's streams whose construction completes (see _template)."""
    for scene in {scene.family: scene for _, scene in _REGISTRY.values()}.values():
        first = next(k for k in range(_TEMPLATE_STREAMS)
                     if _build(scene, np.random.default_rng([_name_seed(scene.family), 3, k])) is not None)  # fmt: skip
        assert first < 5, scene.family


@pytest.mark.parametrize("name", NAMES, ids=lambda n: n[:60])
def test_layouts_keep_every_rule_without_rejection(name: str) -> None:
    task, scene = _REGISTRY[name]
    template = {p.instance: p for p in _template(name)}
    moved_enough = 0
    for seed in range(12):
        nominal = sample_layout(task, layout_rng(task, seed))
        assert [p.instance for p in nominal.objects] == list(template)
        assert _valid(scene, list(nominal.objects), WIDE_REGION, JITTER_GAP), seed
        for p in nominal.objects:  # jitter about the template; a stacked object rides on its support (which turns)
            t = template[p.instance]
            bound = JITTER_XY * math.sqrt(2) * (1.3 if p.on else 1.0) + (0.0003 if p.on else 1e-9)
            assert math.hypot(p.x - t.x, p.y - t.y) <= bound and abs(p.yaw - t.yaw) <= 0.05 + 1e-9
        wide = sample_layout(task, layout_rng(task, seed), wide=True)
        core = [p for p in wide.objects if p.instance in template]
        assert [p.instance for p in core] == list(template) and len(wide.objects) - len(core) <= 2
        assert _valid(scene, list(wide.objects), WIDE_REGION, MIN_GAP), seed
        moved = sum(math.hypot(p.x - template[p.instance].x, p.y - template[p.instance].y) > 0.02 for p in core)
        moved_enough += moved >= min(3, len(core))
    assert moved_enough >= 10, "a wide layout redraws the scene"


def test_layouts_are_a_pure_function_of_task_and_seed() -> None:
    task, _ = _REGISTRY[NAMES[0]]
    for wide in (False, True):
        a = sample_layout(task, layout_rng(task, 5), wide=wide)
        b = sample_layout(task, layout_rng(task, 5), wide=wide)
        assert a == b
    assert sample_layout(task, layout_rng(task, 5)) != sample_layout(task, layout_rng(task, 6))


_CELLS = [(name, axis, 1000 + 17 * k) for k, (name, axis) in
          enumerate((n, a) for n in NAMES[::5] for a in CELL_AXES)]  # fmt: skip

_CHILD = """
import json, sys
from replay.sim.env import TabletopEnv
from replay.sim.tasks import task_by_name
out = []
for name, axis, seed in json.loads(sys.argv[1]):
    env = TabletopEnv(task_by_name(name), axis, seed)
    env.reset()
    out.append([env.model_sha256, env.initial_state_sha256])
print(json.dumps(out))
"""


def _here() -> list[list[str]]:
    out = []
    for name, axis, seed in _CELLS:
        env = TabletopEnv(_REGISTRY[name][0], axis, seed)
        env.reset()
        out.append([env.model_sha256, env.initial_state_sha256])
    return out


def test_initial_states_are_identical_in_this_process_and_across_processes() -> None:
    here = _here()
    assert _here() == here
    assert len({h for _, h in here}) == len(here)
    children = [subprocess.run([sys.executable, "-c", _CHILD, json.dumps(_CELLS)], capture_output=True, text=True,
                               timeout=600, check=True) for _ in range(2)]  # fmt: skip
    for child in children:
        assert json.loads(child.stdout.strip().splitlines()[-1]) == here


def test_reset_again_replays_the_first_episode_bit_for_bit() -> None:
    """One environment per initial state, reset for each method: every episode as from a freshly built one."""
    task = _REGISTRY[NAMES[0]][0]
    actions = [tuple(float(v) for v in a) for a in
               np.random.default_rng(1).uniform([-0.3, -0.3, 0.02, -1, 0], [0.3, 0.3, 0.3, 1, 1], (60, 5))]  # fmt: skip

    def episode(env: TabletopEnv) -> list[str]:
        env.reset()
        hashes = [env.state_sha256()]
        for a in actions:
            env.step(a)
            hashes.append(env.state_sha256())
        return hashes

    reused = TabletopEnv(task, "layout", 4)
    first, second, third = episode(reused), episode(reused), episode(reused)
    fresh = episode(TabletopEnv(task, "layout", 4))
    assert first == second == third == fresh
    assert reused.initial_state_sha256 == fresh[0]
