"""The four task families (LIBERO's wording) and their scene recipes.

Each task has a scene recipe: object instances in placement order, each placed freely or by a rule relative to
earlier ones (next to, between, on top of, at the table centre). `replay.sim.layouts` turns a recipe and a seed
into a layout: the nominal layout of a task is a fixed template (drawn once from the task's family name, so
LIBERO-goal's five tasks share one scene) plus small per-seed jitter, like LIBERO's init states; the wide layout
(the layout axis) is drawn afresh from the seed in a wider region, with random yaw and one or two extra
distractors.
"""

from __future__ import annotations

import difflib
import zlib
from dataclasses import dataclass

import numpy as np

from replay.sim.objects import CATALOGUE, GROCERIES


@dataclass(frozen=True)
class SimTask:
    """One task: suite, unique name, instruction (LIBERO's wording), goal predicates and step budget.

    Goal predicates are ("On" | "In", object instance id, target instance id); all must hold for success.
    """

    suite: str
    name: str
    instruction: str
    goal: tuple[tuple[str, str, str], ...]
    max_steps: int


@dataclass(frozen=True)
class _Entry:
    inst: str
    cls: str
    rule: tuple[str, ...] = ("free",)  # ("free",) | ("center",) | ("near", ref) | ("between", a, b) | ("on", ref)


@dataclass(frozen=True)
class _Scene:
    family: str
    entries: tuple[_Entry, ...]
    clause: tuple[str, ...] = ()  # spatial tasks: black_bowl_1's rule, which black_bowl_2 must not satisfy
    left_right: tuple[str, str] | None = None  # (left, right) instances: left must have clearly smaller x


SUITES = ("spatial", "object", "goal", "long")
MAX_STEPS = {"spatial": 300, "object": 300, "goal": 300, "long": 600}
NOMINAL_REGION = (-0.24, 0.24, -0.20, 0.20)  # x0, x1, y0, y1 that every footprint must fit inside
WIDE_REGION = (-0.27, 0.27, -0.23, 0.23)
MIN_GAP = 0.03  # room for a finger between neighbours
JITTER_GAP = 0.02
NEAR_GAP = (0.03, 0.04)
JITTER_XY = 0.01
JITTER_YAW = 0.05


def _bowl(rule: tuple[str, ...]) -> _Entry:
    return _Entry("black_bowl_1", "black bowl", rule)


def _spatial() -> list[tuple[str, _Scene]]:
    plate, box, ram = _Entry("plate_1", "plate"), _Entry("cookie_box_1", "cookie box"), _Entry("ramekin_1", "ramekin")
    other = _Entry("black_bowl_2", "black bowl")
    clauses = [
        ("between the plate and the ramekin", ("between", "plate_1", "ramekin_1"), (plate, ram, box)),
        ("from table center", ("center",), ()),
        ("next to the cookie box", ("near", "cookie_box_1"), (box, plate, ram)),
        ("next to the plate", ("near", "plate_1"), (plate, box, ram)),
        ("next to the ramekin", ("near", "ramekin_1"), (ram, plate, box)),
        ("on the cookie box", ("on", "cookie_box_1"), (box, plate, ram)),
        ("on the ramekin", ("on", "ramekin_1"), (ram, plate, box)),
    ]
    out = []
    for clause, rule, first in clauses:
        # What the clause names, the bowl beside, between or on it, the other bowl clear of it, then the rest.
        named = tuple(e for e in first if e.inst in rule[1:])
        rest = tuple(e for e in (*first, plate, box, ram) if e not in named)
        entries = (*named, _bowl(rule), other, *dict.fromkeys(rest))
        text = f"pick up the black bowl {clause} and place it on the plate"
        out.append((text, _Scene(text, entries, clause=rule)))
    return out


def _name_seed(text: str) -> int:
    return zlib.crc32(text.encode())


def _groceries(text: str, named: tuple[str, ...], low: int, high: int) -> tuple[_Entry, ...]:
    # Which distractors a task's scene holds is fixed per task (as in LIBERO), not per seed.
    rng = np.random.default_rng([_name_seed(text), 1])
    pool = [g for g in GROCERIES if g not in named]
    count = int(rng.integers(low, high + 1))
    chosen = [pool[int(i)] for i in rng.permutation(len(pool))[:count]]
    return tuple(_Entry(CATALOGUE[c].stem + "_1", c) for c in (*named, *chosen))


