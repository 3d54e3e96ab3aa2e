"""The four task families (LIBERO's wording) and their scene layouts.

Each task has a scene recipe: object instances in placement order, each placed freely or by a rule relative to
earlier ones (next to, between, on top of, at the table centre). The nominal layout of a task is a fixed template
(drawn once from the task's family name, so LIBERO-goal's five tasks share one scene) plus small per-seed jitter,
like LIBERO's init states; the wide layout (the layout axis) is drawn afresh from the seed in a wider region, with
random yaw and one or two extra distractors. Every layout is checked: no overlaps, inside the camera's view, and the
spatial location clause true for exactly one bowl.
"""

from __future__ import annotations

import difflib
import functools
import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from replay.sim.objects import CATALOGUE, GROCERIES
from replay.sim.scene import Layout, Placement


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
_TEMPLATE_TRIES = 5000
_TRIES = 2000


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
        rest = tuple(e for e in (plate, box, ram) if e not in first)
        entries = (*first, _bowl(rule), *rest, other) if first else (_bowl(rule), plate, box, ram, other)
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


# --- geometry of footprints -------------------------------------------------------------------------------------------


def _extent(p: Placement) -> tuple[float, float]:
    c = p.spec
    if c.round:
        return (c.radius, c.radius)
    ca, sa = abs(math.cos(p.yaw)), abs(math.sin(p.yaw))
    return (ca * c.half_x + sa * c.half_y, sa * c.half_x + ca * c.half_y)


def _to_local(p: Placement, x: float, y: float) -> tuple[float, float]:
    dx, dy = x - p.x, y - p.y
    c, s = math.cos(p.yaw), math.sin(p.yaw)
    return (c * dx + s * dy, -s * dx + c * dy)


def gap(a: Placement, b: Placement) -> float:
    """The clearance between two footprints (negative when they overlap); exact for discs and disc-box pairs."""
    ca, cb = a.spec, b.spec
    if ca.round and cb.round:
        return math.hypot(a.x - b.x, a.y - b.y) - ca.radius - cb.radius
    if ca.round or cb.round:
        disc, box = (a, b) if ca.round else (b, a)
        lx, ly = _to_local(box, disc.x, disc.y)
        hx, hy = box.spec.half_x, box.spec.half_y
        dx, dy = abs(lx) - hx, abs(ly) - hy
        inside = -min(-dx, -dy) if dx < 0 and dy < 0 else math.hypot(max(dx, 0.0), max(dy, 0.0))
        return inside - disc.spec.radius
    best = -math.inf
    for ref in (a, b):  # separating axes: the faces of both boxes
        for ang in (ref.yaw, ref.yaw + math.pi / 2):
            ux, uy = math.cos(ang), math.sin(ang)
            span = sum(abs(math.cos(ang - q.yaw)) * q.spec.half_x + abs(math.sin(ang - q.yaw)) * q.spec.half_y
                       for q in (a, b))  # fmt: skip
            best = max(best, abs((a.x - b.x) * ux + (a.y - b.y) * uy) - span)
    return best


def _segment(p: Placement, a: Placement, b: Placement) -> tuple[float, float]:
    """(fraction along a->b, perpendicular distance) of p's centre."""
    vx, vy = b.x - a.x, b.y - a.y
    n = math.hypot(vx, vy)
    s = ((p.x - a.x) * vx + (p.y - a.y) * vy) / (n * n)
    return (s, abs((p.x - a.x) * vy - (p.y - a.y) * vx) / n)


def _holds(rule: tuple[str, ...], p: Placement, by_id: dict[str, Placement], *, strict: bool) -> bool:
    """Whether p satisfies the location clause `rule` (strict) or clearly fails it (not strict)."""
    kind = rule[0]
    if kind == "on":
        return (p.on == rule[1]) if strict else p.on is None
    if kind == "center":
        d = math.hypot(p.x, p.y)
        return d < 0.03 if strict else d > 0.15
    if kind == "near":
        g = gap(p, by_id[rule[1]])
        return g < 0.05 if strict else g > 0.12
    s, perp = _segment(p, by_id[rule[1]], by_id[rule[2]])
    return (0.3 < s < 0.7 and perp < 0.03) if strict else (not -0.1 < s < 1.1 or perp > 0.12)


# --- sampling ---------------------------------------------------------------------------------------------------------


def _bisect(f: Callable[[float], float], lo: float, hi: float) -> float:
    for _ in range(30):
        mid = (lo + hi) / 2
        if f(mid) < 0:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def _propose(e: _Entry, by_id: dict[str, Placement], rng: np.random.Generator, region: tuple[float, ...],
             random_yaw: bool) -> Placement | None:  # fmt: skip
    yaw = float(rng.uniform(-math.pi, math.pi)) if random_yaw else 0.0
    if random_yaw and CATALOGUE[e.cls].radius > 0.08:
        # Big boxes turned by 45 degrees crowd the table out; they turn a little about either axis instead.
        yaw = float(rng.integers(0, 2)) * math.pi / 2 + float(rng.uniform(-0.3, 0.3))
    kind = e.rule[0]
    if kind == "on":
        ref = by_id[e.rule[1]]
        dx, dy = rng.uniform(-0.003, 0.003, 2)
        return Placement(e.inst, e.cls, ref.x + float(dx), ref.y + float(dy), yaw, on=ref.instance)
    if kind == "center":
        dx, dy = rng.uniform(-0.012, 0.012, 2)
        return Placement(e.inst, e.cls, float(dx), float(dy), yaw)
    if kind == "near":
        ref = by_id[e.rule[1]]
        ang, want = float(rng.uniform(-math.pi, math.pi)), float(rng.uniform(*NEAR_GAP))

        def at(t: float) -> Placement:
            return Placement(e.inst, e.cls, ref.x + t * math.cos(ang), ref.y + t * math.sin(ang), yaw)

        return at(_bisect(lambda t: gap(at(t), ref) - want, 0.0, 0.6))
    if kind == "between":
        a, b = by_id[e.rule[1]], by_id[e.rule[2]]

        def mid(s: float) -> Placement:
            return Placement(e.inst, e.cls, a.x + s * (b.x - a.x), a.y + s * (b.y - a.y), yaw)

        return mid(_bisect(lambda s: gap(mid(s), a) - gap(mid(s), b), 0.0, 1.0))
    ex, ey = _extent(Placement(e.inst, e.cls, 0.0, 0.0, yaw))
    x0, x1, y0, y1 = region
    if x1 - x0 < 2 * ex or y1 - y0 < 2 * ey:
        return None
    return Placement(e.inst, e.cls, float(rng.uniform(x0 + ex, x1 - ex)), float(rng.uniform(y0 + ey, y1 - ey)), yaw)


