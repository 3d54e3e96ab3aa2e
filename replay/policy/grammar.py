"""The reference policy's instruction grammar: the fixed reading of a prompt into a pick-and-place plan.

The reference policy stands in for a VLA fine-tuned on one instruction template, so this grammar is brittle on
purpose. Its behaviour is the definition of the stand-in and must not drift without a ``GRAMMAR_VERSION`` bump:

1. Normalisation: lower-case, collapse runs of whitespace to one space, strip surrounding whitespace and one trailing
   ``'.'``. Nothing else: no punctuation removal, no article handling, no synonyms beyond ``ALIASES``.
2. Template mode: the WHOLE normalised text must match (``re.fullmatch``) one of ``TEMPLATES``, every object slot
   filled by a name from the vocabulary or an alias of one:

   - ``put the {O} {R} the {T}`` with ``R`` in "on", "in", "on top of", "into", "onto" (read as "on" / "in");
   - ``pick up the {O} and place it {R} the {T}``;
   - ``pick up the black bowl {LOC} and place it on the {T}`` with ``LOC`` one of "between the {A} and the {B}",
     "next to the {A}", "on the {A}", "from table center";
   - ``put both the {O1} and the {O2} in the {T}``: two steps with the same target;
   - ``put the {O1} {R1} the {S1} {T1} and put the {O2} {R2} the {S2} {T2}`` where each ``S`` is an optional side
     word "left" / "right" (so the plain two-step form is the same template with no side words).

   An alias whose key starts with a side word ("left plate") names the canonical object with that side.
3. Keyword mode, only when no template matches: find every mention of a vocabulary name or alias (longest mention
   first, whole words only, no two mentions overlapping, then read left to right). Exactly two mentions of two
   distinct names give a one-step plan: the first is the object, the second the target, the relation "in" if the
   target is "basket" and "on" otherwise. Location clauses are not recovered. Anything else (no mention, one,
   three or more, or the same name twice) gives ``None``: the policy does not move, which is how an instruction
   outside its training distribution fails.
"""

from __future__ import annotations

import functools
import hashlib
import json
import re
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from types import MappingProxyType

GRAMMAR_VERSION = "reference-grammar/1"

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

_LOCATED_OBJECT = "black bowl"
_KEYWORD_RULE = "two distinct mentions, longest first, whole words, no overlap; object then target; in iff basket"
_PLACEHOLDER = re.compile(r"\{([A-Z]+[0-9]?)\}")
_OPENVLA_OFT = re.compile(r"In: What action should the robot take to (.*)\?\nOut:", re.DOTALL)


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
class Plan:
    """The steps a prompt asks for; ``mode`` is "template" (a full template match) or "keywords" (the fallback)."""

    steps: tuple[PickPlace, ...]
    mode: str


@dataclass(frozen=True)
class _Pattern:
    template: str
    location: str | None
    regex: re.Pattern[str]


@dataclass(frozen=True)
class _Compiled:
    surfaces: Mapping[str, tuple[str, str | None]]  # surface form -> (canonical name, side carried by the alias)
    patterns: tuple[_Pattern, ...]
    mention_regexes: tuple[tuple[str, re.Pattern[str]], ...]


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
        elif _LOCATED_OBJECT in vocabulary:
            for kind, clause in LOCATIONS:
                located = text.replace("{LOC}", clause)
                patterns.append(_Pattern(template, kind, _compile_template(located, names, relations)))
    mention_regexes = tuple(
        (surface, re.compile(rf"(?<!\w){re.escape(surface)}(?!\w)")) for surface in sorted(surfaces)
    )
    return _Compiled(MappingProxyType(surfaces), tuple(patterns), mention_regexes)


def _compiled_for(vocabulary: Collection[str]) -> _Compiled:
    return _compile(tuple(sorted(set(vocabulary))))


def normalize(text: str) -> str:
    """The grammar's only normalisation: lower-case, collapse whitespace, strip it and one trailing '.'."""
    collapsed = " ".join(text.lower().split())
    return collapsed.removesuffix(".").strip()


def unwrap_prompt(prompt: str, renderer: str) -> str | None:
    """The instruction inside a rendered prompt, or None when the renderer's wrapper does not match.

    "openvla-oft" prompts are ``f"In: What action should the robot take to {u.lower()}?\\nOut:"`` and give back the
    (lower-cased) ``u``; "pi05" and "identity" prompts are the instruction itself. Any other renderer is an error.
    """
    if renderer == "openvla-oft":
        match = _OPENVLA_OFT.fullmatch(prompt)
        return match.group(1) if match else None
    if renderer in ("pi05", "identity"):
        return prompt
    raise ValueError(f"unknown renderer {renderer!r}")


