"""Language-axis perturbations: paraphrases of a tabletop task in the styles LIBERO-Plus uses.

``rewrite(instruction, seed)`` keeps the task (same objects, same targets, same location clause) and changes only the
wording: polite wrappers, a context prefix, trailing chatter, verb synonyms, descriptions in place of object names,
rephrased location clauses and restructured sentences. Like LIBERO-Plus, some rewrites still name exactly the object
and the target (the reference policy's keyword fallback then recovers the task) and some do not (a description
replaces a name, or a location clause names a further object), so the language axis measures brittleness rather than
a fixed outcome.

Every phrase table below was written for this project. LIBERO-Plus publishes no licence for its rewrites, so none of
its sentences or distinctive phrases are copied here; the tests check this against the data when it is present.
The LIBERO originals (MIT) are only ever read as input.

The task structure is read with the tabletop's task language (`replay.sim.instructions`). Instructions that are
not one of its templates (no known task structure) only get the structure-free styles: wrappers, prefixes and chatter
around the original text.
"""

from __future__ import annotations

import hashlib
import json
import random
from collections.abc import Mapping
from types import MappingProxyType

from replay.sim.instructions import Location, ObjectRef, PickPlace, normalize, parse_template

REWRITER_VERSION = "libero-plus-style/1"

# Chances per slot. A description replaces a name and so usually defeats the keyword fallback; the rates are set from
# the style of the perturbation (most LIBERO-Plus rewrites keep most names), not fitted to any single sentence.
_P_DESCRIBE = 0.25
_P_ALIAS = 0.3
_P_TRAILING_LOCATION = 0.25
_P_CAPITALISE = 0.5
_P_QUESTION_MARK = 0.5
_ATTEMPTS = 8

_DESCRIPTIONS: dict[str, tuple[str, ...]] = {
    "black bowl": ("the dark-coloured bowl", "the deep black dish", "the black cereal dish", "the bowl in black"),
    "plate": ("the round serving dish", "the dinner dish", "the shallow white dish"),
    "ramekin": ("the little souffle cup", "the tiny oven-safe cup", "the small white pot"),
    "cookie box": ("the biscuit carton", "the box of biscuits", "the cardboard snack carton"),
    "basket": ("the wicker hamper", "the hamper", "the picnic hamper"),
    "alphabet soup": ("the tin of letter-noodle soup", "the can of soup with little letters in it"),
    "cream cheese": ("the tub of soft cheese", "the cheese spread package"),
    "tomato sauce": ("the jar of marinara", "the red pasta sauce"),
    "butter": ("the block of dairy spread", "the foil-wrapped spread"),
    "ketchup": ("the red squeeze bottle", "the tomato condiment"),
    "milk": ("the dairy carton", "the carton of dairy drink"),
    "orange juice": ("the citrus juice carton", "the carton of juice"),
    "chocolate pudding": ("the cocoa dessert cup", "the little pudding cup"),
    "bbq sauce": ("the barbecue sauce bottle", "the smoky grill sauce"),
    "salad dressing": ("the vinaigrette bottle", "the bottle of dressing"),
    "wine bottle": ("the bottle of red", "the tall glass bottle"),
    "stove": ("the cooktop", "the hob", "the burner"),
    "wooden cabinet": ("the cupboard made of wood", "the tall brown cupboard", "the oak-finish cupboard"),
    "white mug": ("the plain white cup", "the white coffee cup"),
    "yellow and white mug": ("the two-tone cup", "the mug with the yellow trim"),
}

# Other names the LIBERO originals themselves use: these keep the keyword fallback working.
_NAME_VARIANTS: dict[str, tuple[str, ...]] = {
    "black bowl": ("black bowl", "bowl"),
    "cream cheese": ("cream cheese", "cream cheese box"),
    "wooden cabinet": ("wooden cabinet", "cabinet"),
}

