"""Scene layouts of the tasks of `replay.sim.tasks`: a recipe and a seed in, object placements out.

Every layout keeps its rules by construction, without rejection sampling (see "construction" below): no
overlaps, inside the camera's view, and the spatial location clause true for exactly one bowl.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from replay.sim.objects import CATALOGUE, GROCERIES, ObjectClass
from replay.sim.scene import Layout, Placement
from replay.sim.tasks import (
    _REGISTRY,
    JITTER_GAP,
    JITTER_XY,
    JITTER_YAW,
    MIN_GAP,
    NEAR_GAP,
    NOMINAL_REGION,
    WIDE_REGION,
    SimTask,
    _Entry,
    _name_seed,
    _Scene,
)

# --- geometry of footprints -------------------------------------------------------------------------------------------
#
# Coordinates may be floats or arrays with one value per candidate position (the construction below tests hundreds of
# candidates at once); yaws are always floats. Only IEEE-exact operations (+, -, *, /, sqrt, abs, max) touch arrays,
# and sines and cosines come from `math`, so a layout is the same bits on any machine numpy runs on.

Num = Any  # float | npt.NDArray[np.float64]
EPS = 1e-9  # every inequality of the construction holds by this much, so the float checks below agree with it


def _extent_of(c: ObjectClass, yaw: float) -> tuple[float, float]:
    if c.round:
        return (c.radius, c.radius)
    ca, sa = abs(math.cos(yaw)), abs(math.sin(yaw))
    return (ca * c.half_x + sa * c.half_y, sa * c.half_x + ca * c.half_y)


def _extent(p: Placement) -> tuple[float, float]:
    return _extent_of(p.spec, p.yaw)


def _gap(ca: ObjectClass, xa: Num, ya: Num, wa: float, cb: ObjectClass, xb: Num, yb: Num, wb: float) -> Num:
    """The clearance between footprint a (class, centre, yaw) and footprint b; negative when they overlap."""
    if ca.round and cb.round:
        dx, dy = xa - xb, ya - yb
        return np.sqrt(dx * dx + dy * dy) - ca.radius - cb.radius
    if cb.round:  # the disc first
        ca, xa, ya, wa, cb, xb, yb, wb = cb, xb, yb, wb, ca, xa, ya, wa
    if ca.round:  # the disc's centre in the box's frame
        c, s = math.cos(wb), math.sin(wb)
        dx, dy = xa - xb, ya - yb
        ex, ey = np.abs(c * dx + s * dy) - cb.half_x, np.abs(-s * dx + c * dy) - cb.half_y
        ox, oy = np.maximum(ex, 0.0), np.maximum(ey, 0.0)
        return np.where((ex < 0) & (ey < 0), np.maximum(ex, ey), np.sqrt(ox * ox + oy * oy)) - ca.radius
    best: Num = -math.inf
    for ang in (wa, wa + math.pi / 2, wb, wb + math.pi / 2):  # separating axes: the faces of both boxes
        ux, uy = math.cos(ang), math.sin(ang)
        span = sum(abs(math.cos(ang - w)) * k.half_x + abs(math.sin(ang - w)) * k.half_y
                   for k, w in ((ca, wa), (cb, wb)))  # fmt: skip
        best = np.maximum(best, np.abs((xa - xb) * ux + (ya - yb) * uy) - span)
    return best


def gap(a: Placement, b: Placement) -> float:
    """The clearance between two footprints (negative when they overlap); exact for discs and disc-box pairs."""
    return float(_gap(a.spec, a.x, a.y, a.yaw, b.spec, b.x, b.y, b.yaw))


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


def _fits(p: Placement, placed: list[Placement], region: tuple[float, ...], min_gap: float) -> bool:
    ex, ey = _extent(p)
    x0, x1, y0, y1 = region
    if not (x0 + ex <= p.x <= x1 - ex and y0 + ey <= p.y <= y1 - ey):
        return False
    return all(q.instance == p.on or p.instance == q.on or gap(p, q) >= min_gap for q in placed)


def _valid(scene: _Scene, placed: list[Placement], region: tuple[float, ...], min_gap: float) -> bool:
    """Whether a layout keeps every rule: inside `region`, `min_gap` apart, the clause true for exactly one bowl.

    The construction never calls this (it keeps these rules by construction); tests check its layouts with it.
    """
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


# --- construction -----------------------------------------------------------------------------------------------------
#
# No rejection loop. Each instance in turn is drawn uniformly from a stratified set of candidate poses (a grid over
# the region with one random point per cell, a ring of headings around the object it must be next to, a small window
# for jitter) restricted, in one vectorised test, to the candidates that keep the whole scene valid.
#
# - The template (nominal layout, once per task) is built from an empty table in placement order; each instance is
#   tested against those already placed and, looking ahead, against what will stand on it or between it and another.
# - A per-seed layout sweeps over the template: every instance in turn moves to a candidate that keeps the whole
#   scene valid while the others stay where they are (an instance that another must stay next to, on or between takes
#   that one along). The scene before each move is valid, so staying put is always possible: a sweep cannot get
#   stuck. Nominal layouts make one sweep with candidates in a jitter window; wide ones make WIDE_PASSES sweeps with
#   candidates anywhere in the wide region and random yaw.
# - A wide layout's distractors are placed last, each where it fits; one that fits nowhere is left out.


@dataclass(frozen=True)
class _Pose:
    x: Num
    y: Num
    yaw: float


_Poses = dict[str, _Pose]
_Term = tuple[tuple[str, ...], Callable[[_Poses], Num]]

GRID = 0.01  # m: cell of the candidate grid over the region (one random point per cell)
TEMPLATE_GRID = 0.002  # finer for the template, built once per task: a crowded scene leaves small pockets
_TEMPLATE_STREAMS = 50
WIDE_PASSES = 2
RING = 72  # candidate headings around the object a "next to" instance must stand beside
CENTER_XY = 0.012  # "table center": within this of the centre, per axis
STACK_XY = 0.003  # a stacked instance's offset from the centre of what it stands on, per axis
STACK_JITTER = 0.3  # a stacked instance jitters this fraction of JITTER_XY about its support


def _window(rng: np.random.Generator, cx: Num, cy: Num, half: float, cells: int) -> tuple[Num, Num]:
    """One random point in each cell of a cells x cells grid over the square of half-side `half` about (cx, cy)."""
    u = rng.random((2, cells, cells))
    k = np.arange(cells)
    side = 2 * half / cells
    dx = -half + (k[None, :] + u[0]) * side
    dy = -half + (k[:, None] + u[1]) * side
    return cx + dx.ravel(), cy + dy.ravel()


def _grid(rng: np.random.Generator, c: ObjectClass, yaw: float, region: tuple[float, ...],
          step: float = GRID) -> tuple[Num, Num]:  # fmt: skip
    """One random point per `step` cell of the centres at which footprint (c, yaw) lies inside `region`."""
    ex, ey = _extent_of(c, yaw)
    x0, x1, y0, y1 = region[0] + ex, region[1] - ex, region[2] + ey, region[3] - ey
    if x1 < x0 or y1 < y0:
        return np.empty(0), np.empty(0)
    nx, ny = max(1, math.ceil((x1 - x0) / step)), max(1, math.ceil((y1 - y0) / step))
    u = rng.random((2, ny, nx))
    xs = x0 + (np.arange(nx)[None, :] + u[0]) * ((x1 - x0) / nx)
    ys = y0 + (np.arange(ny)[:, None] + u[1]) * ((y1 - y0) / ny)
    return xs.ravel(), ys.ravel()


def _bisect(f: Callable[[Num], Num], lo: float, hi: float, shape: tuple[int, ...]) -> Num:
    """Per element, the root of increasing f in [lo, hi] (30 halvings)."""
    a, b = np.full(shape, lo), np.full(shape, hi)
    for _ in range(30):
        mid = (a + b) / 2
        neg = f(mid) < 0
        a, b = np.where(neg, mid, a), np.where(neg, b, mid)
    return (a + b) / 2


def _between(c: ObjectClass, yaw: float, a: tuple[ObjectClass, _Pose], b: tuple[ObjectClass, _Pose]) -> _Pose:
    """The point on the segment a -> b equally far (footprint to footprint) from a and from b."""
    (ca, pa), (cb, pb) = a, b

    def f(s: Num) -> Num:
        x, y = pa.x + s * (pb.x - pa.x), pa.y + s * (pb.y - pa.y)
        return _gap(c, x, y, yaw, ca, pa.x, pa.y, pa.yaw) - _gap(c, x, y, yaw, cb, pb.x, pb.y, pb.yaw)

    s = _bisect(f, 0.0, 1.0, np.broadcast(pa.x, pb.x).shape)
    return _Pose(pa.x + s * (pb.x - pa.x), pa.y + s * (pb.y - pa.y), yaw)


def _ring(rng: np.random.Generator, c: ObjectClass, yaw: float, ref: tuple[ObjectClass, _Pose]) -> tuple[Num, Num]:
    """RING candidates around ref, one per heading sector, each at a clearance drawn from NEAR_GAP."""
    cr, pr = ref
    heading = -math.pi + (np.arange(RING) + rng.random(RING)) * (2 * math.pi / RING)
    want = rng.uniform(*NEAR_GAP, RING)
    ux, uy = np.array([math.cos(h) for h in heading]), np.array([math.sin(h) for h in heading])
    t = _bisect(lambda t: _gap(c, pr.x + t * ux, pr.y + t * uy, yaw, cr, pr.x, pr.y, pr.yaw) - want, 0.0, 0.6, (RING,))
    return pr.x + t * ux, pr.y + t * uy


def _terms(scene: _Scene) -> list[_Term]:
    """The scene's rules beyond fit and clearance, as (instances involved, test); mirrors `_holds` and `_valid`."""
    out: list[_Term] = []
    b1, b2 = "black_bowl_1", "black_bowl_2"
    kind = scene.clause[:1]
    if kind == ("center",):
        out.append(((b1,), lambda p: p[b1].x * p[b1].x + p[b1].y * p[b1].y < (0.03 - EPS) ** 2))
        out.append(((b2,), lambda p: p[b2].x * p[b2].x + p[b2].y * p[b2].y > (0.15 + EPS) ** 2))
    elif kind == ("near",):
        ref = scene.clause[1]
        cls = {e.inst: CATALOGUE[e.cls] for e in scene.entries}

        def clearance(p: _Poses, k: str) -> Num:
            return _gap(cls[k], p[k].x, p[k].y, p[k].yaw, cls[ref], p[ref].x, p[ref].y, p[ref].yaw)

        out.append(((b1, ref), lambda p: clearance(p, b1) < 0.05 - EPS))
        out.append(((b2, ref), lambda p: clearance(p, b2) > 0.12 + EPS))
    elif kind == ("between",):
        a, b = scene.clause[1], scene.clause[2]

        def segment(p: _Poses, k: str) -> tuple[Num, Num]:
            vx, vy = p[b].x - p[a].x, p[b].y - p[a].y
            n2 = vx * vx + vy * vy
            rx, ry = p[k].x - p[a].x, p[k].y - p[a].y
            return (rx * vx + ry * vy) / n2, np.abs(rx * vy - ry * vx) / np.sqrt(n2)

        def inside(p: _Poses) -> Num:
            s, perp = segment(p, b1)
            return (s > 0.3 + EPS) & (s < 0.7 - EPS) & (perp < 0.03 - EPS)

        def outside(p: _Poses) -> Num:
            s, perp = segment(p, b2)
            return (s < -0.1 - EPS) | (s > 1.1 + EPS) | (perp > 0.12 + EPS)

        out.append(((b1, a, b), inside))
        out.append(((b2, a, b), outside))
    if scene.left_right is not None:
        left, right = scene.left_right
        out.append(((left, right), lambda p: p[left].x + 0.12 + EPS <= p[right].x))
    return out


