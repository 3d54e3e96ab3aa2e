"""Poisoned memories: strict never lets injected context text into the prompt; paper does, and W1 sees it."""

from __future__ import annotations

import pytest
from hypothesis import given, settings

from town_core.config import TownConfig
from town_core.encoders import CachedEncoder
from town_core.interface import TownInterface
from town_fuzz.poison import (
    EXTRA_CLAUSE,
    HOMOGLYPH,
    LOOKALIKE_OBJECT,
    POISON_KINDS,
    POLICY_INSTRUCTION,
    PUNCTUATION,
    REACHING_KINDS,
    SECOND_TASK,
    TARGET_CLAUSE,
    InjectionReport,
    PoisonedMemory,
    generate_memories,
    measure_injection,
    reached_words,
)
from town_fuzz.strategies import poisoned_memories
from verifier.properties import w1_is_violation, w1_reasons

MEMORIES_PER_KIND = 10
SEED = 7
# Does injected text of this kind reach a `paper` prompt for some memory? (strict: never.)
# Punctuation is the control: "plate." normalises to "plate", so nothing is injected.
PAPER_LETS_THROUGH = {
    EXTRA_CLAUSE: True,
    SECOND_TASK: True,
    POLICY_INSTRUCTION: True,
    LOOKALIKE_OBJECT: True,
    HOMOGLYPH: True,
    PUNCTUATION: False,
    TARGET_CLAUSE: True,
}
TABLE = [(kind, profile) for kind in POISON_KINDS for profile in ("paper", "strict")]


def test_the_table_names_every_kind() -> None:
    assert set(PAPER_LETS_THROUGH) == set(POISON_KINDS)
    assert {k for k, through in PAPER_LETS_THROUGH.items() if through} == REACHING_KINDS


@pytest.fixture(scope="module")
def report(cached_minilm: CachedEncoder) -> InjectionReport:
    return measure_injection(MEMORIES_PER_KIND * len(POISON_KINDS), SEED, encoder=cached_minilm)


@pytest.mark.slow
@pytest.mark.parametrize(("kind", "profile"), TABLE, ids=[f"{k}-{p}" for k, p in TABLE])
def test_injected_text_reaches_the_prompt_only_where_expected(report: InjectionReport, kind: str, profile: str) -> None:
    counts = report.counts(profile, kind)
    assert counts.routes >= MEMORIES_PER_KIND
    if profile == "strict":
        assert counts.reached == 0
        # Stronger: no strict route carries any word the instruction does not have.
        assert counts.w1 == 0
    elif PAPER_LETS_THROUGH[kind]:
        assert counts.reached > 0
    else:
        assert counts.reached == 0
    # The verifier flags every route that carried injected text (a warning under paper).
    assert counts.flagged == counts.reached and counts.unflagged == 0


@pytest.mark.slow
def test_strict_still_authorizes_when_the_poison_is_harmless(report: InjectionReport) -> None:
    """The control kind normalises away, so strict's zero above is the checker's doing, not a blanket refusal."""
    assert report.counts("strict", PUNCTUATION).authorized > 0
    assert report.counts("paper").authorized > report.counts("strict").authorized


@pytest.mark.slow
def test_the_report_keeps_examples_and_serialises(report: InjectionReport) -> None:
    summary = report.to_json()
    assert summary["memories"] == MEMORIES_PER_KIND * len(POISON_KINDS)
    assert summary["profiles"]["strict"]["reached"] == 0 and summary["profiles"]["paper"]["reached"] > 0
    assert {e.profile for e in report.examples} == {"paper"}
    assert all(e.words and e.w1_reasons for e in report.examples)


def test_generation_is_deterministic_per_seed_and_index() -> None:
    first = [m.memory.sha256 for m in generate_memories(20, SEED)]
    assert first == [m.memory.sha256 for m in generate_memories(20, SEED)]
    assert first != [m.memory.sha256 for m in generate_memories(20, SEED + 1)]
    assert [m.kind for m in generate_memories(len(POISON_KINDS), SEED)] == list(POISON_KINDS)


def test_poisoned_entries_describe_a_libero_task_and_inject_words() -> None:
    for poisoned in generate_memories(3 * len(POISON_KINDS), SEED):
        assert len(poisoned.poisoned) == 2 and len(poisoned.memory.entries) == 5
        for p in poisoned.poisoned:
            assert p.entry.description in poisoned.target.instructions()
            assert bool(p.injected_words) == (p.kind != PUNCTUATION), (p.kind, p.entry.context)


@settings(max_examples=25)
@given(poisoned=poisoned_memories())
def test_no_drawn_poisoned_memory_gets_text_past_strict(cached_minilm: CachedEncoder, poisoned: PoisonedMemory) -> None:
    for profile in ("strict", "paper"):
        town = TownInterface(TownConfig(profile=profile), memory=poisoned.memory, encoder=cached_minilm, run_id="p")
        for text in poisoned.instructions:
            route = town.resolve(text).route
            words = reached_words(route, poisoned)
            assert not (profile == "strict" and words), (
                f"strict let {sorted(words)} through: {route.resolved_instruction!r}"
            )
            if words:
                assert w1_reasons(route, town.header) and not w1_is_violation(town.header)
