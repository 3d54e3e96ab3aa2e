"""LIBERO naming: which words name the object a bddl goal refers to, and goal matching.

LIBERO's bddl goals name objects by instance id (`akita_black_bowl_1`, `basket_1_contain_region`),
its language by plain words ("the black bowl", "the basket"). `goal_entity_words` bridges the two
with the id's own words plus a short table of LIBERO's renamings; `capsule_matches_goal` says
whether a capsule's object and target name the goal's object and target. It is a measurement aid
(and the memory builder's cross-check), never part of a routing decision.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources

from schema.jsonsafe import loads_bounded
from town_core.text import phrase

# LIBERO asset names whose language name uses other words (MIT-licensed LIBERO assets).
_RENAMED: dict[str, str] = {
    "porcelain_mug": "white mug",
    "white_yellow_mug": "yellow and white mug",
    "red_coffee_mug": "red mug",
    "chefmate_8_frypan": "frying pan",
    "flat_stove": "stove",
    "black_book": "book",
    "yellow_book": "book",
    "desk_caddy": "caddy",
    "wooden_two_layer_shelf": "cabinet shelf",
    "new_salad_dressing": "salad dressing",
    "wooden_tray": "tray",
    "wine_rack": "wine rack",
}
_REGION = re.compile(r"_\d+(_[a-z_]+)?$")
# Words a target phrase may add for a region of the entity ("the back compartment of the caddy").
_REGION_WORDS = frozenset({"of", "compartment", "top", "side", "shelf", "region"})


def goal_entity_words(bddl_id: str) -> frozenset[str]:
    """Words that may name the entity `bddl_id` (instance number and region suffix removed)."""
    match = _REGION.search(bddl_id)
    base = bddl_id[: match.start()] if match else bddl_id
    region = match.group(1) or "" if match else ""
    words = set(base.split("_")) | set(region.strip("_").split("_"))
    if base in _RENAMED:
        words |= set(_RENAMED[base].split())
    return frozenset(w for w in words if w) | _REGION_WORDS


def phrase_names(text: str, bddl_id: str) -> bool:
    """True when every word of the (normalised) phrase can name `bddl_id`, and there is one."""
    words = phrase(text).split()
    return bool(words) and set(words) <= goal_entity_words(bddl_id)


def pick_place_goals(goal: Sequence[Sequence[str]]) -> list[tuple[str, str, str]]:
    """The (predicate, object id, target id) goals of the On/In kind."""
    return [(g[0], g[1], g[2]) for g in goal if len(g) == 3 and g[0] in {"On", "In"}]


def capsule_matches_goal(obj: str, tgt: str, goal: Sequence[Sequence[str]]) -> bool:
    """True when (obj, tgt) name the object and target of one of the goal's On/In predicates."""
    return any(phrase_names(obj, o) and phrase_names(tgt, t) for _, o, t in pick_place_goals(goal))


@dataclass(frozen=True)
class LiberoTask:
    """An original LIBERO task (embedded from LIBERO's bddl files, MIT)."""

    suite: str
    task: str
    instruction: str
    goal: list[list[str]]


def libero_tasks() -> list[LiberoTask]:
    """The 130 original tasks of libero_spatial, _object, _goal, _10 and _90."""
    text = resources.files("town_core.data").joinpath("libero_tasks.jsonl").read_text(encoding="utf-8")
    lines = enumerate(text.splitlines(), start=1)
    return [LiberoTask(**loads_bounded(line, where=f"<builtin>/libero_tasks.jsonl:{n}")) for n, line in lines if line]
