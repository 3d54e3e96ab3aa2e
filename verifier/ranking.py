"""C1 and C2 on one route: the cascade's checks against its order, and the scores against their components.

`verifier.properties` holds the catalogue; these are its C1 and C2 checks, written for speed (one
statement per attribute read, what the header says read once per file in `verifier.run_facts`)
and held to the checks as they were by `tests/verifier/test_checks_equivalence.py`.
"""

from __future__ import annotations

import functools
import math

from schema.records import RERANKING_METHODS, WRONG_FIELD_CONTROLS, Candidate, Route
from verifier import grounded, spec
from verifier.run_facts import RunFacts

_fsum = math.fsum
_SCORE_TOLERANCE = spec.SCORE_TOLERANCE


def c1_reasons(route: Route, run: RunFacts) -> list[str]:
    """C1: the checked ranks, the cascade's stop and decision, and each check's reasons against the components."""
    checks, order, method, state, reasons = route.checks, route.order, route.method, route.state, []
    if method in WRONG_FIELD_CONTROLS:
        if checks:
            reasons.append(f"method {method} has no checker but logs {len(checks)} checks")
        task = route.task_signature
        found = spec.wrong_field(task.obj, task.tgt, [(c.y_obj, c.y_tgt) for c in route.candidates], method)
        if state == "authorized" and (found is None or route.authorized_rank != found[0]):
            first = "no candidate" if found is None else f"rank {found[0]}"
            reasons.append(f"{method} authorized rank {route.authorized_rank}; the first wrong field is {first}")
        if state == "rejected" and found is not None and task.obj and task.tgt:
            reasons.append(f"{method} rejected although rank {found[0]} offers a wrong field")
        return reasons
    if method != "town":
        if checks:
            reasons.append(f"method {method} has no checker but logs {len(checks)} checks")
        if route.authorized_rank not in (None, 1):
            reasons.append(f"method {method} authorized rank {route.authorized_rank}, not rank 1")
        return reasons
    n, n_order = len(checks), len(order)
    # Whether a check before the last is eligible (`any(c.eligible for c in checks[:-1])`), and any at all.
    early = eligible = False
    for i, check in enumerate(checks):
        rank = check.rank
        if rank != i + 1:
            reasons.append(f"check {i} inspects rank {rank}; checked ranks must be 1, 2, ... in order")
        elif i >= n_order or check.entry_id != order[i]:
            reasons.append(f"check of rank {rank} names {check.entry_id}, not the entry at that rank")
        if check.eligible != (not check.reasons):
            reasons.append(f"rank {rank} eligible={check.eligible} contradicts its reasons {list(check.reasons)}")
        if check.eligible:
            eligible = True
            early = early or i < n - 1
    if early:
        reasons.append("a candidate was inspected after an eligible one: the cascade must stop at the first")
    if state == "authorized":
        if not checks or not checks[-1].eligible or route.authorized_rank != n:
            reasons.append(f"authorized rank {route.authorized_rank} is not the first eligible checked rank")
        elif route.authorized_entry_id != checks[-1].entry_id:
            reasons.append("authorized_entry_id is not the entry of the eligible check")
    if state == "rejected":
        if eligible:
            reasons.append("rejected route has an eligible check")
        wanted = min(run.max_checks, 2, len(order))
        if len(checks) != wanted:
            reasons.append(f"rejected after {len(checks)} checks; the cascade inspects {wanted}")
    return reasons + _reasons_agree_with_components(route, run)


def _reasons_agree_with_components(route: Route, run: RunFacts) -> list[str]:
    """The checker's logged reasons against what the logged components and signatures imply."""
    checks = route.checks
    grounding_rule = run.grounding_rule()
    if not checks:
        return []
    by_id, task, reasons = {c.entry_id: c for c in route.candidates}, route.task_signature, []
    if grounding_rule:
        instruction, empty_matters, rules = route.instruction, run.empty_matters, run.rules
        for check in checks:
            c = by_id.get(check.entry_id)
            if c is None:
                reasons.append(f"check of rank {check.rank} names {check.entry_id}, which was not retrieved")
            else:
                reasons += grounded.check_problems_under(instruction, check, c, empty_matters, rules)
        return reasons
    strict = run.strict
    for check in checks:
        c = by_id.get(check.entry_id)
        if c is None:
            reasons.append(f"check of rank {check.rank} names {check.entry_id}, which was not retrieved")
            continue
        context = (c.y_obj, spec.canonical_relation(c.context.relation), c.y_tgt)
        expected, open_reason = spec.check_reasons((task.obj, task.rel, task.tgt), route.task.issues, context,
                                                   c.r_obj, c.r_tgt, strict)  # fmt: skip
        logged = [r for r in check.reasons if r != open_reason]
        if logged != expected:
            reasons.append(f"rank {check.rank}: reasons {list(check.reasons)}, the logged task, context and "
                           f"components give {expected}")  # fmt: skip
        if check.eligible and not (c.y_obj and c.y_tgt and c.context.relation):
            reasons.append(f"rank {check.rank} is eligible with an empty context")
        if check.eligible and strict and (c.y_obj, c.y_tgt) != (task.obj, task.tgt):
            reasons.append(f"strict: eligible rank {check.rank}'s context ({c.y_obj} -> {c.y_tgt}) is not the task's")
        if check.eligible and strict and route.task.issues:
            reasons.append(f"strict: eligible rank {check.rank} despite parser issues {list(route.task.issues)}")
    return reasons