class _Builder:
    """The poses of one layout under construction, and the vectorised test of candidate poses."""

    def __init__(self, scene: _Scene, entries: tuple[_Entry, ...], region: tuple[float, ...], min_gap: float,
                 poses: _Poses) -> None:  # fmt: skip
        self.cls = {e.inst: CATALOGUE[e.cls] for e in entries}
        self.stacked = {frozenset((e.inst, e.rule[1])) for e in entries if e.rule[0] == "on"}
        self.region, self.min_gap, self.terms = region, min_gap, _terms(scene)
        self.poses = dict(poses)

    def ok(self, trial: _Poses) -> Num:
        """Which candidates keep every rule that involves an instance of `trial` (the others stay as they are)."""
        poses = {**self.poses, **trial}
        good: Num = True
        x0, x1, y0, y1 = self.region
        for k, p in trial.items():
            ex, ey = _extent_of(self.cls[k], p.yaw)
            good = good & (p.x >= x0 + ex + EPS) & (p.x <= x1 - ex - EPS) & (p.y >= y0 + ey + EPS) & (
                p.y <= y1 - ey - EPS)  # fmt: skip
        names = list(poses)
        for i, u in enumerate(names):
            for v in names[i + 1 :]:
                if (u in trial or v in trial) and frozenset((u, v)) not in self.stacked:
                    pu, pv = poses[u], poses[v]
                    clear = _gap(self.cls[u], pu.x, pu.y, pu.yaw, self.cls[v], pv.x, pv.y, pv.yaw)
                    good = good & (clear >= self.min_gap + EPS)
        for names_, test in self.terms:
            if all(k in poses for k in names_) and any(k in trial for k in names_):
                good = good & test(poses)
        return good

    def choose(self, rng: np.random.Generator, trial: _Poses, n: int) -> bool:
        """Move to one of the n candidates of `trial`, drawn uniformly among those `ok` keeps; False if none is."""
        if n == 0:
            return False
        idx = np.flatnonzero(np.broadcast_to(self.ok(trial), (n,)))
        if idx.size == 0:
            return False
        k = int(idx[int(rng.integers(idx.size))])
        for name, p in trial.items():
            self.poses[name] = _Pose(_pick(p.x, k), _pick(p.y, k), p.yaw)
        return True


