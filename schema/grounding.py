"""Grounding: which words of an instruction ground each part of a strict capsule (schema 1.4).

The strict profile may authorize a capsule only when the instruction itself says everything the
capsule says, and nothing the capsule would drop. This module states that rule as data and one
deterministic alignment, shared by the interface (which finds a grounding) and the verifier (which
checks the one a route logs):

- The instruction and the capsule's wording become *units*: normalised words, with every relation
  phrase ("on top of", "into", "to the left of") collapsed to one unit `rel:<canonical>`.
- The capsule's *required* units are its content: every unit of its object, relation and target
  (or, for a `template` capsule, of the memory entry's own task wording) that is not a filler word.
  The capsule's own relation is required as `REL:<canonical>`: only a relation phrase grounds it,
  while a relation inside a qualifier ("the bowl on the stove") is also grounded by "from".
- An instruction grounds the required units when they appear in it in order, each matched by an
  equal unit (or a listed synonym), and every other unit is a filler allowed where it stands: a
  request frame before the first required unit ("could you", "I need"), pick/place verbs, articles,
  "it", "and" between them, and only politeness after the last ("please", "thanks").

Everything not listed is content. An unlisted word anywhere (a second task, a colour the capsule
lacks, "both", "not", "front" against "back") leaves the instruction ungrounded: the rule fails
closed. The vocabulary is closed and fixed per schema version; `docs/grounding.md` lists it.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Sequence
from dataclasses import dataclass

REL_UNIT = "rel:"
MAIN_REL_UNIT = "REL:"

# The parser's fixed relation-alias map (`town_core.text` reads it from here; the `paper` profile's
# parse depends on it byte for byte): canonical relation -> the phrases that mean it.
PARSER_RELATION_ALIASES: dict[str, tuple[str, ...]] = {
    "on": ("on", "onto", "on to", "on top of", "on the top of", "atop", "upon", "on top"),
    "in": ("in", "into", "in to", "inside", "inside of", "within"),
    "under": ("under", "underneath", "beneath", "below"),
    "next to": ("next to", "beside", "adjacent to", "alongside"),
    "in front of": ("in front of", "to the front of", "at the front of"),
    "behind": ("behind", "to the back of", "at the back of"),
    "to the left of": ("to the left of", "left of", "on the left of", "at the left of"),
    "to the right of": ("to the right of", "right of", "on the right of", "at the right of"),
}
# Grounding reads those and the "top of" forms of "on" ("onto the top of the cabinet").
RELATION_PHRASES: dict[str, tuple[str, ...]] = {
    **PARSER_RELATION_ALIASES,
    "on": (*PARSER_RELATION_ALIASES["on"], "onto the top of", "onto top of", "to the top of"),
}
_PATTERNS = tuple(
    sorted(
        ((tuple(p.split()), canonical) for canonical, phrases in RELATION_PHRASES.items() for p in phrases),
        key=lambda item: -len(item[0]),
    )
)
# The same, grouped by first word (each group still longest first).
_BY_FIRST_WORD = {w: tuple(item for item in _PATTERNS if item[0][0] == w) for w in {p[0] for p, _ in _PATTERNS}}
# Words of a qualifier that stand for where the object is: "the bowl from the stove" = "on the stove".
SOURCE_WORDS: dict[str, frozenset[str]] = {"from": frozenset({"on", "in"})}
# Content words an instruction may use for a capsule's word (instruction word -> capsule word).
SYNONYMS: dict[str, str] = {"cupboard": "cabinet"}
# Relations a placing "to" stands for ("move the bowl to the plate", "transfer it to the basket"):
# only the capsule's own relation, and only these two (never "to the left of", "next to").
TO_RELATIONS = frozenset({"on", "in"})


@dataclass(frozen=True)
class Rules:
    """The rule's version: what a schema version's strict checker accepts beyond schema 1.4's words.

    Each trace is checked under the rules of its own schema version (`rules_for`), so a trace an
    earlier version wrote keeps verifying, including its "ungrounded" rejections.
    """

    # Schema 1.5: a preamble may also end right before the first pick/place verb ("For today's task
    # pick up ...", "Lets tidy the table grab ...").
    verb_preamble: bool = False
    # Schema 1.5: "to" grounds the capsule's own on/in relation (`TO_RELATIONS`).
    placing_to: bool = False


RULES_1_4 = Rules()
RULES_1_5 = Rules(verb_preamble=True, placing_to=True)
# What this version of the interface writes.
CURRENT_RULES = RULES_1_5


@functools.lru_cache(maxsize=64)
def rules_for(schema_version: str) -> Rules:
    """The grounding rules of a schema version ("1.4" and earlier: RULES_1_4; "1.5" and later: RULES_1_5)."""
    major, _, minor = schema_version.partition(".")
    try:
        key = (int(major), int(minor or 0))
    except ValueError:
        return RULES_1_4
    return RULES_1_5 if key >= (1, 5) else RULES_1_4


def _inflections(verbs: str) -> frozenset[str]:
    """Each verb with its regular -s, -ed and -ing forms ("move" -> moves, moved, moving)."""
    forms: set[str] = set()
    for verb in verbs.split():
        stem = verb[:-1] if verb.endswith("e") else verb
        forms |= {verb, verb + "s", stem + "ed", stem + "ing"}
    return frozenset(forms)


ARTICLES = frozenset({"a", "an", "the"})
# Pick and place verbs (the capsule's "put" stands for any of them) and their irregular forms.
MOVE_VERBS = _inflections(
    "pick grab grasp lift take retrieve collect gather get fetch put place set position move relocate deposit "
    "insert drop lay transfer bring carry rest store leave"
) | frozenset({"picked", "grabbed", "grabbing", "took", "taken", "got", "getting", "putting", "setting", "brought",
               "laid", "dropped", "dropping", "stored"})  # fmt: skip
# Allowed between required units: the verb phrase, pronoun and relative-clause glue.
GAP_WORDS = ARTICLES | MOVE_VERBS | frozenset(
    [
        "and", "then", "it", "up", "down", "gently", "carefully", "thats", "that", "is", "which", "located",
        "situated", "sitting", "resting", "found", "currently", "should", "be", "are", "gets", "been", "has",
        "have", "needs", "need", "to", "ends", "end", "go", "goes", "going", "finishes", "finish", "perched",
        "lying", "standing", "sits", "rests", ","
    ]
)
# Allowed before the first required unit: request frames and politeness (no "it": nothing to refer to).
PREFIX_WORDS = (GAP_WORDS - {"it", "then"}) | frozenset(
    [
        "could", "can", "would", "will", "you", "please", "kindly", "i", "id", "need", "want", "like", "to", "lets",
        "let", "us", "me", "robot", "now", "go", "ahead", "mind", "help", "make", "sure", "ensure", "just", "hey",
        "okay", "ok", "we", "see", "task", "job", "your"
    ]
)
# Allowed after the last required unit: politeness, and the "it" of "... on it" (never a verb or "and":
# "... and then pick it up" is a second task).
SUFFIX_WORDS = frozenset(["please", "thanks", "thank", "you", "for", "me", "now", "it", ","])
# A preamble: the words before an instruction's first clause break (comma, colon, semicolon,
# parenthesis) or before its first request word ("For our project please ..."), at most MAX_PREAMBLE
# of them, may set a scene when none of them asks for or constrains anything: no action verb, no
# control or direction word, no relation phrase, no number, no word of the capsule.
MAX_PREAMBLE = 8
REQUEST_WORDS = frozenset(["please", "could", "can", "would", "will", "kindly", "lets", "i", "we", "you"])
ACTION_WORDS = MOVE_VERBS | _inflections(
    "open close shut turn switch push pull press rotate twist slide flip wipe hold keep avoid stop clean make"
)
CONTROL_WORDS = frozenset(
    [
        "not", "no", "never", "dont", "doesnt", "cant", "cannot", "wont", "without", "except", "unless", "if",
        "only", "instead", "then", "first", "after", "afterwards", "before", "also", "and", "or", "but", "both",
        "all", "each", "every", "one", "two", "three", "it", "them", "this", "that", "these", "those",
        "with", "using", "left", "right", "front", "back", "top", "bottom", "middle", "center", "centre", "near",
        "far", "slowly", "quickly", "gently", "carefully",
    ]
)  # fmt: skip
FILLER_WORDS = GAP_WORDS | PREFIX_WORDS | SUFFIX_WORDS

_APOSTROPHES = re.compile(r"['\u2019\u2018`]")
_NON_WORD = re.compile(r"[^\w,]|_")
_BREAKS = re.compile(r"[,;:()]")


def words(text: str) -> list[str]:
    """Lower-case words, apostrophes dropped ("that's" -> "thats"), each clause break (, ; : parentheses)
    as the word ",", other punctuation as spaces."""
    return _NON_WORD.sub(" ", _BREAKS.sub(" , ", _APOSTROPHES.sub("", text.lower()))).split()


@functools.lru_cache(maxsize=65536)
def units(text: str) -> tuple[str, ...]:
    """The text's units: its words, each relation phrase (longest first) as one `rel:<canonical>`."""
    ws, out, i = words(text), [], 0
    while i < len(ws):
        if ws[i : i + 2] == ["in", "between"]:  # "in between the plate and ..." is "between"
            out.append("between")
            i += 2
            continue
        for pattern, canonical in _BY_FIRST_WORD.get(ws[i], ()):
            if tuple(ws[i : i + len(pattern)]) == pattern:
                out.append(REL_UNIT + canonical)
                i += len(pattern)
                break
        else:
            out.append(ws[i])
            i += 1
    return tuple(out)


