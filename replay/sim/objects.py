"""The object catalogue: LIBERO-named classes standing in for LIBERO's assets.

Every body's frame sits at the centre of its footprint on its bottom face, so a body's z is the height of the surface
it stands on and ``z + height`` is its top. Dimensions are fixed parameters a policy may know; colours are chosen to be
far apart from each other and from the table so that colour thresholds can label them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import MappingProxyType
from typing import Literal

Kind = Literal["item", "receptacle", "container"]
Shape = Literal["cylinder", "box", "bowl", "basket", "plate", "stove", "mug"]

# Concave shapes: walls this thick do not let small items tunnel through at a 2 ms step, and walls lifted this far
# off the table never touch it, so the bowl rests on its disc alone and does not rock.
WALL = 0.005
WALL_LIFT = 0.001
BOWL_SEGMENTS = 16


@dataclass(frozen=True)
class ObjectClass:
    """One object class: name as LIBERO says it, geometry, nominal colour and fixed dimensions (metres, kg)."""

    name: str
    kind: Kind
    shape: Shape
    rgba: tuple[float, float, float, float]
    half_x: float  # footprint half extent along the body's x (the radius for round shapes)
    half_y: float  # footprint half extent along the body's y
    height: float
    mass: float
    graspable: bool = True
    floor: float = 0.0  # containers: height of the inner floor above the body's bottom

    @property
    def stem(self) -> str:
        """The instance-id stem: the name with underscores ("black bowl" -> "black_bowl")."""
        return self.name.replace(" ", "_")

    @property
    def round(self) -> bool:
        """Whether the footprint is a disc of radius `half_x`."""
        return self.shape in ("cylinder", "bowl", "plate", "mug")

    @property
    def radius(self) -> float:
        """The footprint's circumscribed radius (a mug's includes its handle)."""
        if self.shape == "mug":
            return self.half_x + 0.02
        return self.half_x if self.round else math.hypot(self.half_x, self.half_y)

    @property
    def grip_width(self) -> float:
        """The object's width between the fingers when grasped at yaw 0 (fingers close along world y)."""
        return 2.0 * self.half_y

    @property
    def grasp_depth(self) -> float:
        """How far below the object's top the fingertips go to grasp it."""
        if self.shape == "bowl":
            return 0.03
        return min(0.6 * self.height, 0.05)

    @property
    def inner_half(self) -> tuple[float, float]:
        """Containers: the half extents of the free space inside the walls."""
        return (self.half_x - WALL, self.half_y - WALL)


def _c(name: str, kind: Kind, shape: Shape, rgb: tuple[float, float, float], hx: float, hy: float, h: float,
       mass: float, *, graspable: bool = True, floor: float = 0.0) -> ObjectClass:  # fmt: skip
    return ObjectClass(name, kind, shape, (*rgb, 1.0), hx, hy, h, mass, graspable, floor)


_CLASSES = (
    _c("black bowl", "container", "bowl", (0.02, 0.02, 0.02), 0.065, 0.065, 0.05, 0.15, floor=0.006),
    _c("plate", "receptacle", "plate", (0.55, 0.75, 1.0), 0.09, 0.09, 0.012, 0.3, graspable=False),
    _c("ramekin", "receptacle", "cylinder", (0.55, 0.15, 0.75), 0.04, 0.04, 0.035, 0.3, graspable=False),
    _c("cookie box", "receptacle", "box", (0.95, 0.2, 0.65), 0.07, 0.05, 0.045, 0.4, graspable=False),
    _c("basket", "container", "basket", (0.7, 0.55, 0.2), 0.12, 0.095, 0.07, 0.6, graspable=False, floor=0.008),
    _c("alphabet soup", "item", "cylinder", (0.1, 0.25, 0.95), 0.03, 0.03, 0.075, 0.2),
    _c("cream cheese", "item", "box", (0.1, 0.85, 0.85), 0.035, 0.025, 0.03, 0.1),
    _c("tomato sauce", "item", "cylinder", (0.9, 0.1, 0.1), 0.032, 0.032, 0.065, 0.2),
    _c("butter", "item", "box", (1.0, 0.95, 0.2), 0.04, 0.022, 0.028, 0.1),
    _c("ketchup", "item", "cylinder", (1.0, 0.6, 0.7), 0.025, 0.025, 0.11, 0.15),
    _c("milk", "item", "box", (0.75, 1.0, 0.75), 0.03, 0.03, 0.1, 0.2),
    _c("orange juice", "item", "box", (1.0, 0.55, 0.05), 0.03, 0.03, 0.1, 0.2),
    _c("chocolate pudding", "item", "box", (0.45, 0.22, 0.08), 0.03, 0.03, 0.035, 0.1),
    _c("bbq sauce", "item", "cylinder", (0.6, 0.75, 0.0), 0.027, 0.027, 0.1, 0.15),
    _c("salad dressing", "item", "cylinder", (0.15, 0.7, 0.2), 0.025, 0.025, 0.12, 0.15),
    _c("wine bottle", "item", "cylinder", (0.45, 0.0, 0.3), 0.03, 0.03, 0.16, 0.3),
    _c("stove", "receptacle", "stove", (0.15, 0.15, 0.4), 0.08, 0.08, 0.033, 2.0, graspable=False),
    _c("wooden cabinet", "receptacle", "box", (0.85, 0.7, 0.5), 0.09, 0.07, 0.1, 2.0, graspable=False),
    _c("white mug", "item", "mug", (0.97, 0.97, 0.97), 0.035, 0.035, 0.08, 0.15),
    _c("yellow and white mug", "item", "mug", (1.0, 0.95, 0.6), 0.035, 0.035, 0.08, 0.15),
)