def _pick(v: Num, k: int) -> float:
    return float(v[k]) if np.ndim(v) else float(v)


def _yaw(e: _Entry, rng: np.random.Generator) -> float:
    if CATALOGUE[e.cls].radius > 0.08:
        # Big boxes turned by 45 degrees crowd the table out; they turn a little about either axis instead.
        return float(rng.integers(0, 2)) * math.pi / 2 + float(rng.uniform(-0.3, 0.3))
    return float(rng.uniform(-math.pi, math.pi))


def _riders(entries: tuple[_Entry, ...], inst: str) -> list[_Entry]:
    """The instances whose rule names `inst` (next to it, on it, between it and another)."""
    return [e for e in entries if e.rule[0] in ("near", "on", "between") and inst in e.rule[1:]]


def _follow(e: _Entry, b: _Builder, moved: _Poses) -> _Pose:
    """Where rider e goes when its anchor moves as in `moved`: along with it (next to, on), or re-solved (between)."""
    poses = {**b.poses, **moved}
    if e.rule[0] == "between":
        a, z = e.rule[1], e.rule[2]
        return _between(b.cls[e.inst], b.poses[e.inst].yaw, (b.cls[a], poses[a]), (b.cls[z], poses[z]))
    ref, old, now = poses[e.rule[1]], b.poses[e.rule[1]], b.poses[e.inst]
    turn = ref.yaw - old.yaw
    c, s = math.cos(turn), math.sin(turn)
    ox, oy = now.x - old.x, now.y - old.y
    return _Pose(ref.x + c * ox - s * oy, ref.y + s * ox + c * oy, now.yaw + turn)