def _registry() -> dict[str, tuple[SimTask, _Scene]]:
    specs: list[tuple[str, str, tuple[tuple[str, str, str], ...], _Scene]] = []
    for text, scene in _spatial():
        specs.append(("spatial", text, (("On", "black_bowl_1", "plate_1"),), scene))
    basket = _Entry("basket_1", "basket")
    for g in GROCERIES:
        text = f"pick up the {g} and place it in the basket"
        inst = CATALOGUE[g].stem + "_1"
        specs.append(
            ("object", text, (("In", inst, "basket_1"),), _Scene(text, (basket, *_groceries(text, (g,), 3, 5))))
        )
    goal_scene = _Scene("goal", tuple(_Entry(CATALOGUE[c].stem + "_1", c) for c in (
        "wooden cabinet", "stove", "plate", "black bowl", "cream cheese", "wine bottle")))  # fmt: skip
    for text, pred in (
        ("put the bowl on the plate", ("On", "black_bowl_1", "plate_1")),
        ("put the bowl on the stove", ("On", "black_bowl_1", "stove_1")),
        ("put the bowl on top of the cabinet", ("On", "black_bowl_1", "wooden_cabinet_1")),
        ("put the cream cheese in the bowl", ("In", "cream_cheese_1", "black_bowl_1")),
        ("put the wine bottle on top of the cabinet", ("On", "wine_bottle_1", "wooden_cabinet_1")),
    ):
        specs.append(("goal", text, (pred,), goal_scene))
    for a, b, a_words, b_words in (
        ("alphabet soup", "cream cheese", "alphabet soup", "cream cheese box"),
        ("alphabet soup", "tomato sauce", "alphabet soup", "tomato sauce"),
        ("cream cheese", "butter", "cream cheese box", "butter"),
    ):
        text = f"put both the {a_words} and the {b_words} in the basket"
        goal = (("In", CATALOGUE[a].stem + "_1", "basket_1"), ("In", CATALOGUE[b].stem + "_1", "basket_1"))
        specs.append(("long", text, goal, _Scene(text, (basket, *_groceries(text, (a, b), 2, 2)))))
    text = "put the white mug on the left plate and put the yellow and white mug on the right plate"
    mug_entries = (_Entry("plate_1", "plate"), _Entry("plate_2", "plate"), _Entry("white_mug_1", "white mug"),
                   _Entry("yellow_and_white_mug_1", "yellow and white mug"))  # fmt: skip
    mugs = _Scene(text, mug_entries, left_right=("plate_1", "plate_2"))
    specs.append(("long", text, (("On", "white_mug_1", "plate_1"), ("On", "yellow_and_white_mug_1", "plate_2")), mugs))
    return {text.replace(" ", "_"): (SimTask(suite, text.replace(" ", "_"), text, goal, MAX_STEPS[suite]), scene)
            for suite, text, goal, scene in specs}  # fmt: skip


_REGISTRY = _registry()


def tasks(suite: str) -> tuple[SimTask, ...]:
    """The tasks of `suite` in a fixed order; ValueError on an unknown suite."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; valid suites: {', '.join(SUITES)}")
    return tuple(t for t, _ in _REGISTRY.values() if t.suite == suite)


def task_by_name(name: str) -> SimTask:
    """The task called `name`; KeyError listing the nearest task names if there is none."""
    if name in _REGISTRY:
        return _REGISTRY[name][0]
    near = difflib.get_close_matches(name, list(_REGISTRY), n=3, cutoff=0.0)
    raise KeyError(f"unknown task {name!r}; nearest: {', '.join(near)}")


def layout_rng(task: SimTask, seed: int) -> np.random.Generator:
    """The layout random stream of (task, seed), independent of the perturbation axis."""
    return np.random.default_rng([seed & 0xFFFFFFFFFFFFFFFF, _name_seed(task.name), 2])
