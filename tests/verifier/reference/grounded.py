"""The strict profile's grounding rule (schema 1.4 and later), as the verifier checks it on each route.

A strict `town` route of schema 1.4 or later authorizes a capsule only with a grounding certificate: the
capsule's required units and, for each, the instruction unit that grounds it (`schema.grounding`).
The verifier checks the certificate, not how it was found, so a route that logs a grounding that
does not cover its capsule's fields, or a capsule that asserts a qualifier or task wording the
instruction does not say, fails C3 (and W1). Which capsule a rejected candidate *would* have had
needs the memory entry's own wording, which the route does not carry: that is R1's to recompute.
Each trace is checked under the grounding rules of its own schema version (`schema.grounding.rules_for`).
"""

from __future__ import annotations

from schema.grounding import (
    MAIN_REL_UNIT,
    REL_UNIT,
    SOURCE_WORDS,
    SYNONYMS,
    Rules,
    align,
    capsule_required,
    certificate_problems,
    content,
    rules_for,
    template_consistent,
    template_required,
    template_text,
    units,
)
from schema.records import CAPSULE_FORMS, Candidate, Capsule, Check, Route, RunHeader
from tests.verifier.reference import spec

UNGROUNDED = "ungrounded"


def grounded_strict(header: RunHeader) -> bool:
    """Whether the run's strict checker is the grounding rule (strict `town`, schema 1.4 and later)."""
    major, _, minor = header.schema_version.partition(".")
    newer = (int(major), int(minor or 0)) >= (1, 4) if major.isdigit() and (minor or "0").isdigit() else False
    return header.profile == "strict" and header.method == "town" and newer


def allowed_forms(header: RunHeader) -> tuple[str, ...]:
    """The capsule forms a route of this run may authorize (the configured form and the plainer ones)."""
    return CAPSULE_FORMS[CAPSULE_FORMS.index(header.capsule_form) :]


def expected_reasons(candidate: Candidate, header: RunHeader) -> list[str]:
    """The strict checker's determined reasons for `candidate`, in its order ("ungrounded" is open)."""
    reasons = []
    relation = spec.canonical_relation(candidate.context.relation)
    if header.capsule_form != "template" and not (candidate.y_obj and candidate.y_tgt and relation):
        reasons.append("empty_context")
    if candidate.r_obj:
        reasons.append("object_conflict")
    if candidate.r_tgt:
        reasons.append("target_conflict")
    return reasons


def check_problems(route: Route, check: Check, candidate: Candidate, header: RunHeader) -> list[str]:
    """C1 for one strict check: its determined reasons, and "ungrounded" where the log can refute it.

    The plain (canonical) capsule of a candidate is computable from its logged context: if the
    instruction grounds it, "ungrounded" is false. Whether a richer form grounds needs the entry's
    own wording (R1).
    """
    wanted, problems = expected_reasons(candidate, header), []
    logged = [r for r in check.reasons if r != UNGROUNDED]
    if logged != wanted:
        problems.append(f"rank {check.rank}: reasons {list(check.reasons)}, the logged context and components "
                        f"give {wanted} (and 'ungrounded' or not)")  # fmt: skip
    if check.eligible == bool(check.reasons):
        problems.append(f"rank {check.rank}: eligible is {check.eligible} with reasons {list(check.reasons)}")
    ctx = spec.context_signature(candidate.context.object, candidate.context.relation, candidate.context.target)
    grounded = all(ctx) and align(route.instruction, capsule_required(*ctx), rules_of(header)) is not None
    if UNGROUNDED in check.reasons and grounded:
        problems.append(f"rank {check.rank}: logged 'ungrounded', but the instruction grounds the plain capsule "
                        f"of its context {ctx}")  # fmt: skip
    return problems


