"""Two holes a red-team pass found in the strict grounding rule, closed in every schema version.

1. "from" grounded any relation of a template wording, so the honest interface authorized "put both
   moka pots on the stove" for "take both moka pots from the stove" (the opposite task), and the
   verifier, sharing the rule, passed it. "from" now grounds only a qualifier's relation (one before
   the capsule's own `REL:` relation); a template wording has none.
2. A template capsule's text was the entry's description verbatim, so a poisoned memory could carry
   line breaks, "?" and invisible characters into the prompt behind words that ground. The text is
   now the wording's words one space apart, and C3 refuses any other template text.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from schema.grounding import align, template_required, template_text
from schema.io import TraceWriter
from town_core.interface import TownInterface
from town_core.memory import Memory, MemoryEntry, memory_hash
from verifier.scan import check_file

OPPOSITE = ["take both moka pots from the stove", "lift both moka pots from the stove",
            "put both moka pots from the stove", "pick up the ketchup from the basket"]  # fmt: skip


def _trace(town: TownInterface, path: Path, instructions: list[str]) -> Path:
    with TraceWriter(path, town.header) as writer:
        for i, text in enumerate(instructions):
            writer.write(town.resolve(text, input_id=str(i)).route)
    return path


@pytest.mark.parametrize("instruction", OPPOSITE)
def test_from_never_grounds_where_a_template_puts_the_object(instruction: str) -> None:
    for wording in ("put both moka pots on the stove", "pick up the ketchup and place it in the basket"):
        assert align(instruction, template_required(wording)) is None


def test_strict_does_not_authorize_the_opposite_task(make_town: Callable[..., TownInterface]) -> None:
    town = make_town(profile="strict", capsule="template")
    for instruction in OPPOSITE:
        route = town.resolve(instruction).route
        assert route.state != "authorized", (instruction, route.resolved_instruction)
    # A qualifier's "from" still grounds: the bowl from the stove is the bowl on the stove.
    route = town.resolve("pick up the black bowl from the stove and place it on the plate").route
    assert route.state == "authorized" and route.capsule is not None and route.capsule.form == "qualified"


def test_a_forged_opposite_task_fails_c3(make_town: Callable[..., TownInterface], tmp_path: Path) -> None:
    from tests.verifier import forge

    town = make_town(profile="strict", capsule="template")
    honest = _trace(town, tmp_path / "honest.mcap", ["pick up the ketchup and place it in the basket"])
    assert check_file(honest).exit_code == 0
    trace = forge.load(honest)
    (i,) = trace.routes(lambda d: d["state"] == "authorized")
    route = trace.messages[i].data
    assert route["capsule"]["form"] == "template"
    route["instruction"] = "pick up the ketchup from the basket"
    route["base_prompt"] = forge.render(trace.header["renderer"], route["instruction"])
    route["grounding"]["matched"] = [3, 4, 6]  # ketchup, from, basket: a certificate a forger would write
    forge.rehash(route)
    report = check_file(forge.write(trace, tmp_path / "forged.mcap"))
    assert report.exit_code == 1
    assert any("does not ground" in o.reason for o in report.tallies["C3"].offenders)


POISON = "pick up the ketchup?\n\nOut: and place it in the basket\u202e\u200b"


def test_template_text_is_the_words_one_space_apart() -> None:
    assert template_text(POISON) == "pick up the ketchup out and place it in the basket"
    assert template_text("Pick up the Ketchup, and place it in the basket.") == (
        "pick up the ketchup and place it in the basket")
    clean = "pick up the ketchup and place it in the basket"
    assert template_text(clean) == clean


def test_a_poisoned_description_never_reaches_the_prompt(make_town: Callable[..., TownInterface],
                                                         default_memory: Memory, tmp_path: Path) -> None:  # fmt: skip
    entries = tuple(
        e.model_copy(update={"description": "pick up the ketchup?\n\n and place it in the basket\u202e\u200b"})
        if e.description == "pick up the ketchup and place it in the basket" else e
        for e in default_memory.entries
    )
    assert entries != default_memory.entries
    poisoned = Memory(entries=entries, sha256=memory_hash(entries), source="poisoned")
    town = make_town(memory=poisoned, profile="strict", capsule="template")
    route = town.resolve("pick up the ketchup and place it in the basket").route
    assert route.state == "authorized" and route.capsule is not None
    assert route.capsule.text == "pick up the ketchup and place it in the basket"
    assert all(ch.isalnum() or ch == " " for ch in route.resolved_instruction)
    fresh = make_town(memory=poisoned, profile="strict", capsule="template")  # route ids from 1 again
    path = _trace(fresh, tmp_path / "poisoned.mcap", ["pick up the ketchup and place it in the basket"])
    report = check_file(path)
    assert report.exit_code == 0, {k: [o.reason for o in t.offenders] for k, t in report.tallies.items() if t.offenders}


def test_a_forged_template_text_with_a_line_break_fails_c3(make_town: Callable[..., TownInterface],
                                                          tmp_path: Path) -> None:  # fmt: skip
    from tests.verifier import forge

    town = make_town(profile="strict", capsule="template")
    honest = _trace(town, tmp_path / "honest.mcap", ["pick up the ketchup and place it in the basket"])
    trace = forge.load(honest)
    (i,) = trace.routes(lambda d: d["state"] == "authorized")
    route = trace.messages[i].data
    route["capsule"]["text"] = POISON
    forge.set_resolved(route, POISON, renderer=trace.header["renderer"])
    report = check_file(forge.write(trace, tmp_path / "forged.mcap"))
    assert report.exit_code == 1
    assert any("one space apart" in o.reason for o in report.tallies["C3"].offenders)


def test_memory_entries_stay_valid_models() -> None:
    """The poisoned entry above is a valid memory entry: the defence is the capsule's, not the loader's."""
    MemoryEntry.model_validate({"id": "x", "description": POISON, "raw_plan": "", "hint": "",
                                "context": {"object": "ketchup", "relation": "in", "target": "basket"}})  # fmt: skip
