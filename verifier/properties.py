"""The property catalogue: one small object per property, each checking one route at a time.

Each check recomputes what it verifies from the logged inputs and the run header (the Base
prompt from the instruction and the named renderer, hashes from bytes, scores from components
and coefficients, the cascade decision from the checks) and returns the reasons a route breaks
the property, one line each. The file-level properties (S1 structure, I2 episodes) live in
`verifier.scan`, which owns the state that spans records; A1 (signatures) lives in
`verifier.signatures`.

`route_findings` runs every per-route check on one route, as `verifier.scan` does on each route
it reads: what the checks read of the run header is taken once per header (`RunFacts`), and what two
checks share (the grounding certificate of C3 and W1) once per route. Each catalogue entry's own
check gives the same reasons as its part of `route_findings` (`tests/verifier/test_checks_equivalence.py`
holds both to the checks as they were before they were written for speed).
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Callable
from dataclasses import dataclass

from schema.records import RERANKING_METHODS, WRONG_FIELD_CONTROLS, Capsule, Route, RunHeader, Signature
from verifier import grounded, ranking, spec
from verifier.run_facts import RunFacts, run_facts

RouteCheck = Callable[[Route, RunHeader], list[str]]
# A route's findings from the per-route properties: (property id, reason, warning).
Finding = tuple[str, str, bool]
CAPSULE_METHODS = RERANKING_METHODS | {"capsule_top1"}
_sha256 = hashlib.sha256


@dataclass(frozen=True)
class Property:
    """A catalogue entry."""

    # Stable id, as in DESIGN.md and docs/properties.md.
    id: str
    # One line: what holding it guarantees.
    title: str
    # The per-route check, or None when the property is checked over records (S1, I2) or on demand (R1, A1).
    check: RouteCheck | None = None


_HASHED = ("base_prompt_sha256", "resolved_instruction_sha256", "resolved_prompt_sha256")


def _h1(route: Route, header: RunHeader) -> list[str]:
    return _h1_reasons(route)


def _h1_reasons(route: Route) -> list[str]:
    base, instruction, prompt = route.base_prompt, route.resolved_instruction, route.resolved_prompt
    # sha256_text: SHA-256 of the UTF-8 bytes (a lone surrogate raises, base prompt first); equal texts, equal hashes.
    base_hash = _sha256(base.encode("utf-8")).hexdigest()
    instruction_hash = _sha256(instruction.encode("utf-8")).hexdigest()
    prompt_hash = base_hash if prompt == base else (
        instruction_hash if prompt == instruction else _sha256(prompt.encode("utf-8")).hexdigest())  # fmt: skip
    logged = (route.base_prompt_sha256, route.resolved_instruction_sha256, route.resolved_prompt_sha256)
    if logged == (base_hash, instruction_hash, prompt_hash):
        return []
    reasons = []
    for field, actual, logged_hash in zip(_HASHED, (base_hash, instruction_hash, prompt_hash), logged, strict=True):
        if actual != logged_hash:
            reasons.append(f"{field} is {logged_hash[:12]}..., the logged text hashes to {actual[:12]}...")
    return reasons


def _i1(route: Route, header: RunHeader) -> list[str]:
    return _i1_reasons(route, run_facts(header))


def _i1_reasons(route: Route, run: RunFacts) -> list[str]:
    base = spec.render_prompt(run.renderer, route.instruction)
    reasons = []
    if route.base_prompt != base:
        reasons.append(f"base_prompt is not P(instruction) under renderer {run.renderer}")
    state = route.state
    if state != "authorized":
        if route.resolved_prompt != base:
            reasons.append(f"{state} route's resolved_prompt differs from P(instruction) byte for byte")
        if route.resolved_instruction != route.instruction:
            reasons.append(f"{state} route's resolved_instruction differs from the instruction")
        if route.capsule is not None or route.appended_text is not None or route.authorized_rank is not None:
            reasons.append(f"{state} route carries a capsule, appended text or authorized rank")
        if route.resolved_signature != route.task_signature or not route.signature_preserved:
            reasons.append(f"{state} route's resolved signature or signature_preserved says the task changed")
    return reasons


_BUDGET = ("retrievals", "scores", "checks", "renders", "resolutions")


def _i3(route: Route, header: RunHeader) -> list[str]:
    return _i3_reasons(route, run_facts(header))


def _i3_reasons(route: Route, run: RunFacts) -> list[str]:
    b = route.budget
    candidates = route.candidates
    checks = route.checks
    admitted = route.admitted
    state = route.state
    reasons = []
    retrievals = b.retrievals
    scores = b.scores
    n_checks = b.checks
    renders = b.renders
    n = len(candidates)
    if (retrievals != int(admitted) or scores != n - [c.score for c in candidates].count(None)
            or n_checks != len(checks) or renders != int(state == "authorized") or b.resolutions != 1):  # fmt: skip
        logged = (retrievals, scores, n_checks, renders, b.resolutions)
        expected = (int(admitted), n - [c.score for c in candidates].count(None), len(checks),
                    int(state == "authorized"), 1)  # fmt: skip
        for name, value, want in zip(_BUDGET, logged, expected, strict=True):
            if value != want:
                reasons.append(f"budget.{name} is {value}, the logged route implies {want}")
    # Bounds of retrievals, scores, checks and renders (resolutions has its exact value above).
    top_k = run.top_k
    if retrievals > 1 or scores > top_k or n_checks > run.check_bound or renders > 1:
        bounds = (1, top_k, run.check_bound, 1)
        for name, value, limit in zip(_BUDGET[:4], (retrievals, scores, n_checks, renders), bounds, strict=True):
            if value > limit:
                reasons.append(f"budget.{name} is {value}, above the bound {limit}")
    if n > top_k:
        reasons.append(f"{n} candidates retrieved, K is {top_k}")
    if not admitted and (candidates or checks or route.order or state != "bypass"):
        reasons.append("route not admitted but did slow-path work or is not in state bypass")
    if admitted and state == "bypass":
        reasons.append("admitted route in state bypass")
    memory = run.memory
    if candidates and (memory is None or run.encoder is None):
        missing = " and ".join(name for name, v in (("memory", memory), ("encoder", run.encoder)) if v is None)
        reasons.append(f"the route retrieved {n} candidates, but the run header names no {missing}")
    if memory is not None and n > memory.entries:
        reasons.append(f"{n} candidates from a memory of {memory.entries} entries")
    method = route.method
    if method == "base":
        if admitted:
            reasons.append("method base admitted the slow path")
    elif admitted != run.admits(route.label):
        reasons.append(f"admitted={admitted}, but gate {run.gate} gives g={int(not admitted)} for label "
                       f"{route.label!r}")  # fmt: skip
    if method != run.method:
        reasons.append(f"route method {method} differs from the run header's {run.method}")
    return reasons


def _c1(route: Route, header: RunHeader) -> list[str]:
    return ranking.c1_reasons(route, run_facts(header))


def _c2(route: Route, header: RunHeader) -> list[str]:
    return ranking.c2_reasons(route, run_facts(header))


# C2 on one candidate (`tests/verifier/test_spec_agrees.py` checks it against town_core's components).
_components_recompute = ranking.components_recompute


class _Certificate:
    """`grounded.certificate_reasons` of one route's capsule, computed once for C3 and W1 (it reads only them)."""

    __slots__ = ("route", "header", "reasons")

    def __init__(self, route: Route, header: RunHeader) -> None:
        self.route, self.header = route, header
        self.reasons: list[str] | None = None

    def __call__(self) -> list[str]:
        if self.reasons is None:
            assert self.route.capsule is not None
            self.reasons = grounded.certificate_reasons(self.route, self.route.capsule, self.header)
        return self.reasons


