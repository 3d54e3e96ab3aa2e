"""The property catalogue: one small object per property, each checking one route at a time.

Each check recomputes what it verifies from the logged inputs and the run header (the Base
prompt from the instruction and the named renderer, hashes from bytes, scores from components
and coefficients, the cascade decision from the checks) and returns the reasons a route breaks
the property, one line each. The file-level properties (S1 structure, I2 episodes) live in
`verifier.scan`, which owns the state that spans records; A1 (signatures) lives in
`verifier.signatures`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

from schema.hashing import sha256_text
from schema.records import RERANKING_METHODS, WRONG_FIELD_CONTROLS, Candidate, Capsule, Route, RunHeader, Signature
from tests.verifier.reference import grounded, spec

RouteCheck = Callable[[Route, RunHeader], list[str]]
CAPSULE_METHODS = RERANKING_METHODS | {"capsule_top1"}


@dataclass(frozen=True)
class Property:
    """A catalogue entry."""

    # Stable id, as in DESIGN.md and docs/properties.md.
    id: str
    # One line: what holding it guarantees.
    title: str
    # The per-route check, or None when the property is checked over records (S1, I2) or on demand (R1, A1).
    check: RouteCheck | None = None


def _h1(route: Route, header: RunHeader) -> list[str]:
    reasons = []
    for field, text, logged in (
        ("base_prompt_sha256", route.base_prompt, route.base_prompt_sha256),
        ("resolved_instruction_sha256", route.resolved_instruction, route.resolved_instruction_sha256),
        ("resolved_prompt_sha256", route.resolved_prompt, route.resolved_prompt_sha256),
    ):
        actual = sha256_text(text)
        if actual != logged:
            reasons.append(f"{field} is {logged[:12]}..., the logged text hashes to {actual[:12]}...")
    return reasons


def _i1(route: Route, header: RunHeader) -> list[str]:
    base = spec.render_prompt(header.renderer, route.instruction)
    reasons = []
    if route.base_prompt != base:
        reasons.append(f"base_prompt is not P(instruction) under renderer {header.renderer}")
    if route.state != "authorized":
        if route.resolved_prompt != base:
            reasons.append(f"{route.state} route's resolved_prompt differs from P(instruction) byte for byte")
        if route.resolved_instruction != route.instruction:
            reasons.append(f"{route.state} route's resolved_instruction differs from the instruction")
        if route.capsule is not None or route.appended_text is not None or route.authorized_rank is not None:
            reasons.append(f"{route.state} route carries a capsule, appended text or authorized rank")
        if route.resolved_signature != route.task_signature or not route.signature_preserved:
            reasons.append(f"{route.state} route's resolved signature or signature_preserved says the task changed")
    return reasons


_BUDGET = ("retrievals", "scores", "checks", "renders", "resolutions")


def _i3(route: Route, header: RunHeader) -> list[str]:
    b, reasons = route.budget, []
    logged = (b.retrievals, b.scores, b.checks, b.renders, b.resolutions)
    expected = (int(route.admitted), sum(c.score is not None for c in route.candidates), len(route.checks),
                int(route.state == "authorized"), 1)  # fmt: skip
    if logged != expected:
        for name, value, want in zip(_BUDGET, logged, expected, strict=True):
            if value != want:
                reasons.append(f"budget.{name} is {value}, the logged route implies {want}")
    # Bounds of retrievals, scores, checks and renders (resolutions has its exact value above).
    limits = (1, header.top_k, min(2, header.max_checks), 1)
    for name, value, limit in zip(_BUDGET, logged, limits, strict=False):
        if value > limit:
            reasons.append(f"budget.{name} is {value}, above the bound {limit}")
    if len(route.candidates) > header.top_k:
        reasons.append(f"{len(route.candidates)} candidates retrieved, K is {header.top_k}")
    if not route.admitted and (route.candidates or route.checks or route.order or route.state != "bypass"):
        reasons.append("route not admitted but did slow-path work or is not in state bypass")
    if route.admitted and route.state == "bypass":
        reasons.append("admitted route in state bypass")
    if route.candidates and (header.memory is None or header.encoder is None):
        missing = " and ".join(n for n, v in (("memory", header.memory), ("encoder", header.encoder)) if v is None)
        reasons.append(f"the route retrieved {len(route.candidates)} candidates, but the run header names no {missing}")
    if header.memory is not None and len(route.candidates) > header.memory.entries:
        reasons.append(f"{len(route.candidates)} candidates from a memory of {header.memory.entries} entries")
    if route.method == "base" and route.admitted:
        reasons.append("method base admitted the slow path")
    elif route.method != "base" and route.admitted != _admits(header, route.label):
        gate = header.admission.gate
        reasons.append(f"admitted={route.admitted}, but gate {gate} gives g={int(not route.admitted)} for label "
                       f"{route.label!r}")  # fmt: skip
    if route.method != header.method:
        reasons.append(f"route method {route.method} differs from the run header's {header.method}")
    return reasons


def _admits(header: RunHeader, label: str | None) -> bool | None:
    """g for a label under the header's gate: always_on admits; task_prior looks up its manifest."""
    if header.admission.gate == "always_on":
        return True
    if label in header.admission.allow:
        return True
    return False if label in header.admission.skip else None


