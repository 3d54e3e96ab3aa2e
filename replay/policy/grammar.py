"""The reference policy's instruction grammar: the fixed reading of a prompt into a pick-and-place plan.

The reference policy stands in for a VLA fine-tuned on one instruction template, so this grammar is brittle on
purpose. Its behaviour is the definition of the stand-in and must not drift without a ``GRAMMAR_VERSION`` bump
(nor may the task language it reads with, `replay.sim.instructions`):

1. Normalisation: `replay.sim.instructions.normalize` (lower-case, collapse whitespace, strip it and one trailing
   ``'.'``; nothing else).
2. Template mode: the whole normalised text is one of the task language's templates
   (`replay.sim.instructions.parse_template`, over ``VOCABULARY`` and ``ALIASES``): LIBERO's templates in full.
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
from collections.abc import Collection
from dataclasses import dataclass

from replay.sim.instructions import (
    ALIASES,
    LOCATED_OBJECT,
    LOCATIONS,
    RELATIONS,
    SIDE_WORDS,
    TEMPLATES,
    VOCABULARY,
    ObjectRef,
    PickPlace,
    normalize,
    parse_template,
    surfaces,
)

GRAMMAR_VERSION = "reference-grammar/1"

_KEYWORD_RULE = "two distinct mentions, longest first, whole words, no overlap; object then target; in iff basket"
_OPENVLA_OFT = re.compile(r"In: What action should the robot take to (.*)\?\nOut:", re.DOTALL)


@dataclass(frozen=True)
class Plan:
    """The steps a prompt asks for; ``mode`` is "template" (a full template match) or "keywords" (the fallback)."""

    steps: tuple[PickPlace, ...]
    mode: str


@functools.lru_cache(maxsize=32)
def _mention_regexes(vocabulary: tuple[str, ...]) -> tuple[tuple[str, re.Pattern[str]], ...]:
    return tuple(
        (surface, re.compile(rf"(?<!\w){re.escape(surface)}(?!\w)")) for surface in sorted(surfaces(vocabulary))
    )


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


def _ref(vocabulary: Collection[str], surface: str) -> ObjectRef:
    name, alias_side = surfaces(vocabulary)[surface]
    return ObjectRef(name=name, side=alias_side)


def _mentions(vocabulary: Collection[str], text: str) -> list[tuple[int, int, str]]:
    candidates = [
        (match.start(), match.end(), surface)
        for surface, regex in _mention_regexes(tuple(sorted(set(vocabulary))))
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
    return tuple(_ref(vocabulary, surface) for _, _, surface in _mentions(vocabulary, normalize(text)))


def parse_command(text: str, vocabulary: Collection[str] = VOCABULARY) -> Plan | None:
    """Read ``text`` as the reference policy does: a template plan, else a keyword plan, else None.

    Never raises for any string; the exact semantics are in the module docstring.
    """
    steps = parse_template(text, vocabulary)
    if steps is not None:
        return Plan(steps, "template")
    mentions = _mentions(vocabulary, normalize(text))
    if len(mentions) != 2:
        return None
    obj, target = (_ref(vocabulary, surface) for _, _, surface in mentions)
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
        "located_object": LOCATED_OBJECT,
        "relations": dict(sorted(RELATIONS.items())),
        "sides": list(SIDE_WORDS),
        "aliases": dict(sorted(ALIASES.items())),
        "vocabulary": sorted(set(vocabulary)),
        "keywords": _KEYWORD_RULE,
    }
    canonical = json.dumps(document, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(canonical.encode("utf-8")).hexdigest()