def c2_reasons(route: Route, run: RunFacts) -> list[str]:
    """C2: each candidate's rank, parsed context, components and score, and the order they give."""
    reasons: list[str] = []
    task, candidates, order, method = route.task_signature, route.candidates, route.order, route.method
    x_obj, x_tgt = task.obj, task.tgt
    reranking = method in RERANKING_METHODS
    a_clip, a_obj, a_tgt, a_ctx, l_obj, l_tgt, eta = run.coefficients
    ids: list[str] = []
    keys: list[tuple[float, int]] = []
    # Whether the similarities never increase (= equal to themselves sorted descending: no NaN, no infinity),
    # and whether the reranking keys (-(score or 0), clip rank) never decrease (then the stable sort by them
    # keeps the clip-rank order).
    descending = in_key_order = True
    last_similarity, last_key, last_rank = _INFINITY, -_INFINITY, 0
    # (One assignment per statement: a tuple of targets costs more than the attribute reads.)
    for i, c in enumerate(candidates):
        entry_id = c.entry_id
        similarity = c.similarity
        score = c.score
        rank = c.clip_rank
        context = c.context
        y_obj = c.y_obj
        y_tgt = c.y_tgt
        m_obj = c.m_obj
        m_tgt = c.m_tgt
        m_ctx = c.m_ctx
        r_obj = c.r_obj
        r_tgt = c.r_tgt
        ids.append(entry_id)
        parsed, expected = _expected_components(context.object, context.relation, context.target, y_obj, y_tgt,
                                                x_obj, x_tgt)  # fmt: skip
        if rank != i + 1 or parsed[0] != y_obj or parsed[1] != y_tgt or expected != (m_obj, m_tgt, m_ctx, r_obj, r_tgt):
            reasons += _components_reasons(c, i, parsed, expected)
        if score is not None:
            # spec.score, term for term.
            value = _fsum((a_clip * similarity, a_obj * m_obj, a_tgt * m_tgt, a_ctx * m_ctx, l_obj * r_obj,
                           l_tgt * r_tgt, eta * rank))  # fmt: skip
            if abs(value - score) > _SCORE_TOLERANCE:
                reasons.append(f"{entry_id}: logged score {score!r} recomputes to {value!r}")
            if not reranking:
                reasons.append(f"{entry_id}: method {method} does not score, but a score is logged")
        elif reranking:
            reasons.append(f"{entry_id}: method {method} scores, but none is logged")
        if similarity > last_similarity:
            descending = False
        last_similarity = similarity
        if reranking:
            key = -(score or 0.0)
            if key < last_key or (key == last_key and rank < last_rank):
                in_key_order = False
            last_key, last_rank = key, rank
            keys.append((key, rank))
    if not descending:
        reasons.append("candidates are not in descending similarity (clip rank) order")
    logged_order = list(order)
    if reranking:
        # The candidates sorted (stably) by (-(score or 0), clip rank), as entry ids.
        expected_order = ids if in_key_order else [ids[j] for j in sorted(range(len(ids)), key=keys.__getitem__)]
        if logged_order == expected_order:  # (then also a permutation of the candidates)
            return reasons
    elif logged_order == ids:
        return reasons
    if sorted(order) != sorted(ids):
        reasons.append("order is not a permutation of the retrieved candidates")
    elif reranking:
        reasons.append("order is not the candidates sorted by descending score, ties to the lower clip rank")
    else:
        reasons.append(f"method {method} must inspect in clip-rank order")
    return reasons


_INFINITY = float("inf")


@functools.lru_cache(maxsize=1 << 16)
def _expected_components(obj: str, relation: str, target: str, y_obj: str, y_tgt: str, x_obj: str, x_tgt: str
                         ) -> tuple[tuple[str, str], tuple[float, float, float, int, int]]:  # fmt: skip
    """ParseContext of a logged context, and the components the logged parses give (memoised: a
    trace repeats the same memory contexts and task phrases route after route)."""
    parsed_obj, _, parsed_tgt = spec.context_signature(obj, relation, target)
    m_obj, m_tgt = spec.jaccard(x_obj, y_obj), spec.jaccard(x_tgt, y_tgt)
    m_ctx = spec.jaccard(f"{x_obj} -> {x_tgt}", f"{y_obj} -> {y_tgt}")
    return (parsed_obj, parsed_tgt), (m_obj, m_tgt, m_ctx, int(bool(y_obj) and m_obj == 0.0),
                                      int(bool(y_tgt) and m_tgt == 0.0))  # fmt: skip


_COMPONENTS = ("m_obj", "m_tgt", "m_ctx", "r_obj", "r_tgt")


def components_recompute(c: Candidate, i: int, x_obj: str, x_tgt: str) -> list[str]:
    """C2 on candidate `i`'s clip rank, parsed context and components, for the task's parsed object and target."""
    context = c.context
    parsed, expected = _expected_components(context.object, context.relation, context.target, c.y_obj, c.y_tgt,
                                            x_obj, x_tgt)  # fmt: skip
    return _components_reasons(c, i, parsed, expected)


def _components_reasons(c: Candidate, i: int, parsed: tuple[str, str],
                        expected: tuple[float, float, float, int, int]) -> list[str]:  # fmt: skip
    reasons = []
    if c.clip_rank != i + 1:
        reasons.append(f"candidate {i} has clip_rank {c.clip_rank}")
    if (c.y_obj, c.y_tgt) != parsed:
        reasons.append(f"{c.entry_id}: parsed context ({c.y_obj!r}, {c.y_tgt!r}) is not ParseContext of its logged "
                       f"context {parsed!r}")  # fmt: skip
    logged = (c.m_obj, c.m_tgt, c.m_ctx, c.r_obj, c.r_tgt)
    if logged != expected:
        for name, value, want in zip(_COMPONENTS, logged, expected, strict=True):
            if value != want:
                reasons.append(f"{c.entry_id}: {name} is {value!r}, the logged parses give {want!r}")
    return reasons