def _c1(route: Route, header: RunHeader) -> list[str]:
    checks, order, reasons = route.checks, route.order, []
    if route.method in WRONG_FIELD_CONTROLS:
        if checks:
            reasons.append(f"method {route.method} has no checker but logs {len(checks)} checks")
        contexts = [(c.y_obj, c.y_tgt) for c in route.candidates]
        found = spec.wrong_field(route.task_signature.obj, route.task_signature.tgt, contexts, route.method)
        if route.state == "authorized" and (found is None or route.authorized_rank != found[0]):
            first = "no candidate" if found is None else f"rank {found[0]}"
            reasons.append(f"{route.method} authorized rank {route.authorized_rank}; the first wrong field is {first}")
        if route.state == "rejected" and found is not None and route.task_signature.obj and route.task_signature.tgt:
            reasons.append(f"{route.method} rejected although rank {found[0]} offers a wrong field")
        return reasons
    if route.method != "town":
        if checks:
            reasons.append(f"method {route.method} has no checker but logs {len(checks)} checks")
        if route.authorized_rank not in (None, 1):
            reasons.append(f"method {route.method} authorized rank {route.authorized_rank}, not rank 1")
        return reasons
    for i, check in enumerate(checks):
        if check.rank != i + 1:
            reasons.append(f"check {i} inspects rank {check.rank}; checked ranks must be 1, 2, ... in order")
        elif i >= len(order) or check.entry_id != order[i]:
            reasons.append(f"check of rank {check.rank} names {check.entry_id}, not the entry at that rank")
        if check.eligible != (not check.reasons):
            reasons.append(f"rank {check.rank} eligible={check.eligible} contradicts its reasons {list(check.reasons)}")
    if any(c.eligible for c in checks[:-1]):
        reasons.append("a candidate was inspected after an eligible one: the cascade must stop at the first")
    if route.state == "authorized":
        if not checks or not checks[-1].eligible or route.authorized_rank != len(checks):
            reasons.append(f"authorized rank {route.authorized_rank} is not the first eligible checked rank")
        elif route.authorized_entry_id != checks[-1].entry_id:
            reasons.append("authorized_entry_id is not the entry of the eligible check")
    if route.state == "rejected":
        if any(c.eligible for c in checks):
            reasons.append("rejected route has an eligible check")
        wanted = min(header.max_checks, 2, len(order))
        if len(checks) != wanted:
            reasons.append(f"rejected after {len(checks)} checks; the cascade inspects {wanted}")
    reasons += _reasons_agree_with_components(route, header)
    return reasons


