"""The tabletop's task language: LIBERO's instruction templates, read into pick-and-place steps.

The tasks of `replay.sim.tasks` are worded in a handful of LIBERO templates over a fixed vocabulary. This module is
the one definition of that language, which the language axis (`replay.sim.language`) rewrites from and a policy may
read with:

1. Normalisation (`normalize`): lower-case, collapse runs of whitespace to one space, strip surrounding whitespace
   and one trailing ``'.'``. Nothing else: no punctuation removal, no article handling, no synonyms beyond
   ``ALIASES``.
2. Templates (`parse_template`): the WHOLE normalised text must match (``re.fullmatch``) one of ``TEMPLATES``, every
   object slot filled by a name from the vocabulary or an alias of one:

   - ``put the {O} {R} the {T}`` with ``R`` in "on", "in", "on top of", "into", "onto" (read as "on" / "in");
   - ``pick up the {O} and place it {R} the {T}``;
   - ``pick up the black bowl {LOC} and place it on the {T}`` with ``LOC`` one of "between the {A} and the {B}",
     "next to the {A}", "on the {A}", "from table center";
   - ``put both the {O1} and the {O2} in the {T}``: two steps with the same target;
   - ``put the {O1} {R1} the {S1} {T1} and put the {O2} {R2} the {S2} {T2}`` where each ``S`` is an optional side
     word "left" / "right" (so the plain two-step form is the same template with no side words).

   An alias whose key starts with a side word ("left plate") names the canonical object with that side.

The reference policy (`replay.policy.grammar`) reads prompts with these tables and hashes them into its parameters:
a change here changes that policy, and needs its ``GRAMMAR_VERSION`` bumped.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from types import MappingProxyType

VOCABULARY: tuple[str, ...] = (
    "black bowl",
    "plate",
    "ramekin",
    "cookie box",
    "basket",
    "alphabet soup",
    "cream cheese",
    "tomato sauce",
    "butter",
    "ketchup",
    "milk",
    "orange juice",
    "chocolate pudding",
    "bbq sauce",
    "salad dressing",
    "wine bottle",
    "stove",
    "wooden cabinet",
    "white mug",
    "yellow and white mug",
)

# The shorter names LIBERO's own wording uses; an alias is live only while its canonical name is in the vocabulary.
ALIASES: Mapping[str, str] = MappingProxyType(
    {
        "bowl": "black bowl",
        "cabinet": "wooden cabinet",
        "cream cheese box": "cream cheese",
        "left plate": "plate",
        "right plate": "plate",
    }
)

SIDE_WORDS: tuple[str, ...] = ("left", "right")

# Surface relation -> canonical relation; the template regexes try longer surfaces first.
RELATIONS: Mapping[str, str] = MappingProxyType({"on": "on", "in": "in", "on top of": "on", "into": "in", "onto": "on"})

TEMPLATES: tuple[tuple[str, str], ...] = (
    ("put", "put the {O} {R} the {T}"),
    ("pick_place", "pick up the {O} and place it {R} the {T}"),
    ("pick_place_located", "pick up the black bowl {LOC} and place it on the {T}"),
    ("put_both", "put both the {O1} and the {O2} in the {T}"),
    ("put_two", "put the {O1} {R1} the {S1}{T1} and put the {O2} {R2} the {S2}{T2}"),
)

# The location clauses of the located template, by Location.kind.
LOCATIONS: tuple[tuple[str, str], ...] = (
    ("between", "between the {A} and the {B}"),
    ("next_to", "next to the {A}"),
    ("on", "on the {A}"),
    ("table_center", "from table center"),
)

# The object the located template picks (its only object slot is this fixed name).
LOCATED_OBJECT = "black bowl"

_PLACEHOLDER = re.compile(r"\{([A-Z]+[0-9]?)\}")


@dataclass(frozen=True)
class Location:
    """Where the object to pick stands: ``kind`` in {"between", "next_to", "on", "table_center"}."""

    kind: str
    anchors: tuple[str, ...]


@dataclass(frozen=True)
class ObjectRef:
    """A canonical vocabulary name, with an optional location clause and side qualifier ("left" / "right")."""

    name: str
    location: Location | None = None
    side: str | None = None


@dataclass(frozen=True)
class PickPlace:
    """Pick ``obj`` and put it ``relation`` ("on" / "in") ``target``."""

    obj: ObjectRef
    relation: str
    target: ObjectRef


@dataclass(frozen=True)
class _Pattern:
    template: str
    location: str | None
    regex: re.Pattern[str]


@dataclass(frozen=True)
class _Compiled:
    surfaces: Mapping[str, tuple[str, str | None]]  # surface form -> (canonical name, side carried by the alias)
    patterns: tuple[_Pattern, ...]


def _side_of(alias: str) -> str | None:
    head = alias.split(" ", 1)[0]
    return head if head in SIDE_WORDS and " " in alias else None


def _alternation(options: Collection[str]) -> str:
    # Longest first so that a regex alternation never settles on a prefix ("on" before "on top of").
    return "|".join(re.escape(option) for option in sorted(options, key=lambda s: (-len(s), s)))


def _compile_template(text: str, names: str, relations: str) -> re.Pattern[str]:
    parts: list[str] = []
    position = 0
    for match in _PLACEHOLDER.finditer(text):
        parts.append(re.escape(text[position : match.start()]))
        slot = match.group(1)
        if slot.startswith("R"):
            parts.append(f"(?P<{slot}>{relations})")
        elif slot.startswith("S"):
            parts.append(f"(?:(?P<{slot}>{_alternation(SIDE_WORDS)}) )?")
        else:
            parts.append(f"(?P<{slot}>{names})")
        position = match.end()
    parts.append(re.escape(text[position:]))
    return re.compile("".join(parts))


@functools.lru_cache(maxsize=32)
def _compile(vocabulary: tuple[str, ...]) -> _Compiled:
    surfaces: dict[str, tuple[str, str | None]] = {name: (name, None) for name in vocabulary}
    for alias, canonical in ALIASES.items():
        if canonical in surfaces and alias not in surfaces:
            surfaces[alias] = (canonical, _side_of(alias))
    names = _alternation(surfaces)
    relations = _alternation(RELATIONS)
    patterns: list[_Pattern] = []
    for template, text in TEMPLATES:
        if "{LOC}" not in text:
            patterns.append(_Pattern(template, None, _compile_template(text, names, relations)))
        elif LOCATED_OBJECT in vocabulary:
            for kind, clause in LOCATIONS:
                located = text.replace("{LOC}", clause)
                patterns.append(_Pattern(template, kind, _compile_template(located, names, relations)))
    return _Compiled(MappingProxyType(surfaces), tuple(patterns))


def _compiled_for(vocabulary: Collection[str]) -> _Compiled:
    return _compile(tuple(sorted(set(vocabulary))))


def normalize(text: str) -> str:
    """The language's only normalisation: lower-case, collapse whitespace, strip it and one trailing '.'."""
    collapsed = " ".join(text.lower().split())
    return collapsed.removesuffix(".").strip()