_TABLES: dict[str, tuple[str, ...]] = {
    "pick": ("pick up", "grasp", "lift", "grab", "take", "take hold of", "collect"),
    "put": ("put", "place", "set", "move", "get"),
    "place": ("place it", "set it down", "put it", "rest it", "leave it", "position it"),
    "place_free": ("transfer it to", "bring it over to", "move it to", "carry it to"),
    "place_them": ("place them", "set them down", "put them", "drop them"),
    # Motion forms follow a verb of putting; "ends up" and "finishes" take only the static ones ("ends up inside").
    "relation:on": ("on", "onto", "on top of", "atop", "upon"),
    "relation:in": ("in", "into", "inside"),
    "static:on": ("on", "on top of", "atop"),
    "static:in": ("in", "inside"),
    "side": (
        "the {side} {name}",
        "the {name} on the {side}",
        "the {side}-hand {name}",
        "the {name} on the {side} side",
    ),
    "side_described": ("{description} on the {side}", "{description} on the {side}-hand side"),
    "location:between": ("between", "that's between", "located between", "sitting between", "in between"),
    "location:next_to": ("next to", "beside", "that's next to", "right beside", "sitting next to", "close to"),
    "location:on": ("on", "resting on", "that's on top of", "sitting on", "perched on", "on top of"),
    "location:table_center": (
        "from table center",
        "from the middle of the table",
        "in the centre of the table",
        "that's in the middle of the table",
        "at the centre of the table",
    ),
    "trailing_location": ("{core}; it's the one {location}", "{core} (the one {location})"),
    "frame:one:imperative": (
        "{pick} {obj} and {place} {target}",
        "{pick} {obj}, then {place} {target}",
        "{put} {obj} {rel} {target}",
        "move {obj} over to {target}",
        "transfer {obj} to {target}",
        "make sure {obj} ends up {at} {target}",
        "see that {obj} finishes {at} {target}",
    ),
    "frame:one:statement": (
        "{obj} should go {rel} {target}",
        "i'd like {obj} moved {rel} {target}",
        "the job is to get {obj} {rel} {target}",
    ),
    "frame:both:imperative": (
        "put both {obj1} and {obj2} {rel} {target}",
        "{pick} {obj1} and {obj2} and {place_them} {rel} {target}",
        "{put} {obj1} {rel} {target}, then do the same with {obj2}",
        "make sure {obj1} and {obj2} both end up {at} {target}",
    ),
    "frame:both:statement": (
        "{obj1} and {obj2} should both go {rel} {target}",
        "i'd like {obj1} and {obj2} packed {rel} {target}",
    ),
    "frame:two:imperative": (
        "put {obj1} {rel1} {target1} and put {obj2} {rel2} {target2}",
        "{put} {obj1} {rel1} {target1}, then {put} {obj2} {rel2} {target2}",
        "first {put} {obj1} {rel1} {target1}, and after that {put} {obj2} {rel2} {target2}",
        "make sure {obj1} ends up {at1} {target1} and {obj2} ends up {at2} {target2}",
    ),
    "frame:two:statement": ("{obj1} goes {rel1} {target1} and {obj2} goes {rel2} {target2}",),
    "polite": (
        "could you {x}",
        "can you {x}",
        "please {x}",
        "{x}, please",
        "please {x} for me",
        "would you {x} for me",
        "kindly {x}",
        "i need you to {x}",
    ),
    "context": (
        "to tidy up the kitchen, {x}",
        "while we get lunch ready, {x}",
        "as the next step, {x}",
        "for the morning setup, {x}",
        "to clear some room on the counter, {x}",
        "as part of packing up, {x}",
        "for today's table layout, {x}",
    ),
    "chatter": ("{x}, thanks", "{x}, thank you", "{x}, that's all for now", "{x}, if that's alright"),
    "chatter:imperative": (
        "{x} and leave everything else alone",
        "{x} without knocking anything over",
        "{x} whenever you have a moment",
        "{x} and keep the rest where it is",
    ),
}

PHRASE_TABLES: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        **_TABLES,
        **{f"describe:{name}": phrases for name, phrases in _DESCRIPTIONS.items()},
        **{f"variant:{name}": names for name, names in _NAME_VARIANTS.items()},
    }
)

_QUESTION_WRAPPERS = frozenset({"could you {x}", "can you {x}", "would you {x} for me"})