def _reasons_agree_with_components(route: Route, header: RunHeader) -> list[str]:
    """The checker's logged reasons against what the logged components and signatures imply."""
    by_id, task, reasons = {c.entry_id: c for c in route.candidates}, route.task_signature, []
    grounding_rule = grounded.grounded_strict(header)
    for check in route.checks:
        c = by_id.get(check.entry_id)
        if c is None:
            reasons.append(f"check of rank {check.rank} names {check.entry_id}, which was not retrieved")
            continue
        if grounding_rule:
            reasons += grounded.check_problems(route, check, c, header)
            continue
        context = (c.y_obj, spec.canonical_relation(c.context.relation), c.y_tgt)
        expected, open_reason = spec.check_reasons((task.obj, task.rel, task.tgt), route.task.issues, context,
                                                   c.r_obj, c.r_tgt, header.profile == "strict")  # fmt: skip
        logged = [r for r in check.reasons if r != open_reason]
        if logged != expected:
            reasons.append(f"rank {check.rank}: reasons {list(check.reasons)}, the logged task, context and "
                           f"components give {expected}")  # fmt: skip
        if check.eligible and not (c.y_obj and c.y_tgt and c.context.relation):
            reasons.append(f"rank {check.rank} is eligible with an empty context")
        if check.eligible and header.profile == "strict" and (c.y_obj, c.y_tgt) != (task.obj, task.tgt):
            reasons.append(f"strict: eligible rank {check.rank}'s context ({c.y_obj} -> {c.y_tgt}) is not the task's")
        if check.eligible and header.profile == "strict" and route.task.issues:
            reasons.append(f"strict: eligible rank {check.rank} despite parser issues {list(route.task.issues)}")
    return reasons


def _c2(route: Route, header: RunHeader) -> list[str]:
    reasons, task = [], route.task_signature
    for i, c in enumerate(route.candidates):
        reasons += _components_recompute(c, i, task.obj, task.tgt)
        if c.score is not None:
            value = spec.score(header.coefficients, c.similarity, c.m_obj, c.m_tgt, c.m_ctx, c.r_obj, c.r_tgt,
                               c.clip_rank)  # fmt: skip
            if abs(value - c.score) > spec.SCORE_TOLERANCE:
                reasons.append(f"{c.entry_id}: logged score {c.score!r} recomputes to {value!r}")
        if (c.score is not None) != (route.method in RERANKING_METHODS):
            verb = "does not score, but a score is logged" if c.score is not None else "scores, but none is logged"
            reasons.append(f"{c.entry_id}: method {route.method} {verb}")
    sims = [c.similarity for c in route.candidates]
    if sims != sorted(sims, reverse=True):
        reasons.append("candidates are not in descending similarity (clip rank) order")
    if sorted(route.order) != sorted(c.entry_id for c in route.candidates):
        reasons.append("order is not a permutation of the retrieved candidates")
    elif route.method in RERANKING_METHODS:
        expected = [c.entry_id for c in sorted(route.candidates, key=lambda c: (-(c.score or 0.0), c.clip_rank))]
        if list(route.order) != expected:
            reasons.append("order is not the candidates sorted by descending score, ties to the lower clip rank")
    elif list(route.order) != [c.entry_id for c in route.candidates]:
        reasons.append(f"method {route.method} must inspect in clip-rank order")
    return reasons


@functools.lru_cache(maxsize=1 << 16)
def _expected_components(context: tuple[str, str, str], y: tuple[str, str], x_obj: str, x_tgt: str
                         ) -> tuple[tuple[str, str], tuple[float, float, float, int, int]]:  # fmt: skip
    """ParseContext of a logged context, and the components the logged parses give (memoised: a
    trace repeats the same memory contexts and task phrases route after route)."""
    y_obj, _, y_tgt = spec.context_signature(*context)
    m_obj, m_tgt = spec.jaccard(x_obj, y[0]), spec.jaccard(x_tgt, y[1])
    m_ctx = spec.jaccard(f"{x_obj} -> {x_tgt}", f"{y[0]} -> {y[1]}")
    return (y_obj, y_tgt), (m_obj, m_tgt, m_ctx, int(bool(y[0]) and m_obj == 0.0), int(bool(y[1]) and m_tgt == 0.0))


_COMPONENTS = ("m_obj", "m_tgt", "m_ctx", "r_obj", "r_tgt")


def _components_recompute(c: Candidate, i: int, x_obj: str, x_tgt: str) -> list[str]:
    reasons = []
    if c.clip_rank != i + 1:
        reasons.append(f"candidate {i} has clip_rank {c.clip_rank}")
    parsed, expected = _expected_components((c.context.object, c.context.relation, c.context.target),
                                            (c.y_obj, c.y_tgt), x_obj, x_tgt)  # fmt: skip
    if (c.y_obj, c.y_tgt) != parsed:
        reasons.append(f"{c.entry_id}: parsed context ({c.y_obj!r}, {c.y_tgt!r}) is not ParseContext of its logged "
                       f"context {parsed!r}")  # fmt: skip
    logged = (c.m_obj, c.m_tgt, c.m_ctx, c.r_obj, c.r_tgt)
    if logged != expected:
        for name, value, want in zip(_COMPONENTS, logged, expected, strict=True):
            if value != want:
                reasons.append(f"{c.entry_id}: {name} is {value!r}, the logged parses give {want!r}")
    return reasons