@functools.lru_cache(maxsize=65536)
def content(text: str) -> tuple[str, ...]:
    """The units of `text` that are not filler words."""
    return tuple(u for u in units(text) if u not in FILLER_WORDS)


def capsule_required(obj: str, rel: str, tgt: str) -> tuple[str, ...]:
    """Required units of the capsule `put the <obj> <rel> the <tgt>`: object, REL:<rel>, target."""
    return (*content(obj), MAIN_REL_UNIT + rel, *content(tgt))


def template_required(text: str) -> tuple[str, ...]:
    """Required units of a template capsule (an entry's own task wording): all of its content."""
    return content(text)


def template_text(text: str) -> str:
    """A template capsule's prompt text: the entry wording's words, lower case, one space apart, clause
    breaks, punctuation and every other character dropped. A template capsule's text must be in this
    form (C3), so a memory cannot carry line breaks, control or invisible characters ("?\n\nOut:", a
    right-to-left override) into the prompt behind words that ground."""
    return " ".join(w for w in words(text) if w != ",")


def template_consistent(text: str, obj: str, tgt: str) -> bool:
    """Whether a template's wording says everything its entry's context says: each content unit of the
    context's object and target is one of the wording's (so a poisoned context cannot hide behind a clean
    description, and the logged fields are the prompt's)."""
    own = set(content(text))
    return set(content(obj)) | set(content(tgt)) <= own


