"""Tables for the reference policy's grammar: templates, the openvla-oft wrapper, keyword fallback, fingerprint."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from replay.policy.grammar import (
    GRAMMAR_VERSION,
    Plan,
    find_mentions,
    grammar_fingerprint,
    parse_command,
    unwrap_prompt,
)
from replay.sim.instructions import ALIASES, VOCABULARY, Location, ObjectRef, PickPlace, normalize

LIBERO_TASKS = Path(__file__).resolve().parents[2] / "town_core" / "data" / "libero_tasks.jsonl"
SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")


def ref(name: str, kind: str | None = None, *anchors: str, side: str | None = None) -> ObjectRef:
    """An ObjectRef, with a Location when ``kind`` is given."""
    return ObjectRef(name, Location(kind, anchors) if kind is not None else None, side)


def bowl_at(kind: str, *anchors: str) -> Plan:
    """The spatial suite's plan: the located black bowl onto the plate."""
    return Plan((PickPlace(ref("black bowl", kind, *anchors), "on", ref("plate")),), "template")


def one(obj: str, relation: str, target: str, mode: str = "template") -> Plan:
    """A one-step plan without location or side."""
    return Plan((PickPlace(ref(obj), relation, ref(target)),), mode)


def into_basket(*objs: str) -> Plan:
    """Each object into the basket, in order."""
    return Plan(tuple(PickPlace(ref(o), "in", ref("basket")) for o in objs), "template")


GROCERIES = ("alphabet soup", "cream cheese", "tomato sauce", "butter", "ketchup", "milk", "orange juice",
             "chocolate pudding", "bbq sauce", "salad dressing")  # fmt: skip

TASKS: list[tuple[str, Plan]] = [
    ("pick up the black bowl between the plate and the ramekin and place it on the plate",
     bowl_at("between", "plate", "ramekin")),
    ("pick up the black bowl from table center and place it on the plate", bowl_at("table_center")),
    ("pick up the black bowl next to the cookie box and place it on the plate", bowl_at("next_to", "cookie box")),
    ("pick up the black bowl next to the plate and place it on the plate", bowl_at("next_to", "plate")),
    ("pick up the black bowl next to the ramekin and place it on the plate", bowl_at("next_to", "ramekin")),
    ("pick up the black bowl on the cookie box and place it on the plate", bowl_at("on", "cookie box")),
    ("pick up the black bowl on the ramekin and place it on the plate", bowl_at("on", "ramekin")),
    *((f"pick up the {x} and place it in the basket", one(x, "in", "basket")) for x in GROCERIES),
    ("put the bowl on the plate", one("black bowl", "on", "plate")),
    ("put the bowl on the stove", one("black bowl", "on", "stove")),
    ("put the bowl on top of the cabinet", one("black bowl", "on", "wooden cabinet")),
    ("put the cream cheese in the bowl", one("cream cheese", "in", "black bowl")),
    ("put the wine bottle on top of the cabinet", one("wine bottle", "on", "wooden cabinet")),
    ("put both the alphabet soup and the cream cheese box in the basket", into_basket("alphabet soup", "cream cheese")),
    ("put both the alphabet soup and the tomato sauce in the basket", into_basket("alphabet soup", "tomato sauce")),
    ("put both the cream cheese box and the butter in the basket", into_basket("cream cheese", "butter")),
    ("put the white mug on the left plate and put the yellow and white mug on the right plate",
     Plan((PickPlace(ref("white mug"), "on", ref("plate", side="left")),
           PickPlace(ref("yellow and white mug"), "on", ref("plate", side="right"))), "template")),
]  # fmt: skip


@pytest.mark.parametrize(("text", "plan"), TASKS, ids=[t[:60] for t, _ in TASKS])
def test_every_sim_task_parses_in_template_mode(text: str, plan: Plan) -> None:
    assert parse_command(text) == plan


CAPSULES = [
    ("put the black bowl on the plate", one("black bowl", "on", "plate")),
    ("put the alphabet soup in the basket", one("alphabet soup", "in", "basket")),
    ("put the bowl on top of the cabinet", one("black bowl", "on", "wooden cabinet")),
    ("put the ketchup into the basket", one("ketchup", "in", "basket")),
    ("put the milk onto the plate", one("milk", "on", "plate")),
    ("pick up the butter and place it onto the plate", one("butter", "on", "plate")),
    ("put the white mug on the left plate", Plan((PickPlace(ref("white mug"), "on", ref("plate", side="left")),),
                                                  "template")),
    ("  Put the   MILK in the basket. ", one("milk", "in", "basket")),
    ("put the white mug on the plate and put the milk in the basket",
     Plan((PickPlace(ref("white mug"), "on", ref("plate")), PickPlace(ref("milk"), "in", ref("basket"))), "template")),
]  # fmt: skip