def _c3(route: Route, header: RunHeader) -> list[str]:
    if route.state != "authorized":
        return []
    reasons = []
    if route.signature_preserved != (route.resolved_signature == route.task_signature):
        # Every profile: the flag the audit database counts signature changes by is the logged signatures' verdict.
        reasons.append(f"signature_preserved is {str(route.signature_preserved).lower()}, but the resolved signature "
                       f"{'equals' if route.resolved_signature == route.task_signature else 'differs from'} the "
                       "task's")  # fmt: skip
    if route.resolved_prompt != spec.render_prompt(header.renderer, route.resolved_instruction):
        reasons.append(f"resolved_prompt is not P(resolved_instruction) under renderer {header.renderer}")
    if route.method in ("raw_append", "append_meaningless"):
        if not route.appended_text or route.resolved_instruction != f"{route.instruction} {route.appended_text}":
            reasons.append(f"{route.method}: resolved_instruction is not the instruction, a space and its append")
        elif route.method == "append_meaningless" and not spec.is_meaningless(route.appended_text):
            reasons.append("append_meaningless: the appended text is not made of nonce words")
        return reasons
    cap = route.capsule
    if route.method in WRONG_FIELD_CONTROLS:
        return reasons + _control_capsule(route)
    if route.method not in CAPSULE_METHODS or cap is None:
        return reasons + [f"authorized {route.method} route without a capsule"]
    if not grounded.grounded_strict(header) and cap.text != spec.capsule_text(cap.object, cap.relation, cap.target):
        reasons.append(f"capsule text {cap.text!r} does not match the template for its logged fields")
    if route.resolved_instruction != cap.text:
        reasons.append("resolved_instruction is not the capsule text")
    chosen = next((c for c in route.candidates if c.entry_id == route.authorized_entry_id), None)
    if chosen is None:
        return reasons + [f"authorized entry {route.authorized_entry_id} was not retrieved"]
    if grounded.grounded_strict(header):
        return reasons + grounded.capsule_problems(route, header, chosen) + (
            _capsule_signature(cap) if cap.form != "template" else [])
    if route.grounding is not None:
        reasons.append("a grounding is logged, but the run's checker is not the strict grounding rule")
    task = route.task_signature
    fields = (cap.object, cap.relation, cap.target)
    if cap.relation not in spec.RELATION_ALIASES:
        reasons.append(f"capsule relation {cap.relation!r} is not a canonical relation")
    if cap.fields_from == "task":
        if fields != (task.obj, task.rel, task.tgt):
            reasons.append("capsule says its fields come from the task parse, but they differ from it")
    elif fields != spec.context_signature(chosen.context.object, chosen.context.relation, chosen.context.target):
        reasons.append(f"capsule fields {fields} are not the accepted context's object, relation and target")
    reasons += _capsule_signature(cap)
    if header.profile == "strict" and route.method == "town" and cap.fields_from != "task":
        reasons.append("strict: capsule fields must come from the task's own parse")
    return reasons


def _capsule_signature(cap: Capsule) -> list[str]:
    """sig(capsule text) is the capsule's own fields, when no field holds a relation phrase of its own and
    none runs across the relation (honest "on" + "top of cabinet" parses to target "cabinet")."""
    if (spec.mentions_relation(cap.object) or spec.mentions_relation(cap.target)
            or spec.relation_crosses(cap.object, cap.relation, cap.target)):
        return []  # "put the bowl on the left ..." may parse otherwise; the verifier does not guess how
    logged = (cap.signature.obj, cap.signature.rel, cap.signature.tgt)
    if logged != (cap.object, cap.relation, cap.target):
        return [f"capsule signature {logged} is not its own fields {(cap.object, cap.relation, cap.target)}"]
    return []