def grounds(unit: str, required: str, rules: Rules = CURRENT_RULES, qualifier: bool = True) -> bool:
    """Whether instruction unit `unit` grounds required unit `required` under `rules`.

    `qualifier`: whether `required` is a relation inside the object's qualifier, the only relation a
    source word ("from") may ground (`qualifier_positions`)."""
    if required.startswith(MAIN_REL_UNIT):
        relation = required[len(MAIN_REL_UNIT) :]
        return unit == REL_UNIT + relation or (rules.placing_to and unit == "to" and relation in TO_RELATIONS)
    if unit == required or SYNONYMS.get(unit) == required:
        return True
    return (qualifier and required.startswith(REL_UNIT)
            and required[len(REL_UNIT) :] in SOURCE_WORDS.get(unit, frozenset()))  # fmt: skip


@functools.lru_cache(maxsize=4096)
def qualifier_positions(required: tuple[str, ...]) -> frozenset[int]:
    """The positions of `required` that are a qualifier's relation: a `rel:` unit before the capsule's own
    relation (`REL:`). "from" grounds only these ("the bowl from the stove" for "the bowl on the stove").
    A template's wording has no `REL:` unit, so there "from" grounds nothing: its last relation is where
    the object goes, and "take both moka pots from the stove" must never ground "put both moka pots on
    the stove" (every schema version: this closes a hole of the 1.4 rule)."""
    main = [k for k, need in enumerate(required) if need.startswith(MAIN_REL_UNIT)]
    if not main:
        return frozenset()
    return frozenset(k for k in range(main[-1]) if required[k].startswith(REL_UNIT))