def _fits(p: Placement, placed: list[Placement], region: tuple[float, ...], min_gap: float) -> bool:
    ex, ey = _extent(p)
    x0, x1, y0, y1 = region
    if not (x0 + ex <= p.x <= x1 - ex and y0 + ey <= p.y <= y1 - ey):
        return False
    return all(q.instance == p.on or p.instance == q.on or gap(p, q) >= min_gap for q in placed)


def _valid(scene: _Scene, placed: list[Placement], region: tuple[float, ...], min_gap: float) -> bool:
    for i, p in enumerate(placed):
        if not _fits(p, placed[:i], region, min_gap):
            return False
    by_id = {p.instance: p for p in placed}
    if scene.clause and not (_holds(scene.clause, by_id["black_bowl_1"], by_id, strict=True)
                             and _holds(scene.clause, by_id["black_bowl_2"], by_id, strict=False)):  # fmt: skip
        return False
    if scene.clause[:1] == ("between",):
        a, b = by_id[scene.clause[1]], by_id[scene.clause[2]]
        if gap(by_id["black_bowl_1"], a) < min_gap or gap(by_id["black_bowl_1"], b) < min_gap:
            return False
    if scene.left_right is not None:
        left, right = (by_id[k] for k in scene.left_right)
        if left.x + 0.12 > right.x:
            return False
    return True


def _arrange(scene: _Scene, entries: tuple[_Entry, ...], rng: np.random.Generator, region: tuple[float, ...],
             random_yaw: bool, tries: int) -> tuple[Placement, ...] | None:  # fmt: skip
    for _ in range(tries):
        placed: list[Placement] = []
        for e in entries:
            by_id = {p.instance: p for p in placed}
            for _attempt in range(40):
                p = _propose(e, by_id, rng, region, random_yaw)
                if p is not None and _fits(p, placed, region, MIN_GAP):
                    placed.append(p)
                    break
            else:
                break
        if len(placed) == len(entries) and _valid(scene, placed, region, MIN_GAP):
            return tuple(placed)
    return None


@functools.cache
def _template(name: str) -> tuple[Placement, ...]:
    scene = _REGISTRY[name][1]
    rng = np.random.default_rng([_name_seed(scene.family), 3])
    out = _arrange(scene, scene.entries, rng, NOMINAL_REGION, False, _TEMPLATE_TRIES)
    if out is None:
        raise RuntimeError(f"no nominal layout for {scene.family!r}")
    return out


def _jitter(scene: _Scene, template: tuple[Placement, ...], rng: np.random.Generator) -> tuple[Placement, ...]:
    for _ in range(100):
        out: list[Placement] = []
        for p in template:
            dx, dy = rng.uniform(-JITTER_XY, JITTER_XY, 2)
            dyaw = float(rng.uniform(-JITTER_YAW, JITTER_YAW))
            if p.on is not None:
                parent = next(q for q in out if q.instance == p.on)
                base = next(q for q in template if q.instance == p.on)
                dx, dy = parent.x - base.x + dx * 0.3, parent.y - base.y + dy * 0.3
            out.append(replace(p, x=p.x + float(dx), y=p.y + float(dy), yaw=p.yaw + dyaw))
        if _valid(scene, out, WIDE_REGION, JITTER_GAP):
            return tuple(out)
    return template


def _distractors(scene: _Scene, rng: np.random.Generator) -> tuple[_Entry, ...]:
    present = {e.cls for e in scene.entries}
    pool = [c for c in (*GROCERIES, "white mug", "yellow and white mug") if c not in present]
    count = int(rng.integers(1, 3))
    return tuple(_Entry(CATALOGUE[pool[int(i)]].stem + "_1", pool[int(i)]) for i in rng.permutation(len(pool))[:count])


def sample_layout(task: SimTask, rng: np.random.Generator, *, wide: bool = False) -> Layout:
    """A valid initial layout of `task` drawn from `rng` (the gripper at its nominal start).

    Nominal: the task's fixed template with up to 1 cm / 0.05 rad of jitter. Wide: a fresh arrangement in a wider
    region with random yaw and one or two extra distractors. Both keep objects apart, in view, and the location clause
    true for exactly one bowl.
    """
    scene = _REGISTRY[task.name][1]
    if not wide:
        return Layout(_jitter(scene, _template(task.name), rng))
    extra = _distractors(scene, rng)
    for n in range(len(extra), -1, -1):  # a crowded scene gets fewer distractors rather than none at all
        out = _arrange(scene, scene.entries + extra[:n], rng, WIDE_REGION, True, _TRIES)
        if out is not None:
            return Layout(out)
    raise RuntimeError(f"no wide layout for {task.name!r}")