def _control_capsule(route: Route) -> list[str]:
    """A wrong-field control: the task's own fields with exactly the object (or target) replaced."""
    cap, task, reasons = route.capsule, route.task_signature, []
    if cap is None:
        return [f"authorized {route.method} route without a capsule"]
    if cap.fields_from != "control":
        reasons.append(f"{route.method}: capsule fields_from is {cap.fields_from!r}, expected 'control'")
    if cap.text != spec.capsule_text(cap.object, cap.relation, cap.target) or route.resolved_instruction != cap.text:
        reasons.append("capsule text or resolved_instruction does not match the template for its logged fields")
    reasons += _capsule_signature(cap)
    contexts = [(c.y_obj, c.y_tgt) for c in route.candidates]
    found = spec.wrong_field(task.obj, task.tgt, contexts, route.method)
    wrong = found[1] if found else "?"
    expected = (wrong, task.rel, task.tgt) if route.method == "capsule_wrong_object" else (task.obj, task.rel, wrong)
    if (cap.object, cap.relation, cap.target) != expected:
        reasons.append(f"{route.method}: capsule fields {(cap.object, cap.relation, cap.target)} are not {expected}")
    return reasons


def w1_reasons(route: Route, header: RunHeader) -> list[str]:
    """Signature changes and memory text in the prompt; warnings unless the run is strict `town`."""
    if route.state != "authorized":
        return []
    reasons = []
    if route.capsule is not None and grounded.grounded_strict(header):
        # The grounding certificate replaces the signature test: the capsule's content is the instruction's.
        if route.capsule.signature != route.resolved_signature:
            reasons.append("capsule signature differs from the logged resolved signature")
        found = grounded.certificate_reasons(route, route.capsule, header)
        reasons += [f"authorized capsule is not grounded in the instruction (changes the task): {r}" for r in found]
        if leaked := grounded.leaked_units(route):
            reasons.append(f"prompt carries words not in the instruction: {', '.join(leaked[:6])}")
        return reasons
    if route.resolved_signature != route.task_signature or not route.signature_preserved:
        old, new = _sig(route.task_signature), _sig(route.resolved_signature)
        reasons.append(f"authorized prompt changes the task signature ({old} -> {new})")
    if route.capsule is not None and route.capsule.signature != route.resolved_signature:
        reasons.append("capsule signature differs from the logged resolved signature")
    leaked = sorted(spec.word_set(route.resolved_instruction) - spec.word_set(route.instruction) - spec.CAPSULE_WORDS)
    if leaked:
        reasons.append(f"prompt carries words not in the instruction: {', '.join(leaked[:6])}")
    return reasons


def _sig(s: Signature, width: int = 40) -> str:
    text = f"{s.obj}|{s.rel}|{s.tgt}"
    return text if len(text) <= width else text[: width - 3] + "..."


def w1_is_violation(header: RunHeader) -> bool:
    """W1 is a violation under strict `town` (the contract forbids it), a warning otherwise."""
    return header.profile == "strict" and header.method == "town"


CATALOGUE: tuple[Property, ...] = (
    Property("S1", "every message validates; one run header; compatible version; nothing removed, duplicated, added"),
    Property("S2", "one view: the summary indexes exactly the data section; no record the catalogue does not know"),
    Property("H1", "every logged SHA-256 equals the hash of the logged bytes", _h1),
    Property("I1", "a route that is not authorized runs P(l) byte for byte, with u* = l", _i1),
    Property("I2", "one route per episode, fixed before the first step; every action from the frozen policy"),
    Property("I3", "at most 1 retrieval, K scores, 2 checks, 1 render; exactly 1 resolution; counters agree", _i3),
    Property("C1", "checked ranks are a prefix of (1, 2); authorized = first eligible; rejected = none eligible", _c1),
    Property("C2", "scores recompute from components and coefficients; order is the sorted scores", _c2),
    Property("C3", "an authorized prompt has its method's form (the capsule template) and p* = P(u*)", _c3),
    Property("W1", "no authorized route changes the task signature or carries memory text (strict: violation)",
             w1_reasons),  # fmt: skip
    Property("R1", "re-running the interface from the header reproduces every route (--recompute)"),
    Property("A1", "the trace is signed by a trusted key over exactly its bytes (--trusted-key)"),
)
BY_ID = {p.id: p for p in CATALOGUE}