def surfaces(vocabulary: Collection[str] = VOCABULARY) -> Mapping[str, tuple[str, str | None]]:
    """Every surface form of ``vocabulary`` (its names and their live aliases) -> (canonical name, alias side)."""
    return _compiled_for(vocabulary).surfaces


def _ref(compiled: _Compiled, surface: str, side: str | None = None) -> ObjectRef:
    name, alias_side = compiled.surfaces[surface]
    return ObjectRef(name=name, side=side or alias_side)


def _steps_from_match(compiled: _Compiled, pattern: _Pattern, match: re.Match[str]) -> tuple[PickPlace, ...] | None:
    group = match.groupdict()
    if pattern.template in ("put", "pick_place"):
        return (PickPlace(_ref(compiled, group["O"]), RELATIONS[group["R"]], _ref(compiled, group["T"])),)
    if pattern.template == "pick_place_located":
        assert pattern.location is not None
        anchors = tuple(compiled.surfaces[group[key]][0] for key in ("A", "B") if group.get(key) is not None)
        obj = ObjectRef(LOCATED_OBJECT, location=Location(pattern.location, anchors))
        return (PickPlace(obj, "on", _ref(compiled, group["T"])),)
    if pattern.template == "put_both":
        target = _ref(compiled, group["T"])
        return tuple(PickPlace(_ref(compiled, group[key]), "in", target) for key in ("O1", "O2"))
    if pattern.template == "put_two":
        steps: list[PickPlace] = []
        for index in ("1", "2"):
            side = group[f"S{index}"]
            target_surface = group[f"T{index}"]
            # "the left right plate" names two sides at once: not a sentence of the template.
            if side is not None and compiled.surfaces[target_surface][1] is not None:
                return None
            target = _ref(compiled, target_surface, side=side)
            steps.append(PickPlace(_ref(compiled, group[f"O{index}"]), RELATIONS[group[f"R{index}"]], target))
        return tuple(steps)
    raise AssertionError(f"template without a step builder: {pattern.template}")


def parse_template(text: str, vocabulary: Collection[str] = VOCABULARY) -> tuple[PickPlace, ...] | None:
    """The steps of the first template the whole normalised ``text`` matches, or None when it matches none.

    Never raises for any string; the templates are in the module docstring.
    """
    compiled = _compiled_for(vocabulary)
    normalised = normalize(text)
    for pattern in compiled.patterns:
        match = pattern.regex.fullmatch(normalised)
        if match is not None:
            steps = _steps_from_match(compiled, pattern, match)
            if steps is not None:
                return steps
    return None