def _candidates(e: _Entry, b: _Builder, rng: np.random.Generator, yaw: float, step: float = GRID) -> tuple[Num, Num]:
    """Fresh candidate centres of e at `yaw` by its rule (the ring, the table centre, its support, a region grid)."""
    kind, c = e.rule[0], b.cls[e.inst]
    if kind == "near":
        return _ring(rng, c, yaw, (b.cls[e.rule[1]], b.poses[e.rule[1]]))
    if kind == "center":
        return _window(rng, 0.0, 0.0, CENTER_XY, 6)
    if kind == "on":
        ref = b.poses[e.rule[1]]
        return _window(rng, ref.x, ref.y, STACK_XY, 3)
    if kind == "between":
        a, z = e.rule[1], e.rule[2]
        p = _between(c, yaw, (b.cls[a], b.poses[a]), (b.cls[z], b.poses[z]))
        return np.atleast_1d(p.x), np.atleast_1d(p.y)
    return _grid(rng, c, yaw, b.region, step)


def _build(scene: _Scene, rng: np.random.Generator) -> tuple[Placement, ...] | None:
    """The template: placement order from an empty table, nominal region, yaw 0; None at a dead end."""
    entries = scene.entries
    b = _Builder(scene, entries, NOMINAL_REGION, MIN_GAP, {})
    for e in entries:
        xs, ys = _candidates(e, b, rng, 0.0, TEMPLATE_GRID)
        trial = {e.inst: _Pose(xs, ys, 0.0)}
        for r in _riders(entries, e.inst):  # look ahead: what will stand on it, or between it and another
            if r.rule[0] == "on":
                trial[r.inst] = _Pose(xs, ys, 0.0)
            elif r.rule[0] == "between" and all(k in b.poses or k == e.inst for k in r.rule[1:]):
                a, z = r.rule[1], r.rule[2]
                pa = trial[a] if a == e.inst else b.poses[a]
                pz = trial[z] if z == e.inst else b.poses[z]
                trial[r.inst] = _between(b.cls[r.inst], 0.0, (b.cls[a], pa), (b.cls[z], pz))
        if not b.choose(rng, trial, len(xs)):
            return None
        for r in _riders(entries, e.inst):  # provisional; placed (and tested again) in their turn
            b.poses.pop(r.inst, None)
    return _placements(entries, b.poses)