def _ref(compiled: _Compiled, surface: str, side: str | None = None) -> ObjectRef:
    name, alias_side = compiled.surfaces[surface]
    return ObjectRef(name=name, side=side or alias_side)


def _plan_from_match(compiled: _Compiled, pattern: _Pattern, match: re.Match[str]) -> Plan | None:
    group = match.groupdict()
    if pattern.template in ("put", "pick_place"):
        step = PickPlace(_ref(compiled, group["O"]), RELATIONS[group["R"]], _ref(compiled, group["T"]))
        return Plan((step,), "template")
    if pattern.template == "pick_place_located":
        assert pattern.location is not None
        anchors = tuple(compiled.surfaces[group[key]][0] for key in ("A", "B") if group.get(key) is not None)
        obj = ObjectRef(_LOCATED_OBJECT, location=Location(pattern.location, anchors))
        return Plan((PickPlace(obj, "on", _ref(compiled, group["T"])),), "template")
    if pattern.template == "put_both":
        target = _ref(compiled, group["T"])
        steps = tuple(PickPlace(_ref(compiled, group[key]), "in", target) for key in ("O1", "O2"))
        return Plan(steps, "template")
    if pattern.template == "put_two":
        steps_two: list[PickPlace] = []
        for index in ("1", "2"):
            side = group[f"S{index}"]
            target_surface = group[f"T{index}"]
            # "the left right plate" names two sides at once: not a sentence of the template.
            if side is not None and compiled.surfaces[target_surface][1] is not None:
                return None
            target = _ref(compiled, target_surface, side=side)
            steps_two.append(PickPlace(_ref(compiled, group[f"O{index}"]), RELATIONS[group[f"R{index}"]], target))
        return Plan(tuple(steps_two), "template")
    raise AssertionError(f"template without a plan builder: {pattern.template}")


def _mentions(compiled: _Compiled, text: str) -> list[tuple[int, int, str]]:
    candidates = [
        (match.start(), match.end(), surface)
        for surface, regex in compiled.mention_regexes
        for match in regex.finditer(text)
    ]
    # Longest mention first claims its span; ties go to the earlier one, so the result is order-independent.
    candidates.sort(key=lambda item: (-(item[1] - item[0]), item[0], item[2]))
    taken: list[tuple[int, int, str]] = []
    for start, end, surface in candidates:
        if all(end <= other_start or start >= other_end for other_start, other_end, _ in taken):
            taken.append((start, end, surface))
    return sorted(taken)


def find_mentions(text: str, vocabulary: Collection[str] = VOCABULARY) -> tuple[ObjectRef, ...]:
    """Every vocabulary mention in the normalised ``text``, left to right, as keyword mode sees them."""
    compiled = _compiled_for(vocabulary)
    return tuple(_ref(compiled, surface) for _, _, surface in _mentions(compiled, normalize(text)))


def parse_command(text: str, vocabulary: Collection[str] = VOCABULARY) -> Plan | None:
    """Read ``text`` as the reference policy does: a template plan, else a keyword plan, else None.

    Never raises for any string; the exact semantics are in the module docstring.
    """
    compiled = _compiled_for(vocabulary)
    normalised = normalize(text)
    for pattern in compiled.patterns:
        match = pattern.regex.fullmatch(normalised)
        if match is not None:
            plan = _plan_from_match(compiled, pattern, match)
            if plan is not None:
                return plan
    mentions = _mentions(compiled, normalised)
    if len(mentions) != 2:
        return None
    obj, target = (_ref(compiled, surface) for _, _, surface in mentions)
    if obj.name == target.name:
        return None
    relation = "in" if target.name == "basket" else "on"
    return Plan((PickPlace(obj, relation, target),), "keywords")


def grammar_fingerprint(vocabulary: Collection[str] = VOCABULARY) -> str:
    """sha256 hex of a canonical JSON of everything that decides parsing, for the policy's parameter hash.

    Stable across calls and processes; changes with the version, templates, locations, relations, sides, aliases,
    the keyword rule, or the vocabulary (order-insensitive, as parsing is).
    """
    document = {
        "version": GRAMMAR_VERSION,
        "normalisation": "lower; collapse whitespace; strip; drop one trailing '.'",
        "templates": [list(item) for item in TEMPLATES],
        "locations": [list(item) for item in LOCATIONS],
        "located_object": _LOCATED_OBJECT,
        "relations": dict(sorted(RELATIONS.items())),
        "sides": list(SIDE_WORDS),
        "aliases": dict(sorted(ALIASES.items())),
        "vocabulary": sorted(set(vocabulary)),
        "keywords": _KEYWORD_RULE,
    }
    canonical = json.dumps(document, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(canonical.encode("utf-8")).hexdigest()