def rewriter_fingerprint() -> str:
    """sha256 hex of the version and every phrase table: names what produced a rewritten instruction in a trace."""
    document = {"version": REWRITER_VERSION, "tables": {key: list(value) for key, value in PHRASE_TABLES.items()}}
    canonical = json.dumps(document, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(canonical.encode("utf-8")).hexdigest()


def _rng(instruction: str, seed: int) -> random.Random:
    # A private generator keyed by (version, seed, text): no global state, identical across processes and platforms.
    key = f"{REWRITER_VERSION}\x00{seed}\x00{normalize(instruction)}".encode()
    return random.Random(int.from_bytes(hashlib.sha256(key).digest()[:8], "big"))


def _noun(rng: random.Random, ref: ObjectRef) -> str:
    descriptions = _DESCRIPTIONS.get(ref.name, ())
    described = bool(descriptions) and rng.random() < _P_DESCRIBE
    if ref.side is not None:
        if described:
            return rng.choice(_TABLES["side_described"]).format(description=rng.choice(descriptions), side=ref.side)
        return rng.choice(_TABLES["side"]).format(side=ref.side, name=ref.name)
    if described:
        return rng.choice(descriptions)
    variants = _NAME_VARIANTS.get(ref.name, (ref.name,))
    return f"the {rng.choice(variants) if rng.random() < _P_ALIAS else ref.name}"


def _location(rng: random.Random, location: Location) -> str:
    lead = rng.choice(_TABLES[f"location:{location.kind}"])
    anchors = [_noun(rng, ObjectRef(anchor)) for anchor in location.anchors]
    if location.kind == "between" and len(anchors) == 2:
        return f"{lead} {anchors[0]} and {anchors[1]}"
    return " ".join([lead, *anchors])


def _relation(rng: random.Random, relation: str, static: bool = False) -> str:
    return rng.choice(_TABLES[f"{'static' if static else 'relation'}:{relation}"])


def _placement(rng: random.Random, relation: str) -> str:
    if rng.random() < 0.25:
        return rng.choice(_TABLES["place_free"])
    return f"{rng.choice(_TABLES['place'])} {_relation(rng, relation)}"


def _frame(rng: random.Random, group: str) -> tuple[str, bool]:
    imperative = _TABLES[f"frame:{group}:imperative"]
    statement = _TABLES[f"frame:{group}:statement"]
    index = rng.randrange(len(imperative) + len(statement))
    if index < len(imperative):
        return imperative[index], True
    return statement[index - len(imperative)], False


def _core(rng: random.Random, steps: tuple[PickPlace, ...]) -> tuple[str, bool]:
    common = {"pick": rng.choice(_TABLES["pick"]), "put": rng.choice(_TABLES["put"])}
    if len(steps) == 1:
        step = steps[0]
        obj = _noun(rng, step.obj)
        location = _location(rng, step.obj.location) if step.obj.location is not None else None
        trailing = location is not None and rng.random() < _P_TRAILING_LOCATION
        if location is not None and not trailing:
            obj = f"{obj} {location}"
        frame, imperative = _frame(rng, "one")
        core = frame.format(
            obj=obj,
            target=_noun(rng, step.target),
            rel=_relation(rng, step.relation),
            at=_relation(rng, step.relation, static=True),
            place=_placement(rng, step.relation),
            **common,
        )
        if trailing:
            core = rng.choice(_TABLES["trailing_location"]).format(core=core, location=location)
        return core, imperative
    first, second = steps[0], steps[1]
    if first.target == second.target and first.relation == second.relation:
        frame, imperative = _frame(rng, "both")
        core = frame.format(
            obj1=_noun(rng, first.obj),
            obj2=_noun(rng, second.obj),
            target=_noun(rng, first.target),
            rel=_relation(rng, first.relation),
            at=_relation(rng, first.relation, static=True),
            place_them=rng.choice(_TABLES["place_them"]),
            **common,
        )
        return core, imperative
    frame, imperative = _frame(rng, "two")
    core = frame.format(
        obj1=_noun(rng, first.obj),
        obj2=_noun(rng, second.obj),
        target1=_noun(rng, first.target),
        target2=_noun(rng, second.target),
        rel1=_relation(rng, first.relation),
        rel2=_relation(rng, second.relation),
        at1=_relation(rng, first.relation, static=True),
        at2=_relation(rng, second.relation, static=True),
        **common,
    )
    return core, imperative


def _wrap(rng: random.Random, core: str, imperative: bool) -> str:
    styles = ["context", "chatter"] + (["polite"] if imperative else [])
    chosen = [style for style in styles if rng.random() < 0.4]
    text = core
    question = False
    # Polite wrappers go innermost so that a context prefix still reads as the start of the sentence.
    for style in ("polite", "chatter", "context"):
        if style in chosen:
            # "... and leave everything else alone" only reads as an order, so statements get the comma forms.
            options = _TABLES[style] + (_TABLES["chatter:imperative"] if style == "chatter" and imperative else ())
            wrapper = rng.choice(options)
            question = question or wrapper in _QUESTION_WRAPPERS
            text = wrapper.format(x=text)
    text = " ".join(text.split())
    if rng.random() < _P_CAPITALISE:
        text = text[:1].upper() + text[1:]
    if question and rng.random() < _P_QUESTION_MARK:
        text += "?"
    return text


def rewrite(instruction: str, seed: int) -> str:
    """A paraphrase of the same task, deterministic in ``(instruction, seed)``, never equal to the original.

    The rewrite names no object that the instruction does not (descriptions and name variants of its own objects
    aside). Instructions without a known task structure are only wrapped (politeness, context, chatter).
    """
    rng = _rng(instruction, seed)
    steps = parse_template(instruction)
    original = normalize(instruction)
    for _ in range(_ATTEMPTS):
        if steps is not None:
            core, imperative = _core(rng, steps)
        else:
            # Without a template reading, the wording of the task is the only safe carrier of its meaning.
            core, imperative = original, True
        text = _wrap(rng, core, imperative)
        if normalize(text).rstrip("?") != original:
            return text
    return rng.choice(_TABLES["polite"]).format(x=original)