@pytest.mark.parametrize(("text", "plan"), CAPSULES, ids=[t for t, _ in CAPSULES])
def test_capsule_forms(text: str, plan: Plan) -> None:
    assert parse_command(text) == plan


def test_normalisation_does_only_what_it_promises() -> None:
    assert normalize("  Put\tthe  Bowl\non the plate.  ") == "put the bowl on the plate"
    assert normalize("put the bowl on the plate..") == "put the bowl on the plate."
    # Punctuation other than one trailing full stop stays, so the template no longer matches.
    for text in ("put the bowl on the plate!", "put the bowl, on the plate", "put the bowl on the plate.."):
        plan = parse_command(text)
        assert plan is not None and plan.mode == "keywords"


def wrap_openvla_oft(instruction: str) -> str:
    """The openvla-oft renderer's prompt for an instruction."""
    return f"In: What action should the robot take to {instruction.lower()}?\nOut:"


@pytest.mark.parametrize(("text", "plan"), TASKS, ids=[t[:60] for t, _ in TASKS])
def test_openvla_oft_round_trip(text: str, plan: Plan) -> None:
    unwrapped = unwrap_prompt(wrap_openvla_oft(text.upper()), "openvla-oft")
    assert unwrapped == text
    assert parse_command(unwrapped) == plan


@pytest.mark.parametrize(
    "prompt",
    [
        "put the bowl on the plate",
        "In: What action should the robot take to put the bowl on the plate?",
        "In: What action should the robot take to put the bowl on the plate\nOut:",
        "In: what action should the robot take to put the bowl on the plate?\nOut:",
        " In: What action should the robot take to put the bowl on the plate?\nOut:",
        "In: What should the robot do to put the bowl on the plate?\nOut:",
        "",
    ],
)
def test_wrong_wrapper_is_none(prompt: str) -> None:
    assert unwrap_prompt(prompt, "openvla-oft") is None


@pytest.mark.parametrize("renderer", ["pi05", "identity"])
def test_plain_renderers_pass_the_prompt_through(renderer: str) -> None:
    prompt = "Put the bowl on the plate"
    assert unwrap_prompt(prompt, renderer) == prompt
    wrapped = wrap_openvla_oft(prompt)
    assert unwrap_prompt(wrapped, renderer) == wrapped


def test_unknown_renderer_is_an_error() -> None:
    with pytest.raises(ValueError, match="renderer"):
        unwrap_prompt("put the bowl on the plate", "octo")


KEYWORDS: list[tuple[str, Plan | None]] = [
    ("could you put the ketchup in the basket for me", one("ketchup", "in", "basket", "keywords")),
    ("please grab the milk and drop it into the basket, thanks", one("milk", "in", "basket", "keywords")),
    ("move the bowl over to the stove", one("black bowl", "on", "stove", "keywords")),
    ("Could you put the cream cheese box in the basket?", one("cream cheese", "in", "basket", "keywords")),
    ("the yellow and white mug goes on the plate", one("yellow and white mug", "on", "plate", "keywords")),
    ("place the black bowl on the plate carefully", one("black bowl", "on", "plate", "keywords")),
    ("stack the plate on the bowl", one("plate", "on", "black bowl", "keywords")),
    ("set the wine bottle atop the left plate",
     Plan((PickPlace(ref("wine bottle"), "on", ref("plate", side="left")),), "keywords")),
    # A location clause is not recovered: its anchor counts as a third mention.
    ("grab the black bowl next to the ramekin and place it on the plate", None),
    ("put the ketchup in the basket and don't touch the milk", None),
    ("put the ketchup in the basket", one("ketchup", "in", "basket")),
    ("drop the ketchup in the ketchup", None),
    ("move the left plate onto the right plate", None),
    ("put the ketchup somewhere nice", None),
    ("tidy up the table", None),
    ("put the moka pot on the stove", None),
    ("put the wooden cabinet bowl in the basket", None),
    ("pick up the cream cheeseburger and place it in the basket", None),
]  # fmt: skip


@pytest.mark.parametrize(("text", "plan"), KEYWORDS, ids=[t for t, _ in KEYWORDS])
def test_keyword_fallback(text: str, plan: Plan | None) -> None:
    assert parse_command(text) == plan


def test_mentions_take_the_longest_name_first() -> None:
    mentions = find_mentions("the yellow and white mug and the white mug by the cream cheese box and the bowl")
    assert [m.name for m in mentions] == ["yellow and white mug", "white mug", "cream cheese", "black bowl"]