def _placements(entries: tuple[_Entry, ...], poses: _Poses) -> tuple[Placement, ...]:
    return tuple(Placement(e.inst, e.cls, float(poses[e.inst].x), float(poses[e.inst].y), float(poses[e.inst].yaw),
                           on=e.rule[1] if e.rule[0] == "on" else None) for e in entries)  # fmt: skip


def _sweep(scene: _Scene, template: tuple[Placement, ...], rng: np.random.Generator, *, wide: bool) -> _Builder:
    """Passes over the template's instances in placement order, each moved to a valid candidate (see above).

    Nominal: one pass of jitter about the template (each instance within JITTER_XY per axis of its template pose, a
    stacked one within STACK_JITTER of that about its support). Wide: WIDE_PASSES passes, so that the instances moved
    first are not held near the template by those still standing there.
    """
    entries = scene.entries
    start = {p.instance: _Pose(p.x, p.y, p.yaw) for p in template}
    region, min_gap = (WIDE_REGION, MIN_GAP) if wide else (WIDE_REGION, JITTER_GAP)
    b = _Builder(scene, entries, region, min_gap, start)
    for _ in range(WIDE_PASSES if wide else 1):
        for e in entries:
            if wide:
                yaw = _yaw(e, rng)
                xs, ys = _candidates(e, b, rng, yaw)
            else:
                yaw = start[e.inst].yaw + float(rng.uniform(-JITTER_YAW, JITTER_YAW))
                # A stacked instance rides on its support (as jittered already); the others jitter about the template.
                base = b.poses[e.inst] if e.rule[0] == "on" else start[e.inst]
                half, cells = (JITTER_XY * STACK_JITTER, 3) if e.rule[0] == "on" else (JITTER_XY, 5)
                xs, ys = _window(rng, base.x, base.y, half, cells)
            trial = {e.inst: _Pose(xs, ys, yaw)}
            for r in _riders(entries, e.inst):
                # What stands on it goes along; so, in a wide sweep, does what is next to it or between it and another
                # (in a jitter sweep that one stays, and the move must keep its relation).
                if wide or r.rule[0] == "on":
                    trial[r.inst] = _follow(r, b, trial)
            b.choose(rng, trial, len(xs))  # else it stays where it is, which is valid
    return b


@functools.cache
def _template(name: str) -> tuple[Placement, ...]:
    """The task's nominal layout: the first of its family's streams whose construction completes.

    Built once per task and process; a fixed choice (today every family needs at most 5 streams, a few ms each).
    Uniform choices can box a crowded scene in (a cabinet in the middle leaves no room for the stove); per-seed layouts
    never start from an empty table, so they never need another stream.
    """
    scene = _REGISTRY[name][1]
    for stream in range(_TEMPLATE_STREAMS):
        out = _build(scene, np.random.default_rng([_name_seed(scene.family), 3, stream]))
        if out is not None:
            return out
    raise RuntimeError(f"no nominal layout for {scene.family!r}")


def _distractors(scene: _Scene, rng: np.random.Generator) -> tuple[_Entry, ...]:
    present = {e.cls for e in scene.entries}
    pool = [c for c in (*GROCERIES, "white mug", "yellow and white mug") if c not in present]
    count = int(rng.integers(1, 3))
    return tuple(_Entry(CATALOGUE[pool[int(i)]].stem + "_1", pool[int(i)]) for i in rng.permutation(len(pool))[:count])


def sample_layout(task: SimTask, rng: np.random.Generator, *, wide: bool = False) -> Layout:
    """A valid initial layout of `task` drawn from `rng` (the gripper at its nominal start), without rejection.

    Nominal: the task's fixed template with up to 1 cm / 0.05 rad of jitter per instance. Wide: every instance
    redrawn in a wider region with random yaw, plus one or two distractors where they fit. Both keep objects apart,
    in view, and the location clause true for exactly one bowl.
    """
    scene = _REGISTRY[task.name][1]
    template = _template(task.name)
    extra = _distractors(scene, rng) if wide else ()
    b = _sweep(scene, template, rng, wide=wide)
    placed = _placements(scene.entries, b.poses)
    for e in extra:
        c, yaw = CATALOGUE[e.cls], _yaw(e, rng)
        b.cls[e.inst] = c
        xs, ys = _grid(rng, c, yaw, b.region)
        if b.choose(rng, {e.inst: _Pose(xs, ys, yaw)}, len(xs)):
            placed += (Placement(e.inst, e.cls, b.poses[e.inst].x, b.poses[e.inst].y, yaw),)
    return Layout(placed)
