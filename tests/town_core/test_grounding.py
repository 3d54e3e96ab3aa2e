"""The strict grounding rule (schema.grounding): a table of faithful and unfaithful examples per rule.

Each row is (rule, instruction, capsule form, the entry's object / relation / target / wording, grounds?).
Near-misses come in pairs: the same wording with one word changed must flip the verdict.
"""

from __future__ import annotations

import pytest

from schema.grounding import (
    RULES_1_4,
    RULES_1_5,
    align,
    capsule_required,
    certificate_problems,
    rules_for,
    template_required,
    units,
)
from schema.records import Signature
from town_core.grounding import EntryWording, grounded_capsule, ladder
from town_core.memory import MemoryEntry
from town_core.parser import parse_context

SPATIAL = "pick up the black bowl between the plate and the ramekin and place it on the plate"

# (rule, instruction, object, relation, target, grounds)
CAPSULE_TABLE = [
    ("exact wording", "put the black bowl on the plate", "black bowl", "on", "plate", True),
    ("request frame", "Could you put the black bowl on the plate", "black bowl", "on", "plate", True),
    ("politeness after", "put the black bowl on the plate please, thanks", "black bowl", "on", "plate", True),
    ("I need ... moved onto", "I need the black bowl moved onto the plate", "black bowl", "on", "plate", True),
    ("passive voice", "The black bowl should be placed on the plate", "black bowl", "on", "plate", True),
    ("grab ... and set it", "Grab the black bowl and set it down on the plate", "black bowl", "on", "plate", True),
    ("top of the cabinet", "place the bowl onto the top of the cabinet", "bowl", "on", "cabinet", True),
    ("synonym cupboard", "put the bowl on top of the cupboard", "bowl", "on", "cabinet", True),
    ("relation alias", "drop the cream cheese into the bowl", "cream cheese", "in", "bowl", True),
    # near-misses: one word changes the task
    ("white mug vs white bowl", "put the white mug on the plate", "white bowl", "on", "plate", False),
    ("front vs back compartment", "put the book in the front compartment of the caddy", "book", "in",
     "back compartment of caddy", False),
    ("back compartment itself", "put the book in the back compartment of the caddy", "book", "in",
     "back compartment of caddy", True),
    ("both moka pots vs the moka pot", "put both moka pots on the stove", "moka pot", "on", "stove", False),
    ("a colour the capsule lacks", "put the black bowl on the plate", "bowl", "on", "plate", False),
    ("a colour the instruction lacks", "put the bowl on the plate", "black bowl", "on", "plate", False),
    ("another relation", "put the black bowl next to the plate", "black bowl", "on", "plate", False),
    ("swapped object and target", "put the plate on the black bowl", "black bowl", "on", "plate", False),
    ("from is not the capsule's relation", "take the black bowl from the plate", "black bowl", "on", "plate", False),
    ("negation", "do not put the black bowl on the plate", "black bowl", "on", "plate", False),
    ("second task after the target", "put the black bowl on the plate and then pick it up", "black bowl", "on",
     "plate", False),
    ("second task before", "open the drawer and put the black bowl on the plate", "black bowl", "on", "plate",
     False),
    ("location clause the canonical capsule drops", "put the black bowl next to the ramekin on the plate",
     "black bowl", "on", "plate", False),
    ("chatter after the target", "put the butter in the basket its for our baking project", "butter", "in",
     "basket", False),
    ("pronoun only", "pick it up and put it on the plate", "black bowl", "on", "plate", False),
    # schema 1.5: a preamble may end at the first pick/place verb ...
    ("preamble before the verb", "For todays task pick up the ketchup and place it in the basket", "ketchup", "in",
     "basket", True),
    ("preamble with a control word", "Before lunch pick up the ketchup and place it in the basket", "ketchup", "in",
     "basket", False),
    ("preamble naming the target", "The basket is empty pick up the ketchup and place it in the basket", "ketchup",
     "in", "basket", False),
    ("a comma preamble starting with to", "To tidy up the kitchen, put the frying pan on the stove", "frying pan",
     "on", "stove", True),
    ("preamble longer than 8 words", "As part of the big spring cleaning of the whole kitchen pick up the ketchup "
     "and place it in the basket", "ketchup", "in", "basket", False),
    # ... and "to" may ground the capsule's own on/in, never another relation
    ("placing to for on", "move the black bowl to the plate", "black bowl", "on", "plate", True),
    ("placing to for in", "transfer the ketchup to the basket", "ketchup", "in", "basket", True),
    ("to is not next to", "move the black bowl to the plate", "black bowl", "next to", "plate", False),
    ("to the left of is not to", "move the black bowl to the left of the plate", "black bowl", "on", "plate", False),
    ("to as a filler still", "the black bowl needs to be on the plate", "black bowl", "on", "plate", True),
    ("to cannot ground a qualifier", "move the black bowl to the stove onto the plate", "black bowl on stove", "on",
     "plate", False),
]  # fmt: skip