def filler_allowed(unit: str, position: str) -> bool:
    """Whether `unit` may stand unmatched at `position` ("prefix", "gap" or "suffix")."""
    allowed = {"prefix": PREFIX_WORDS, "gap": GAP_WORDS, "suffix": SUFFIX_WORDS}[position]
    return unit in allowed


def preamble_problem(have: Sequence[str], preamble: int, required: Sequence[str],
                     rules: Rules = CURRENT_RULES) -> str | None:  # fmt: skip
    """Why the first `preamble` units may not be a preamble (None: they may; 0 is no preamble)."""
    if preamble == 0:
        return None
    broken = 2 <= preamble <= MAX_PREAMBLE + 1 and preamble <= len(have) and have[preamble - 1] == ","
    inside = 1 <= preamble <= MAX_PREAMBLE and preamble < len(have)
    requested = inside and have[preamble] in REQUEST_WORDS
    verb = rules.verb_preamble and inside and have[preamble] in MOVE_VERBS
    if not (broken or requested or verb):
        ends = "a clause break, a request word or a pick/place verb" if rules.verb_preamble else (
            "a clause break or followed by a request word")  # fmt: skip
        return f"a preamble is 1 to {MAX_PREAMBLE} words ended by {ends}, not the first {preamble} units"
    for unit in have[: preamble - 1 if broken else preamble]:
        if unit in ACTION_WORDS or unit in CONTROL_WORDS or unit.startswith(REL_UNIT) or unit == ",":
            return f"preamble word {unit!r} asks for or constrains something"
        if unit.isdigit() or (unit not in FILLER_WORDS and any(grounds(unit, need, rules) for need in required)):
            return f"preamble word {unit!r} names part of the task"  # (a filler such as "to" names nothing)
    return None


@dataclass(frozen=True)
class Alignment:
    """A grounding found: the instruction's units, the preamble's length and, per required unit, the
    index grounding it."""

    units: tuple[str, ...]
    matched: tuple[int, ...]
    preamble: int = 0


def align(instruction: str, required: Sequence[str], rules: Rules = CURRENT_RULES) -> Alignment | None:
    """Ground `required` in `instruction` (left to right, each unit matched as early as it can be), or None.

    Without a preamble first; then, if the words before the first clause break may be a preamble,
    with them set aside. Each unit is matched as soon as it grounds the next requirement; that is
    complete for content units, and a unit that could also stand as a filler (a placing "to") is
    taken back as a filler if the rest of the instruction does not align after it.
    """
    return _align(instruction, tuple(required), rules)


@functools.lru_cache(maxsize=65536)
def _align(instruction: str, required: tuple[str, ...], rules: Rules) -> Alignment | None:
    have = units(instruction)
    if not required:
        return None
    found = _align_from(have, required, 0, rules)
    starts = [have.index(",") + 1] if "," in have else []
    early = range(1, min(len(have), MAX_PREAMBLE + 1))
    starts += [i for i in early if have[i] in REQUEST_WORDS][:1]
    if rules.verb_preamble:
        starts += [i for i in early if have[i] in MOVE_VERBS][:1]
    for preamble in sorted(set(starts)):
        if found is None and preamble_problem(have, preamble, required, rules) is None:
            found = _align_from(have, required, preamble, rules)
    return found


