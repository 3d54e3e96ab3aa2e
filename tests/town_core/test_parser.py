"""Tables for ParseTask, ParseContext, sig and the relation-alias map."""

from __future__ import annotations

import pytest

from schema.records import ContextFields, Signature
from town_core.parser import parse_context, parse_task, signature
from town_core.text import canonical_relation, jaccard, normalize, phrase

CLEAN = [
    ("Place the black bowl on the plate.", ("black bowl", "on", "plate"), "place"),
    ("put the bowl on top of the cabinet", ("bowl", "on", "cabinet"), "place"),
    ("pick up the alphabet soup and place it in the basket", ("alphabet soup", "in", "basket"), "pick_place"),
    ("Pick the ketchup up and put it into the basket", ("ketchup", "in", "basket"), "pick_place"),
    ("Could you put the tomato sauce in the basket for me", ("tomato sauce", "in", "basket"), "place"),
    ("Grab the cream cheese and set it down inside the basket please", ("cream cheese", "in", "basket"), "pick_place"),
    ("pick up the book and place it in the back compartment of the caddy",
     ("book", "in", "back compartment of caddy"), "pick_place"),
    ("put the white bowl to the right of the plate", ("white bowl", "to the right of", "plate"), "place"),
    ("PUT   THE  MOKA POT ONTO THE STOVE!!", ("moka pot", "on", "stove"), "place"),
]  # fmt: skip


@pytest.mark.parametrize(("text", "sig", "template"), CLEAN, ids=[c[0][:40] for c in CLEAN])
def test_clean_pick_and_place(text: str, sig: tuple[str, str, str], template: str) -> None:
    parse = parse_task(text)
    assert (parse.obj, parse.rel, parse.tgt) == sig
    assert parse.template == template
    assert parse.issues == ()


UNREPRESENTABLE = [
    ("two tasks", "put the white mug on the left plate and put the yellow and white mug on the right plate",
     "multi_task"),
    ("task then articulation", "put the black bowl in the bottom drawer of the cabinet and close it", "multi_task"),
    ("drawer", "put the black bowl in the top drawer of the cabinet", "articulated"),
    ("appliance", "put the yellow and white mug in the microwave", "articulated"),
    ("articulation only", "open the top drawer of the cabinet", "not_pick_place"),
    ("switch", "turn on the stove", "not_pick_place"),
    ("location clause", "pick up the black bowl next to the ramekin and place it on the plate", "object_clause"),
    ("relative clause", "put the black bowl thats on the cookie box onto the plate", "object_clause"),
    ("two relations", "put the black bowl thats on the cookie box onto the plate", "ambiguous_relation"),
    ("chatter after target", "pick up the butter and place it in the basket We need it for lunch", "target_clause"),
    ("sequencing after target", "pick up the orange juice and place it in the basket first", "target_clause"),
    ("negation", "put the ketchup in the basket but dont touch the milk", "negation"),
    ("two objects", "put both the alphabet soup and the tomato sauce in the basket", "multi_object"),
    ("pronoun object", "The milk is out  could you pick it up and place it in the basket", "pronoun_object"),
    ("clause in prefix", "once the milk is in the basket put the bowl on the plate", "prefix_clause"),
    ("no relation", "move the bowl to the plate", "no_template"),
    ("empty", "   ", "empty"),
]  # fmt: skip


@pytest.mark.parametrize(("text", "issue"), [u[1:] for u in UNREPRESENTABLE], ids=[u[0] for u in UNREPRESENTABLE])
def test_parser_names_what_the_capsule_cannot_represent(text: str, issue: str) -> None:
    assert issue in parse_task(text).issues


def test_fallback_keeps_paper_behaviour_on_unmatched_strings() -> None:
    parse = parse_task("ensure the ketchup ends up in the basket")
    assert parse.template == "fallback"
    assert (parse.rel, parse.tgt) == ("in", "basket")
    assert "no_template" in parse.issues


ALIASES = [
    ("on", "on"), ("onto", "on"), ("on top of", "on"), ("atop", "on"), ("upon", "on"),
    ("in", "in"), ("into", "in"), ("inside", "in"), ("within", "in"),
    ("under", "under"), ("beneath", "under"), ("next to", "next to"), ("beside", "next to"),
    ("to the left of", "to the left of"), ("in front of", "in front of"), ("towards", ""), ("", ""),
]  # fmt: skip


@pytest.mark.parametrize(("phrase_", "canonical"), ALIASES, ids=[a[0] or "<empty>" for a in ALIASES])
def test_relation_alias_map(phrase_: str, canonical: str) -> None:
    assert canonical_relation(phrase_) == canonical


def test_normalisation_drops_case_punctuation_apostrophes_and_articles() -> None:
    assert normalize("  The Black-Bowl, that's   ON it! ") == "the black bowl thats on it"
    assert phrase("The black bowl") == "black bowl"
    assert phrase("a plate") == "plate"


def test_signature_equal_across_surface_variants() -> None:
    assert signature("Put the black bowl onto the plate.") == signature("place a black bowl on top of the plate")
    assert signature("put the black bowl on the plate") != signature("put the black bowl in the plate")


def test_parse_context_normalises_and_rejects_unknown_relations() -> None:
    assert parse_context(ContextFields(object="The Black Bowl", relation="onto", target="Plate")) == Signature(
        obj="black bowl", rel="on", tgt="plate"
    )
    assert parse_context(ContextFields(object="bowl", relation="towards", target="plate")).rel == ""


@pytest.mark.parametrize(
    ("a", "b", "expected"),
    [("black bowl", "black bowl", 1.0), ("black bowl", "bowl", 0.5), ("bowl", "plate", 0.0), ("", "", 0.0),
     ("black bowl -> plate", "bowl -> plate", 0.75)],
)  # fmt: skip
def test_token_set_jaccard(a: str, b: str, expected: float) -> None:
    assert jaccard(a, b) == expected