def capsule_problems(route: Route, header: RunHeader, chosen: Candidate) -> list[str]:
    """C3 for an authorized strict route: the capsule's form, fields and grounding certificate."""
    cap = route.capsule
    assert cap is not None
    reasons = []
    if cap.fields_from != "grounded":
        reasons.append(f"strict: capsule fields_from is {cap.fields_from!r}, expected 'grounded'")
    if cap.form not in allowed_forms(header):
        reasons.append(f"strict: capsule form {cap.form!r} is richer than the run's {header.capsule_form!r}")
    context = spec.context_signature(chosen.context.object, chosen.context.relation, chosen.context.target)
    if cap.form == "template":
        if (cap.object, cap.relation, cap.target) != context:
            reasons.append(f"template capsule fields {(cap.object, cap.relation, cap.target)} are not the accepted "
                           f"context {context}")  # fmt: skip
        if cap.text != template_text(cap.text):
            reasons.append("template capsule's text is not its words one space apart (punctuation, case, line breaks "
                           "or invisible characters would reach the prompt)")  # fmt: skip
        if not template_consistent(cap.text, cap.object, cap.target):
            reasons.append("template capsule's wording does not say what its context says")
        if align(cap.text, template_required(cap.text), rules_of(header)) is None:
            reasons.append("template capsule's wording is not shaped like an instruction (fillers out of place)")
    else:
        if cap.text != spec.capsule_text(cap.object, cap.relation, cap.target):
            reasons.append(f"capsule text {cap.text!r} does not match the template for its logged fields")
        core_ok = cap.object == context[0] or (cap.form == "qualified" and cap.object.startswith(context[0] + " "))
        if not core_ok or (cap.relation, cap.target) != context[1:]:
            reasons.append(f"capsule fields {(cap.object, cap.relation, cap.target)} are not the accepted context "
                           f"{context}{' with a qualifier' if cap.form == 'qualified' else ''}")  # fmt: skip
    return reasons + certificate_reasons(route, cap, header)


def rules_of(header: RunHeader) -> Rules:
    """The grounding rules of the run's schema version."""
    return rules_for(header.schema_version)


def certificate_reasons(route: Route, cap: Capsule, header: RunHeader) -> list[str]:
    """The logged grounding covers exactly the capsule's required units, each grounded in the instruction
    under the rules of the run's schema version."""
    found = route.grounding
    if found is None:
        return ["strict: authorized without a grounding of its capsule in the instruction"]
    reasons = []
    if found.form != cap.form:
        reasons.append(f"grounding is of form {found.form!r}, the capsule of form {cap.form!r}")
    need = template_required(cap.text) if cap.form == "template" else capsule_required(cap.object, cap.relation,
                                                                                       cap.target)  # fmt: skip
    if tuple(found.required) != need:
        reasons.append(f"the grounding's required units {list(found.required)[:8]} are not the capsule's "
                       f"{list(need)[:8]}")
    problems = certificate_problems(route.instruction, need, found.matched, found.preamble, rules_of(header))
    return reasons + [f"grounding: {p}" for p in problems[:4]]


def leaked_units(route: Route) -> list[str]:
    """Content units of the resolved instruction that no unit of the instruction grounds (W1's leak test).

    The certificate covers the capsule; this covers the prompt as sent, so text added after the
    capsule (or a capsule other than the one certified) shows as memory text in the prompt.
    """
    own = units(route.instruction)
    have = set(own) | {SYNONYMS[u] for u in own if u in SYNONYMS}
    relations = {u for u in own if u.startswith(REL_UNIT)}
    sources = {REL_UNIT + rel for u in own for rel in SOURCE_WORDS.get(u, ())}
    # A capsule's own relation grounded by a placing "to" (schema 1.5; the certificate says which).
    found = route.grounding
    if found is not None and len(found.matched) == len(found.required):
        sources |= {REL_UNIT + need[len(MAIN_REL_UNIT):] for need, i in zip(found.required, found.matched, strict=True)
                    if need.startswith(MAIN_REL_UNIT) and 0 <= i < len(own) and own[i] == "to"}  # fmt: skip
    return [u for u in content(route.resolved_instruction) if u not in have and u not in relations | sources]
