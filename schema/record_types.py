"""The types every trace record shares: hashes, names, method lists and the frozen record base.

`schema.records` re-exports all of them; import them from there.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from annotated_types import Ge, Le
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field


def _not_a_boolean(value: Any) -> Any:
    """Refuse `true`/`false` where an integer is due: Python's bool is an int, JSON Schema's boolean is not."""
    if isinstance(value, bool):
        raise ValueError("Input should be a valid integer, not a boolean")
    return value


# An integer field refuses booleans, as the embedded JSON Schema does (`Literal[0, 1]` and lax mode accept them).
NotBoolean = BeforeValidator(_not_a_boolean)
# The ranges of the audit database's columns (`verifier/db_schema.py`: INTEGER, BIGINT), so that a record that
# validates always loads in `town sql`.
INT32_MAX = 2**31 - 1
INT64_MAX = 2**63 - 1
# Upper bounds only: the fields' own lower bounds (`Field(ge=0)`) would be overridden by one here.
Int32 = Annotated[int, Le(INT32_MAX), NotBoolean]
Int64 = Annotated[int, Le(INT64_MAX), NotBoolean]
# An INTEGER and a BIGINT that may be negative (a rank a check must refuse, a seed, a time).
SignedInt32 = Annotated[int, Ge(-INT32_MAX - 1), Le(INT32_MAX), NotBoolean]
SignedInt64 = Annotated[int, Ge(-INT64_MAX - 1), Le(INT64_MAX), NotBoolean]
# A flag stored as 0 or 1 (TINYINT), never a boolean.
Bit = Annotated[Literal[0, 1], NotBoolean]
# An action chunk's dimension: at least 1, an INTEGER[] element.
Dimension = Annotated[int, Ge(1), Le(INT32_MAX), NotBoolean]
# No `description` here: an annotated description would override the field's own docstring.
Sha256 = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]
RouteState = Literal["bypass", "rejected", "authorized"]
Profile = Literal["paper", "strict"]
CapsuleForm = Literal["canonical", "qualified", "template"]
# Richest first: a form also authorizes the forms after it (`RunHeader.capsule_form`).
CAPSULE_FORMS: tuple[CapsuleForm, ...] = ("template", "qualified", "canonical")
MethodName = Literal[
    "base",
    "raw_append",
    "capsule_top1",
    "reranked",
    "town",
    # The paper's prompt-form controls (its Table 2): canonical capsules naming a wrong object or a
    # wrong target, and a length-matched meaningless append.
    "capsule_wrong_object",
    "capsule_wrong_target",
    "append_meaningless",
]
# The one list of method names, in `town eval`'s order, and the groups whose semantics differ.
METHODS: tuple[MethodName, ...] = (
    "town", "base", "raw_append", "capsule_top1", "reranked",
    "capsule_wrong_object", "capsule_wrong_target", "append_meaningless",
)  # fmt: skip
# Methods that compute the compatibility score and inspect in reranked order.
RERANKING_METHODS: frozenset[MethodName] = frozenset({"town", "reranked"})
# Prompt-form controls: a capsule with one field replaced, or a meaningless append.
WRONG_FIELD_CONTROLS: frozenset[MethodName] = frozenset({"capsule_wrong_object", "capsule_wrong_target"})
CONTROL_METHODS: frozenset[MethodName] = WRONG_FIELD_CONTROLS | {"append_meaningless"}
# Scalar values of the free-form maps (backend configuration, perturbation parameters).
Scalar = str | int | float | bool
# A perturbation parameter: a scalar or a vector (a camera offset, a start pose).
Parameter = Scalar | tuple[float, ...]


class _Record(BaseModel):
    # NaN and infinities are not JSON; the writer never emits them and readers refuse them.
    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True, allow_inf_nan=False)