CATALOGUE: MappingProxyType[str, ObjectClass] = MappingProxyType({c.name: c for c in _CLASSES})
CLASS_NAMES: tuple[str, ...] = tuple(c.name for c in _CLASSES)
GROCERIES: tuple[str, ...] = (
    "alphabet soup", "cream cheese", "tomato sauce", "butter", "ketchup", "milk", "orange juice",
    "chocolate pudding", "bbq sauce", "salad dressing",
)  # fmt: skip


def fnum(v: float) -> str:
    # Fixed formatting keeps the MJCF text, and so its hash, a pure function of the numbers.
    s = f"{v:.6f}".rstrip("0").rstrip(".")
    return "0" if s in ("", "-0") else s


def fvec(*vs: float) -> str:
    return " ".join(fnum(v) for v in vs)


_Geom = tuple[str, tuple[float, ...], tuple[float, ...], float, float]


def _geoms(c: ObjectClass) -> list[_Geom]:
    """(type, size, pos, yaw about z, volume) of each geom in the body frame."""
    hx, hy, h = c.half_x, c.half_y, c.height
    if c.shape in ("cylinder", "plate"):
        return [("cylinder", (hx, h / 2), (0, 0, h / 2), 0.0, math.pi * hx * hx * h)]
    if c.shape == "box":
        return [("box", (hx, hy, h / 2), (0, 0, h / 2), 0.0, 8 * hx * hy * h / 2)]
    if c.shape == "mug":
        handle = (0.01, 0.004, 0.022)
        return [("cylinder", (hx, h / 2), (0, 0, h / 2), 0.0, math.pi * hx * hx * h),
                ("box", handle, (hx + 0.008, 0, h / 2), 0.0, 8 * handle[0] * handle[1] * handle[2])]  # fmt: skip
    if c.shape == "stove":
        base = h - 0.008
        return [("box", (hx, hy, base / 2), (0, 0, base / 2), 0.0, 4 * hx * hy * base),
                ("cylinder", (0.045, 0.004), (0, 0, base + 0.004), 0.0, math.pi * 0.045**2 * 0.008)]  # fmt: skip
    if c.shape == "bowl":
        disc = c.floor
        out: list[_Geom] = [
            ("cylinder", (hx - WALL, disc / 2), (0, 0, disc / 2), 0.0, math.pi * (hx - WALL) ** 2 * disc)
        ]
        ring = hx - WALL / 2
        half_len = math.pi * ring / BOWL_SEGMENTS * 1.08  # a little overlap closes the gaps between segments
        wall_h = h - WALL_LIFT
        for k in range(BOWL_SEGMENTS):
            a = 2 * math.pi * k / BOWL_SEGMENTS
            pos = (ring * math.cos(a), ring * math.sin(a), WALL_LIFT + wall_h / 2)
            out.append(("box", (WALL / 2, half_len, wall_h / 2), pos, a, 2 * WALL * half_len * wall_h))
        return out
    # basket: a floor and four walls standing on it
    fl = c.floor
    wall_h = h - fl
    out = [("box", (hx, hy, fl / 2), (0.0, 0.0, fl / 2), 0.0, 4 * hx * hy * fl)]
    for sx in (-1, 1):
        out.append(("box", (WALL / 2, hy, wall_h / 2), (sx * (hx - WALL / 2), 0, fl + wall_h / 2), 0.0,
                    2 * WALL * hy * wall_h))  # fmt: skip
    for sy in (-1, 1):
        out.append(("box", (hx - WALL, WALL / 2, wall_h / 2), (0, sy * (hy - WALL / 2), fl + wall_h / 2), 0.0,
                    2 * WALL * (hx - WALL) * wall_h))  # fmt: skip
    return out


def body_xml(instance: str, c: ObjectClass, pos: tuple[float, float, float], yaw: float) -> str:
    """The MJCF of one free body for `instance` of class `c`, its bottom centre at `pos`, turned by `yaw`.

    The body's mass is spread over its geoms by volume; every geom is named ``{instance}/{k}``.
    """
    parts = _geoms(c)
    total = sum(p[4] for p in parts)
    lines = [f'<body name="{instance}" pos="{fvec(*pos)}" quat="{fvec(math.cos(yaw / 2), 0, 0, math.sin(yaw / 2))}">',
             "  <freejoint/>"]  # fmt: skip
    rgba = fvec(*c.rgba)
    for k, (kind, size, gpos, gyaw, vol) in enumerate(parts):
        quat = "" if gyaw == 0.0 else f' quat="{fvec(math.cos(gyaw / 2), 0, 0, math.sin(gyaw / 2))}"'
        lines.append(f'  <geom name="{instance}/{k}" type="{kind}" size="{fvec(*size)}" pos="{fvec(*gpos)}"{quat}'
                     f' mass="{fnum(c.mass * vol / total)}" rgba="{rgba}"/>')  # fmt: skip
    lines.append("</body>")
    return "\n".join(lines)
