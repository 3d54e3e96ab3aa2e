"""What the per-route checks read of a run header, read once per header instead of once per route.

A run header is a frozen model and a file has one, so `run_facts(header)` keeps the facts of the
last header it was asked about (held by identity, with the header itself, so that an id cannot be
reused) and `verifier.properties.route_findings` reads them on every route of that file.
"""

from __future__ import annotations

from schema.records import RunHeader
from verifier import grounded


class RunFacts:
    """The header's fields and derived values the checks read on every route."""

    __slots__ = ("header", "renderer", "strict", "w1_warning", "grounded", "top_k", "max_checks", "check_bound",
                 "memory", "encoder", "method", "gate", "allow", "skip", "coefficients", "rules",
                 "empty_matters")  # fmt: skip

    def __init__(self, header: RunHeader) -> None:
        self.header = header
        self.renderer = header.renderer
        self.strict = header.profile == "strict"
        # W1's findings are warnings unless the run is strict `town` (`properties.w1_is_violation`).
        self.w1_warning = not (header.profile == "strict" and header.method == "town")
        try:
            self.grounded: bool | None = grounded.grounded_strict(header)
        except ValueError:  # a version such as "1.²": the checks that ask raise it again, where they always did
            self.grounded = None
        self.rules = grounded.rules_of(header)  # (never raises: an unreadable version reads as 1.4)
        self.empty_matters = header.capsule_form != "template"  # (the grounding rule's empty_context)
        self.top_k, self.max_checks = header.top_k, header.max_checks
        self.check_bound = min(2, header.max_checks)
        self.memory, self.encoder, self.method = header.memory, header.encoder, header.method
        admission = header.admission
        self.gate, self.allow, self.skip = admission.gate, admission.allow, admission.skip
        k = header.coefficients
        # spec.score's terms: a_clip s_clip, a_obj m_obj, a_tgt m_tgt, a_ctx m_ctx, (-l_obj) r_obj, (-l_tgt) r_tgt,
        # (-eta) rank: each product with the same operands, in the same order.
        self.coefficients = (k.alpha_clip, k.alpha_obj, k.alpha_tgt, k.alpha_ctx, -k.lambda_obj, -k.lambda_tgt, -k.eta)

    def grounding_rule(self) -> bool:
        """`grounded.grounded_strict(header)` (raising what it raises)."""
        rule = self.grounded
        return grounded.grounded_strict(self.header) if rule is None else rule

    def admits(self, label: str | None) -> bool | None:
        """g for a label under the header's gate: always_on admits; task_prior looks up its manifest."""
        if self.gate == "always_on":
            return True
        if label in self.allow:
            return True
        return False if label in self.skip else None


_LAST: list[RunFacts] = []


def run_facts(header: RunHeader) -> RunFacts:
    """The facts of `header`: the last ones made, if they are this header's (one header per file)."""
    if _LAST and _LAST[0].header is header:
        return _LAST[0]
    facts = RunFacts(header)
    _LAST[:] = [facts]
    return facts