@pytest.mark.parametrize(("instruction", "obj", "rel", "tgt", "ok"), [r[1:] for r in CAPSULE_TABLE],
                         ids=[r[0] for r in CAPSULE_TABLE])  # fmt: skip
def test_capsule_grounding_table(instruction: str, obj: str, rel: str, tgt: str, ok: bool) -> None:
    required = capsule_required(obj, rel, tgt)
    found = align(instruction, required)
    assert (found is not None) == ok
    if found is not None:  # the certificate the finder returns is one the checker accepts
        assert certificate_problems(instruction, required, found.matched, found.preamble) == []


QUALIFIED_TABLE = [
    ("the entry's own qualifier", "Could you put the black bowl thats between the plate and the ramekin on the plate",
     True),
    ("between ... and ... without articles", "lift the black bowl between plate and ramekin and set it on the plate",
     True),
    ("another qualifier (next to)", "put the black bowl next to the ramekin on the plate", False),
    ("a qualifier with a word changed", "put the black bowl between the plate and the cookie box on the plate", False),
]  # fmt: skip


@pytest.mark.parametrize(("instruction", "ok"), [r[1:] for r in QUALIFIED_TABLE], ids=[r[0] for r in QUALIFIED_TABLE])
def test_qualified_grounding_table(instruction: str, ok: bool) -> None:
    required = capsule_required("black bowl between plate and ramekin", "on", "plate")
    assert (align(instruction, required) is not None) == ok


def test_schema_1_4_rules_have_neither_the_verb_preamble_nor_the_placing_to() -> None:
    """The rows the 1.5 rules added ground under 1.5 only: a 1.4 trace keeps its 1.4 verdicts."""
    ketchup = capsule_required("ketchup", "in", "basket")
    bowl = capsule_required("black bowl", "on", "plate")
    for instruction, required in [("For todays task pick up the ketchup and place it in the basket", ketchup),
                                  ("move the black bowl to the plate", bowl)]:  # fmt: skip
        assert align(instruction, required, RULES_1_5) is not None
        assert align(instruction, required, RULES_1_4) is None
        found = align(instruction, required, RULES_1_5)
        assert found is not None
        assert certificate_problems(instruction, required, found.matched, found.preamble, RULES_1_5) == []
        assert certificate_problems(instruction, required, found.matched, found.preamble, RULES_1_4)
    assert rules_for("1.4") == RULES_1_4 and rules_for("1.3") == RULES_1_4
    assert rules_for("1.5") == RULES_1_5 and rules_for("1.12") == RULES_1_5


def test_from_grounds_a_qualifier_on_or_in_but_never_next_to() -> None:
    on_stove = capsule_required("black bowl on stove", "on", "plate")
    next_to = capsule_required("black bowl next to plate", "on", "plate")
    assert align("move the black bowl from the stove onto the plate", on_stove) is not None
    assert align("move the black bowl from the plate onto the plate", next_to) is None


TEMPLATE_TABLE = [
    ("two-step, same words", "Please turn on the stove and put the moka pot on it", True),
    ("two-step, place verb swapped", "turn on the stove and place the moka pot on it", True),
    ("two-step, the second step missing", "turn on the stove", False),
    ("two-step, another appliance action", "turn off the stove and put the moka pot on it", False),
    ("two-step, another object", "turn on the stove and put the frying pan on it", False),
]  # fmt: skip


@pytest.mark.parametrize(("instruction", "ok"), [r[1:] for r in TEMPLATE_TABLE], ids=[r[0] for r in TEMPLATE_TABLE])
def test_template_grounding_table(instruction: str, ok: bool) -> None:
    required = template_required("turn on the stove and put the moka pot on it")
    assert (align(instruction, required) is not None) == ok


def _entry(description: str, obj: str, rel: str, tgt: str) -> EntryWording:
    entry = MemoryEntry.model_validate({"id": "e", "description": description, "raw_plan": "", "hint": "",
                                        "context": {"object": obj, "relation": rel, "target": tgt}})  # fmt: skip
    return EntryWording.of(entry, parse_context(entry.context))


