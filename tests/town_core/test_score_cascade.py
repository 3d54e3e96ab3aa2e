"""The compatibility score on hand-computed cases, the rerank tie rule, the checker and the cascade."""

from __future__ import annotations

import pytest

from schema.records import Coefficients, Signature, TaskParse
from town_core.cascade import check_reasons, run_cascade
from town_core.score import components, rerank, score

TASK = Signature(obj="black bowl", rel="on", tgt="plate")
PARSE = TaskParse(obj="black bowl", rel="on", tgt="plate", template="place", issues=())
K = Coefficients()


def test_paper_coefficients_are_the_defaults() -> None:
    assert (K.alpha_clip, K.alpha_obj, K.alpha_tgt, K.alpha_ctx, K.lambda_obj, K.lambda_tgt, K.eta) == (
        1, 2, 1.5, 0.8, 0.6, 0.4, 0.01
    )


def test_score_hand_computed_partial_match() -> None:
    c = components(TASK, Signature(obj="bowl", rel="on", tgt="stove"), s_clip=0.8, clip_rank=2)
    # m_obj = |{bowl}|/|{black, bowl}|; m_ctx = |{bowl, ->}|/|{black, bowl, ->, plate, stove}|
    assert (c.m_obj, c.m_tgt, c.m_ctx, c.r_obj, c.r_tgt) == (0.5, 0.0, 0.4, 0, 1)
    assert score(c, K) == pytest.approx(0.8 + 2 * 0.5 + 0.8 * 0.4 - 0.4 - 0.01 * 2)


def test_score_hand_computed_exact_and_disjoint() -> None:
    exact = components(TASK, TASK, s_clip=0.9, clip_rank=1)
    assert score(exact, K) == pytest.approx(0.9 + 2 + 1.5 + 0.8 - 0.01)
    disjoint = components(TASK, Signature(obj="ketchup", rel="in", tgt="basket"), s_clip=0.5, clip_rank=5)
    assert (disjoint.r_obj, disjoint.r_tgt, disjoint.m_ctx) == (1, 1, 1 / 6)
    assert score(disjoint, K) == pytest.approx(0.5 + 0.8 / 6 - 0.6 - 0.4 - 0.05)


def test_empty_context_fields_are_not_penalised() -> None:
    c = components(TASK, Signature(obj="", rel="", tgt=""), s_clip=0.7, clip_rank=1)
    assert (c.r_obj, c.r_tgt) == (0, 0)


def test_rerank_sorts_by_score_and_breaks_ties_by_clip_rank() -> None:
    assert rerank([(1.0, 1), (3.0, 2), (2.0, 3)]) == [1, 2, 0]
    assert rerank([(2.0, 3), (2.0, 1), (2.0, 2)]) == [1, 2, 0]


def _reasons(table: dict[str, tuple[str, ...]]):  # type: ignore[no-untyped-def]
    seen: list[str] = []

    def reasons_of(entry_id: str) -> tuple[str, ...]:
        seen.append(entry_id)
        return table[entry_id]

    return reasons_of, seen


def test_cascade_stops_at_first_eligible_rank() -> None:
    reasons_of, seen = _reasons({"a": (), "b": (), "c": ()})
    checks, chosen = run_cascade(["a", "b", "c"], reasons_of, max_checks=2)
    assert chosen == 1 and seen == ["a"] and len(checks) == 1


def test_cascade_inspects_rank_two_only_after_rank_one_is_rejected() -> None:
    reasons_of, seen = _reasons({"a": ("object_conflict",), "b": (), "c": ()})
    checks, chosen = run_cascade(["a", "b", "c"], reasons_of, max_checks=2)
    assert chosen == 2 and seen == ["a", "b"]
    assert [c.eligible for c in checks] == [False, True]


def test_cascade_never_makes_a_third_check() -> None:
    reasons_of, seen = _reasons({"a": ("x",), "b": ("y",), "c": ()})
    checks, chosen = run_cascade(["a", "b", "c"], reasons_of, max_checks=2)
    assert chosen is None and seen == ["a", "b"] and len(checks) == 2


def test_checker_paper_reasons() -> None:
    conflict = components(TASK, Signature(obj="ketchup", rel="in", tgt="plate"), 0.5, 1)
    assert check_reasons(PARSE, TASK, Signature(obj="ketchup", rel="in", tgt="plate"), conflict, "paper") == (
        "object_conflict",
    )
    empty = components(TASK, Signature(obj="", rel="", tgt=""), 0.5, 1)
    assert check_reasons(PARSE, TASK, Signature(obj="", rel="", tgt=""), empty, "paper") == ("empty_context",)


def test_strict_requires_the_context_to_be_the_task() -> None:
    partial = Signature(obj="bowl", rel="on", tgt="plate")
    c = components(TASK, partial, 0.9, 1)
    assert check_reasons(PARSE, TASK, partial, c, "paper", None) == ()
    assert check_reasons(PARSE, TASK, partial, c, "strict", TASK) == ("signature_mismatch",)
    assert check_reasons(PARSE, TASK, TASK, components(TASK, TASK, 0.9, 1), "strict", TASK) == ()


def test_strict_fails_closed_on_parser_issues_and_unstable_capsules() -> None:
    flagged = TaskParse(obj="black bowl", rel="on", tgt="plate", template="place", issues=("object_clause",))
    c = components(TASK, TASK, 0.9, 1)
    assert check_reasons(flagged, TASK, TASK, c, "strict", TASK) == ("task:object_clause",)
    other = Signature(obj="black", rel="on", tgt="plate")
    assert check_reasons(PARSE, TASK, TASK, c, "strict", other) == ("capsule_signature_mismatch",)