def _align_from(have: tuple[str, ...], required: Sequence[str], start: int, rules: Rules) -> Alignment | None:
    """The alignment of `required` in `have[start:]` that grounds each requirement as early as it can.

    A table, filled from the end, says whether the rest of the instruction can still align with k
    requirements met; the walk from the start then grounds a unit whenever that keeps the rest
    alignable, and otherwise lets it stand as a filler. Only a unit that may be both (a placing "to"
    under schema 1.5) ever has the choice.
    """
    m = len(required)

    def position(k: int) -> str:
        return "prefix" if k == 0 else ("suffix" if k == m else "gap")

    qualifiers = qualifier_positions(tuple(required))
    # alignable[i - start][k]: have[i:] aligns with the requirements from k on.
    alignable = [[False] * (m + 1) for _ in range(len(have) - start + 1)]
    alignable[-1][m] = True
    for i in range(len(have) - 1, start - 1, -1):
        unit, after, row = have[i], alignable[i - start + 1], alignable[i - start]
        for k in range(m + 1):
            row[k] = (k < m and after[k + 1] and grounds(unit, required[k], rules, k in qualifiers)) or (
                after[k] and filler_allowed(unit, position(k)))  # fmt: skip
    if not alignable[0][0]:
        return None
    matched: list[int] = []
    for i in range(start, len(have)):
        k = len(matched)
        if k < m and alignable[i - start + 1][k + 1] and grounds(have[i], required[k], rules, k in qualifiers):
            matched.append(i)
    return Alignment(units=have, matched=tuple(matched), preamble=start)


def certificate_problems(instruction: str, required: Sequence[str], matched: Sequence[int],
                         preamble: int = 0, rules: Rules = CURRENT_RULES) -> list[str]:  # fmt: skip
    """What is wrong with a logged grounding of `required` in `instruction` (empty: it holds).

    Checks the certificate itself, not how it was found: the preamble (the first `preamble` units)
    may be one, each required unit is grounded by the instruction unit its index names, indices
    increase past the preamble, and every other unit is a filler allowed where it stands.
    """
    return list(_certificate_problems(instruction, tuple(required), tuple(matched), preamble, rules))


@functools.lru_cache(maxsize=65536)
def _certificate_problems(instruction: str, required: tuple[str, ...], matched: tuple[int, ...],
                          preamble: int, rules: Rules) -> list[str]:  # fmt: skip  (callers get a copy)
    have = units(instruction)
    if (problem := preamble_problem(have, preamble, required, rules)) is not None:
        return [problem]
    if matched and min(matched) < preamble:
        return [f"a grounding index inside the {preamble}-unit preamble"]
    if not required:
        return ["nothing is required: a grounding must ground at least the capsule's relation or content"]
    if len(matched) != len(required):
        return [f"{len(matched)} grounding indices for {len(required)} required units"]
    problems = []
    if any(b <= a for a, b in zip(matched, matched[1:], strict=False)) or any(not 0 <= i < len(have) for i in matched):
        return [f"grounding indices {list(matched)} are not increasing positions among the instruction's "
                f"{len(have)} units"]  # fmt: skip
    qualifiers = qualifier_positions(required)
    for k, (need, i) in enumerate(zip(required, matched, strict=True)):
        if not grounds(have[i], need, rules, k in qualifiers):
            problems.append(f"instruction unit {i} {have[i]!r} does not ground {need!r}")
    first, last, taken = matched[0], matched[-1], set(matched)
    for i, unit in enumerate(have):
        if i in taken or i < preamble:
            continue
        position = "prefix" if i < first else ("suffix" if i > last else "gap")
        if not filler_allowed(unit, position):
            problems.append(f"instruction unit {i} {unit!r} is ungrounded content ({position})")
    return problems