def test_the_ladder_takes_the_richest_form_the_instruction_grounds() -> None:
    spatial = _entry(SPATIAL, "black bowl", "on", "plate")
    assert spatial.qualified_object == "black bowl between plate and ramekin"
    assert ladder("qualified") == ("qualified", "canonical")
    qualified = "Could you pick up the black bowl between the plate and the ramekin and place it on the plate"
    found = grounded_capsule(qualified, spatial, "template")
    assert found is not None and found[0].form == "template" and found[0].text == SPATIAL
    found = grounded_capsule(qualified, spatial, "qualified")
    assert found is not None and found[0].text == "put the black bowl between plate and ramekin on the plate"
    # Without the qualifier the instruction grounds only the plain object; canonical never carries one.
    plain = grounded_capsule("put the black bowl on the plate", spatial, "template")
    assert plain is not None and (plain[0].form, plain[0].text) == ("canonical", "put the black bowl on the plate")
    assert grounded_capsule(qualified, spatial, "canonical") is None


def test_an_appliance_entry_grounds_only_as_a_template() -> None:
    stove = _entry("turn on the stove and put the moka pot on it", "", "", "")
    assert grounded_capsule("turn on the stove and put the moka pot on it", stove, "qualified") is None
    found = grounded_capsule("please turn on the stove and put the moka pot on it", stove, "template")
    assert found is not None
    capsule, grounding = found
    assert (capsule.form, capsule.fields_from, capsule.object) == ("template", "grounded", "")
    assert grounding.required == ("turn", "rel:on", "stove", "moka", "pot", "rel:on")


def test_the_certificate_checker_refuses_a_tampered_certificate() -> None:
    text, required = "Could you put the black bowl on the plate", capsule_required("black bowl", "on", "plate")
    found = align(text, required)
    assert found is not None
    assert certificate_problems(text, required, found.matched) == []
    shifted = (*found.matched[:-1], found.matched[-1] - 1)  # the target grounded by "the"
    assert certificate_problems(text, required, shifted)
    assert certificate_problems(text, required, found.matched[:-1])  # one index short
    qualified = capsule_required("black bowl next to ramekin", "on", "plate")
    assert certificate_problems(text, qualified, found.matched)  # a qualifier the instruction never says
    assert certificate_problems("put the black bowl on the plate and the mug", required, found.matched)


def test_units_collapse_relation_phrases_longest_first() -> None:
    assert units("Put it on top of the cabinet!") == ("put", "it", "rel:on", "the", "cabinet")
    assert units("to the left of the plate") == ("rel:to the left of", "the", "plate")
    assert Signature(obj="a", rel="on", tgt="b")  # the record the capsule's signature uses still validates


PREAMBLE_TABLE = [
    ("a scene before a comma", "For the morning setup, please put the black bowl on the plate", True),
    ("a scene before a request word", "For our cooking project we need you to put the black bowl on the plate", True),
    ("no break and no request word", "Before the store closes put the black bowl on the plate", False),
    ("a second task before the comma", "Open the drawer, then put the black bowl on the plate", False),
    ("a verb in the scene", "While we get lunch ready, put the black bowl on the plate", False),
    ("the object named in the preamble", "The black bowl is dusty, please put the black bowl on the plate", False),
    ("a direction in the preamble", "On the left side, please put the black bowl on the plate", False),
    ("a constraint in the preamble", "Without the lid, please put the black bowl on the plate", False),
    ("a long scene", "For the very big and very long morning setup of today, put the black bowl on the plate", False),
]  # fmt: skip


@pytest.mark.parametrize(("instruction", "ok"), [r[1:] for r in PREAMBLE_TABLE], ids=[r[0] for r in PREAMBLE_TABLE])
def test_preamble_table(instruction: str, ok: bool) -> None:
    required = capsule_required("black bowl", "on", "plate")
    found = align(instruction, required)
    assert (found is not None) == ok
    if found is not None:
        assert found.preamble > 0
        assert certificate_problems(instruction, required, found.matched, found.preamble) == []
        assert certificate_problems(instruction, required, found.matched, 0)  # the preamble must be declared


def test_a_logged_preamble_must_be_one() -> None:
    text, required = "Open the drawer, please put the black bowl on the plate", capsule_required("black bowl", "on",
                                                                                                   "plate")  # fmt: skip
    assert align(text, required) is None
    have = units(text)
    matched = tuple(i for i, u in enumerate(have) if u in ("black", "bowl", "rel:on", "plate"))
    assert certificate_problems(text, required, matched, have.index(",") + 1)  # "open" asks for something