def _c3(route: Route, header: RunHeader) -> list[str]:
    return _c3_reasons(route, run_facts(header), _Certificate(route, header))


def _c3_reasons(route: Route, run: RunFacts, certificate: _Certificate) -> list[str]:
    if route.state != "authorized":
        return []
    reasons = []
    method, resolved = route.method, route.resolved_instruction
    if route.signature_preserved != (route.resolved_signature == route.task_signature):
        # Every profile: the flag the audit database counts signature changes by is the logged signatures' verdict.
        reasons.append(f"signature_preserved is {str(route.signature_preserved).lower()}, but the resolved signature "
                       f"{'equals' if route.resolved_signature == route.task_signature else 'differs from'} the "
                       "task's")  # fmt: skip
    if route.resolved_prompt != spec.render_prompt(run.renderer, resolved):
        reasons.append(f"resolved_prompt is not P(resolved_instruction) under renderer {run.renderer}")
    if method in ("raw_append", "append_meaningless"):
        if not route.appended_text or resolved != f"{route.instruction} {route.appended_text}":
            reasons.append(f"{method}: resolved_instruction is not the instruction, a space and its append")
        elif method == "append_meaningless" and not spec.is_meaningless(route.appended_text):
            reasons.append("append_meaningless: the appended text is not made of nonce words")
        return reasons
    cap = route.capsule
    if method in WRONG_FIELD_CONTROLS:
        return reasons + _control_capsule(route)
    if method not in CAPSULE_METHODS or cap is None:
        return reasons + [f"authorized {method} route without a capsule"]
    grounding_rule = run.grounding_rule()
    if not grounding_rule and cap.text != spec.capsule_text(cap.object, cap.relation, cap.target):
        reasons.append(f"capsule text {cap.text!r} does not match the template for its logged fields")
    if resolved != cap.text:
        reasons.append("resolved_instruction is not the capsule text")
    chosen_id = route.authorized_entry_id
    chosen = None
    for c in route.candidates:  # the first candidate of that id
        if c.entry_id == chosen_id:
            chosen = c
            break
    if chosen is None:
        return reasons + [f"authorized entry {chosen_id} was not retrieved"]
    if grounding_rule:
        return reasons + grounded.capsule_problems(route, run.header, chosen, certificate()) + (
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
    if run.strict and method == "town" and cap.fields_from != "task":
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
    return _w1_reasons(route, run_facts(header), _Certificate(route, header))


def _w1_reasons(route: Route, run: RunFacts, certificate: _Certificate) -> list[str]:
    if route.state != "authorized":
        return []
    reasons = []
    capsule = route.capsule
    if capsule is not None and run.grounding_rule():
        # The grounding certificate replaces the signature test: the capsule's content is the instruction's.
        if capsule.signature != route.resolved_signature:
            reasons.append("capsule signature differs from the logged resolved signature")
        found = certificate()
        reasons += [f"authorized capsule is not grounded in the instruction (changes the task): {r}" for r in found]
        if leaked := grounded.leaked_units(route):
            reasons.append(f"prompt carries words not in the instruction: {', '.join(leaked[:6])}")
        return reasons
    if route.resolved_signature != route.task_signature or not route.signature_preserved:
        old, new = _sig(route.task_signature), _sig(route.resolved_signature)
        reasons.append(f"authorized prompt changes the task signature ({old} -> {new})")
    if capsule is not None and capsule.signature != route.resolved_signature:
        reasons.append("capsule signature differs from the logged resolved signature")
    leaked = sorted(_word_set(route.resolved_instruction) - _word_set(route.instruction) - spec.CAPSULE_WORDS)
    if leaked:
        reasons.append(f"prompt carries words not in the instruction: {', '.join(leaked[:6])}")
    return reasons


@functools.lru_cache(maxsize=1 << 16)
def _word_set(text: str) -> frozenset[str]:
    """`spec.word_set`, memoised (a pure function of the text)."""
    return frozenset(spec.word_set(text))


def _sig(s: Signature, width: int = 40) -> str:
    text = f"{s.obj}|{s.rel}|{s.tgt}"
    return text if len(text) <= width else text[: width - 3] + "..."


def w1_is_violation(header: RunHeader) -> bool:
    """W1 is a violation under strict `town` (the contract forbids it), a warning otherwise."""
    return header.profile == "strict" and header.method == "town"


def route_findings(route: Route, header: RunHeader) -> list[Finding]:
    """Every per-route property's findings on one route, in catalogue order: (property id, reason, warning).

    The same as each catalogue check in turn (W1's findings are warnings unless `w1_is_violation`),
    in one call: the header is read once per file, the capsule's certificate once per route.
    """
    run = run_facts(header)
    certificate = _Certificate(route, header)
    # In catalogue order (a check that raises does so before the ones after it run).
    h1, i1, i3, c1, c2 = _h1_reasons(route), _i1_reasons(route, run), _i3_reasons(route, run), \
        ranking.c1_reasons(route, run), ranking.c2_reasons(route, run)  # fmt: skip
    c3, w1 = _c3_reasons(route, run, certificate), _w1_reasons(route, run, certificate)
    if not (h1 or i1 or i3 or c1 or c2 or c3 or w1):
        return []
    found: list[Finding] = []
    for property_id, reasons in (("H1", h1), ("I1", i1), ("I3", i3), ("C1", c1), ("C2", c2), ("C3", c3)):
        found += [(property_id, reason, False) for reason in reasons]
    warning = run.w1_warning
    return found + [("W1", reason, warning) for reason in w1]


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
# The catalogue's per-route properties, in order: what `route_findings` checks.
ROUTE_PROPERTIES = tuple(p.id for p in CATALOGUE if p.check is not None)
assert ROUTE_PROPERTIES == ("H1", "I1", "I3", "C1", "C2", "C3", "W1"), "route_findings lists them in this order"