ODD_INPUTS = [
    "",
    "   ",
    "\n\t",
    ".",
    "x" * 10_000,
    "put the milk in the basket " * 400,
    "put the " + "black bowl " * 2_000 + "on the plate",
    "pút thé mïlk ïn thé bäsket",
    "ケチャップをバスケットに入れて",
    "put the milk\u00a0in the basket",
    "put the milk in the basket 🍼",
    "\x00put the milk in the basket",
    "PUT THE İSTANBUL ON THE PLATE",
]


@pytest.mark.parametrize("text", ODD_INPUTS, ids=range(len(ODD_INPUTS)))
def test_odd_inputs_never_raise(text: str) -> None:
    plan = parse_command(text)
    assert plan is None or (isinstance(plan, Plan) and plan.mode in ("template", "keywords"))


def test_vocabulary_limits_names_and_aliases() -> None:
    small = ("ketchup", "basket", "plate")
    assert parse_command("put the ketchup in the basket", small) == one("ketchup", "in", "basket")
    assert parse_command("put the milk in the basket", small) is None
    # "bowl" is an alias of "black bowl" only while "black bowl" is in the vocabulary.
    assert parse_command("put the bowl on the plate", small) is None
    assert parse_command("pick up the black bowl from table center and place it on the plate", small) is None
    assert parse_command("put the ketchup on the left plate", list(small)) == Plan(
        (PickPlace(ref("ketchup"), "on", ref("plate", side="left")),), "template"
    )


def test_fingerprint_is_stable_and_tracks_the_vocabulary() -> None:
    fingerprint = grammar_fingerprint()
    assert re.fullmatch(r"[0-9a-f]{64}", fingerprint)
    assert grammar_fingerprint() == fingerprint
    assert grammar_fingerprint(VOCABULARY) == fingerprint
    assert grammar_fingerprint(tuple(reversed(VOCABULARY))) == fingerprint
    assert grammar_fingerprint(VOCABULARY[:-1]) != fingerprint
    assert grammar_fingerprint((*VOCABULARY, "moka pot")) != fingerprint
    assert GRAMMAR_VERSION and set(ALIASES.values()) <= set(VOCABULARY)


# Words the templates themselves use; a LIBERO instruction whose other words are all vocabulary names is in scope.
TEMPLATE_WORDS = frozenset(
    {"pick", "up", "the", "and", "place", "it", "on", "in", "put", "both", "top", "of", "into", "onto", "between",
     "next", "to", "from", "table", "center", "left", "right"}
)  # fmt: skip
SIDES = ("left", "right")


def objects_all_in_vocabulary(instruction: str) -> bool:
    """True when every word is a template word or part of a name, and every "the" introduces a known name."""
    surfaces = sorted((*VOCABULARY, *ALIASES), key=len, reverse=True)
    text = instruction
    for surface in surfaces:
        text = re.sub(rf"(?<!\w){re.escape(surface)}(?!\w)", " OBJ ", text)
    words = text.split()
    if not all(word == "OBJ" or word in TEMPLATE_WORDS for word in words):
        return False
    for index, word in enumerate(words):
        if word == "the":
            after = words[index + 1 : index + 3]
            if not (after[:1] == ["OBJ"] or (len(after) == 2 and after[0] in SIDES and after[1] == "OBJ")):
                return False
    return True


def libero_originals() -> list[dict[str, object]]:
    """The LIBERO original tasks of the four evaluation suites (MIT, bundled with town_core)."""
    rows = [json.loads(line) for line in LIBERO_TASKS.read_text(encoding="utf-8").splitlines() if line.strip()]
    return [row for row in rows if row["suite"] in SUITES]


IN_SCOPE = [row for row in libero_originals() if objects_all_in_vocabulary(str(row["instruction"]))]

# LIBERO object ids whose stem differs from the vocabulary name.
GOAL_IDS = {"white mug": "porcelain_mug", "yellow and white mug": "white_yellow_mug"}


def test_libero_scope_covers_the_sim_tasks() -> None:
    in_scope = {row["instruction"] for row in IN_SCOPE}
    assert {text for text, _ in TASKS} <= in_scope
    # Out of scope: a drawer, the rack, "to the right of", and objects the sim does not have.
    assert len(IN_SCOPE) == 28


@pytest.mark.parametrize("row", IN_SCOPE, ids=[str(row["task"])[:60] for row in IN_SCOPE])
def test_libero_originals_parse_in_template_mode(row: dict[str, object]) -> None:
    plan = parse_command(str(row["instruction"]))
    assert plan is not None and plan.mode == "template"
    goal = row["goal"]
    assert isinstance(goal, list) and len(goal) == len(plan.steps)
    for step, (_, obj_id, target_id) in zip(plan.steps, goal, strict=True):
        for name, object_id in ((step.obj.name, obj_id), (step.target.name, target_id)):
            assert GOAL_IDS.get(name, name.replace(" ", "_")) in object_id
