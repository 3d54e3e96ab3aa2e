"""The trace records: one frozen pydantic model per record kind.

A trace file holds, in this order: one `RunHeader`, then `Route`, `Step` and `Episode` records,
then one `TraceEnd`. Every record carries `seq`, its position in the file (0 for the header,
consecutive after it; the writer stamps it, so records built in memory carry 0 until written),
so that a removed, duplicated or reordered record is noticed; `TraceEnd` repeats the per-kind
counts. JSON Schemas of these models are generated, never written by hand.

Each field's description is the attribute docstring under it (`use_attribute_docstrings`), so
that it reaches the generated JSON Schemas and docs/trace-schema.md.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, TypeAdapter

from schema.constants import KIND_END, KIND_EPISODE, KIND_ROUTE, KIND_RUN, KIND_STEP

# Re-exported: `schema.records` is the one place records and their types are imported from.
from schema.episode_records import Episode as Episode
from schema.episode_records import Step as Step
from schema.record_types import CAPSULE_FORMS as CAPSULE_FORMS
from schema.record_types import CONTROL_METHODS as CONTROL_METHODS
from schema.record_types import METHODS as METHODS
from schema.record_types import RERANKING_METHODS as RERANKING_METHODS
from schema.record_types import WRONG_FIELD_CONTROLS as WRONG_FIELD_CONTROLS
from schema.record_types import Bit, Int32, Int64, NotBoolean, SignedInt32, SignedInt64, _Record
from schema.record_types import CapsuleForm as CapsuleForm
from schema.record_types import MethodName as MethodName
from schema.record_types import Parameter as Parameter
from schema.record_types import Profile as Profile
from schema.record_types import RouteState as RouteState
from schema.record_types import Scalar as Scalar
from schema.record_types import Sha256 as Sha256

# ---------------------------------------------------------------------------------------------
# Run header
# ---------------------------------------------------------------------------------------------


class Coefficients(_Record):
    """The frozen compatibility-score coefficients (paper Eq. 5).

    s(h, x) = alpha_clip s_clip + alpha_obj m_obj + alpha_tgt m_tgt + alpha_ctx m_ctx
    - lambda_obj r_obj - lambda_tgt r_tgt - eta rank_clip.
    """

    alpha_clip: float = 1.0
    """Weight of the encoder similarity s_clip."""
    alpha_obj: float = 2.0
    """Weight of the object overlap m_obj."""
    alpha_tgt: float = 1.5
    """Weight of the target overlap m_tgt."""
    alpha_ctx: float = 0.8
    """Weight of the whole-context overlap m_ctx."""
    lambda_obj: float = 0.6
    """Penalty for an object mismatch (r_obj = 1)."""
    lambda_tgt: float = 0.4
    """Penalty for a target mismatch (r_tgt = 1)."""
    eta: float = 0.01
    """Penalty per position of clip rank (rank_clip)."""


class EncoderInfo(_Record):
    """Which text encoder embedded instructions and memory descriptions."""

    encoder_id: str
    """Registry id with its configuration, e.g. "minilm:all-MiniLM-L6-v2" or "open_clip:ViT-B-32"."""
    weights_sha256: Sha256
    """SHA-256 of the weight file(s) as loaded."""
    dim: Int32 = Field(gt=0)
    """Embedding dimension."""


class MemoryInfo(_Record):
    """The frozen memory the run retrieved from."""

    sha256: Sha256
    """Content hash: SHA-256 of the canonical JSON of the memory's entries."""
    entries: Int32 = Field(ge=0)
    """Number of entries in the memory."""
    source: str
    """Where the run loaded it from, for humans; the hash is what identifies it."""


class AdmissionInfo(_Record):
    """The admission gate g and, for `task_prior`, its frozen manifest."""

    gate: Literal["always_on", "task_prior"]
    """`always_on` runs the slow path for every route; `task_prior` looks label z up in the manifest."""
    manifest_name: str | None = None
    """Name of the routing manifest (task_prior only)."""
    manifest_sha256: Sha256 | None = None
    """SHA-256 of the canonical JSON of the manifest (task_prior only)."""
    allow: tuple[str, ...] = ()
    """Labels z whose episodes invoke the slow path (task_prior only)."""
    skip: tuple[str, ...] = ()
    """Labels z whose episodes bypass it (task_prior only)."""


class PolicyInfo(_Record):
    """The frozen policy that is the sole source of actions in executed episodes."""

    policy_id: str
    """Registry id of the policy."""
    parameter_sha256: Sha256
    """SHA-256 of the policy's parameters as loaded."""


class RunHeader(_Record):
    """First record of every trace file: everything needed to recompute a route."""

    kind: Literal["run_header"] = KIND_RUN
    """Record kind tag."""
    seq: Annotated[Literal[0], NotBoolean] = 0
    """Position in the file: the header is always record 0."""
    schema_version: str
    """Trace schema version "major.minor"; readers refuse another major."""
    software_version: str
    """Version of the `town` software that wrote the file."""
    run_id: str
    """Id of the run, shared by all its shards."""
    shard: Int32 = Field(default=0, ge=0)
    """Index of this file among the run's shards (0 for a single-file run)."""
    route_prefix: str | None = None
    """Route ids of this file are `<route_prefix>-<n>`, n zero-padded to 6 digits and counting up by one from
    `first_route` in file order (schema 1.2; None in older traces, whose prefix is the first route's)."""
    first_route: Int64 = Field(default=1, ge=1)
    """Number of the file's first route (an interface that writes a second trace continues its count)."""
    routes_copied: bool = False
    """True when the routes were copied from another trace (`town import lerobot --routes`): they keep that
    trace's ids, so only their uniqueness is checked."""
    created_unix_ns: SignedInt64
    """When the file was created, in nanoseconds since the Unix epoch."""
    method: MethodName
    """Prompt-authority method every route of the run used."""
    profile: Profile
    """Checker profile: `paper` or `strict` (adds task-issue and signature checks)."""
    capsule_form: CapsuleForm = "canonical"
    """strict `town`: the richest capsule form a route may authorize (`template` > `qualified` >
    `canonical`; each route uses the richest its instruction grounds). Schema 1.4; older traces: canonical."""
    renderer: Literal["openvla-oft", "pi05", "identity"]
    """Prompt renderer P that turned resolved instructions into policy prompts."""
    top_k: Int32 = Field(gt=0)
    """Number of memory entries retrieved per admitted route."""
    max_checks: Int32 = Field(gt=0)
    """Most hard-checker inspections per route."""
    coefficients: Coefficients
    """Compatibility-score coefficients."""
    encoder: EncoderInfo | None
    """Text encoder; None when the method retrieves nothing."""
    memory: MemoryInfo | None
    """Memory retrieved from; None when the method retrieves nothing."""
    admission: AdmissionInfo
    """Admission gate."""
    policy: PolicyInfo | None = None
    """Policy of the executed episodes; None when the run executed none."""
    mujoco_version: str | None = None
    """MuJoCo version of a simulated backend, if one ran."""


# ---------------------------------------------------------------------------------------------
# Route
# ---------------------------------------------------------------------------------------------


class Signature(_Record):
    """sig(u) = (c_obj, c_rel, c_tgt) after normalisation and the relation-alias map."""

    obj: str
    """Canonical object c_obj."""
    rel: str
    """Canonical relation c_rel."""
    tgt: str
    """Canonical target c_tgt."""


class TaskParse(_Record):
    """ParseTask(l): the task's object and target phrases, and what the parser could not represent."""

    obj: str
    """Normalised object phrase x_obj ("" when none was found)."""
    rel: str
    """Canonical relation ("" when none was found)."""
    tgt: str
    """Normalised target phrase x_tgt ("" when none was found)."""
    template: str
    """Which fixed template matched: "pick_place", "place", "fallback" or "none"."""
    issues: tuple[str, ...] = ()
    """Named reasons the capsule template cannot represent the instruction faithfully
    (e.g. "multi_task", "articulated", "object_clause"); empty when it can."""


class ContextFields(_Record):
    """A memory entry's structured context, as stored."""

    object: str
    """Object field, verbatim."""
    relation: str
    """Relation field, verbatim."""
    target: str
    """Target field, verbatim."""


class Candidate(_Record):
    """One retrieved memory entry with the components of its compatibility score."""

    entry_id: str
    """Id of the memory entry."""
    clip_rank: Int32 = Field(ge=1)
    """1-based position in the encoder's similarity order (rank_clip)."""
    similarity: float
    """Inner product of normalised embeddings (s_clip)."""
    context: ContextFields
    """The entry's stored context h."""
    y_obj: str
    """ParseContext(h) = (y_obj, y_tgt), normalised: the object."""
    y_tgt: str
    """ParseContext(h), normalised: the target."""
    m_obj: float
    """Jaccard overlap of the task's object with the context's."""
    m_tgt: float
    """Jaccard overlap of the task's target with the context's."""
    m_ctx: float
    """Jaccard overlap of the whole task context string with the entry's."""
    r_obj: Bit
    """1 when the context names an object with zero overlap with the task's (object mismatch)."""
    r_tgt: Bit
    """1 when the context names a target with zero overlap with the task's (target mismatch)."""
    score: float | None
    """The compatibility score s(h, x); None when the method does not score."""


class Check(_Record):
    """One hard-checker inspection of a reranked candidate."""

    rank: Int32 = Field(ge=1)
    """1-based position in the reranked order."""
    entry_id: str
    """Id of the inspected memory entry."""
    eligible: bool
    """Whether the entry may authorize a capsule: true iff `reasons` is empty."""
    reasons: tuple[str, ...]
    """Named conflict reasons R(h, l); eligible iff empty."""


class Grounding(_Record):
    """How the instruction grounds a strict capsule (schema 1.4; the rule is `schema.grounding`, checked under the rules
    of the trace's own schema version: 1.5 adds a preamble ended by a pick/place verb and a placing "to" for on/in)."""

    form: CapsuleForm
    """The capsule form grounded: `canonical` (the entry's object), `qualified` (its object with the
    entry's qualifier, "black bowl between plate and ramekin") or `template` (the entry's own wording)."""
    required: tuple[str, ...]
    """The capsule's required units, in order (`schema.grounding.capsule_required` / `template_required`)."""
    matched: tuple[Int32, ...]
    """For each required unit, the index of the instruction unit (`schema.grounding.units`) that grounds it."""
    preamble: Int32 = Field(default=0, ge=0)
    """How many leading units (through the first clause break) are a scene-setting preamble, set aside."""


class Capsule(_Record):
    """The instruction a route authorizes: `put <object> <relation> <target>` or an entry's own wording."""

    object: str
    """Object field of the capsule."""
    relation: str
    """Relation field of the capsule."""
    target: str
    """Target field of the capsule."""
    text: str
    """The rendered capsule instruction."""
    fields_from: Literal["context", "task", "control", "grounded"]
    """"context" (paper: fields from the accepted entry), "task" (strict before schema 1.4: from the task's
    own parse), "control" (a prompt-form control: the task's parse with its object or target taken from
    the entry) or "grounded" (strict: the accepted entry's, each grounded in the instruction: `Route.grounding`)."""
    form: CapsuleForm = "canonical"
    """`canonical` and `qualified`: `text` is `put the <object> <relation> the <target>`; `template`: `text`
    is the accepted entry's own task wording (schema 1.4)."""
    signature: Signature
    """sig of the capsule text."""


class Budget(_Record):
    """How much slow-path work the route did (I3)."""

    retrievals: Int32 = Field(ge=0)
    """Memory retrievals made."""
    scores: Int32 = Field(ge=0)
    """Compatibility scores computed."""
    checks: Int32 = Field(ge=0)
    """Hard-checker inspections made."""
    renders: Int32 = Field(ge=0)
    """Capsules rendered."""
    resolutions: Int32 = Field(ge=0)
    """Prompt resolutions made."""


class Timings(_Record):
    """Wall-clock nanoseconds per stage; informative only, never part of a decision."""

    parse_ns: SignedInt64 = 0
    """Parsing the instruction (ParseTask) and admission."""
    encode_ns: SignedInt64 = 0
    """Encoding the instruction (a cache hit when it was seen before)."""
    retrieve_ns: SignedInt64 = 0
    """Retrieving candidates from the memory."""
    score_ns: SignedInt64 = 0
    """Scoring and reranking candidates."""
    check_ns: SignedInt64 = 0
    """Running the hard checker (strict: including rendering the task's own capsule once)."""
    render_ns: SignedInt64 = 0
    """Rendering the Base and resolved prompts and hashing them."""


class Margins(_Record):
    """How far each choice a route made from floating-point values was from going the other way.

    Gaps between two entries with the same memory description are left out: their vectors, hence
    their similarities, are identical in every run, and their order is fixed by memory position.
    None where there is no such choice (fewer than two candidates, nothing left out, no scores).
    R1 (`town verify --recompute`) warns about a route with a margin inside its float tolerance.
    """

    retrieval: float | None = Field(default=None, ge=0)
    """Smallest similarity gap between a retrieved candidate and a memory entry left out of the top K."""
    clip_order: float | None = Field(default=None, ge=0)
    """Smallest similarity gap between consecutive candidates (it decides `clip_rank`)."""
    score_order: float | None = Field(default=None, ge=0)
    """Smallest score gap between consecutive entries of `order` (reranking methods only)."""


class Route(_Record):
    """One prompt-authority decision: inputs, proposals, checks, and the resolved prompt."""

    kind: Literal["route"] = KIND_ROUTE
    """Record kind tag."""
    seq: Int64 = Field(default=0, ge=0)
    """Position in the file, stamped by the writer."""
    route_id: str
    """Id of the route, unique within the run."""
    input_id: str | None
    """The caller's id for this input, if it gave one."""
    label: str | None
    """Benchmark label z (oracle admission only)."""
    instruction: str
    """The task instruction l, exactly as received."""
    base_prompt: str
    """The prompt the renderer makes from the unmodified instruction."""
    base_prompt_sha256: Sha256
    """SHA-256 of the UTF-8 bytes of `base_prompt`."""
    method: MethodName
    """Prompt-authority method of this route."""
    admitted: bool
    """Whether the admission gate g let the route run the slow path."""
    task: TaskParse
    """ParseTask(l)."""
    task_signature: Signature
    """sig(l)."""
    candidates: tuple[Candidate, ...]
    """Retrieved candidates in clip-rank order."""
    order: tuple[str, ...]
    """Entry ids in inspection order (reranked for town/reranked, clip order otherwise)."""
    checks: tuple[Check, ...]
    """Hard-checker inspections, in the order they were made."""
    state: RouteState
    """`bypass` (slow path not run), `rejected` (no candidate authorized) or `authorized`."""
    authorized_rank: SignedInt32 | None
    """1-based rank in `order` of the candidate that rendered the prompt (j*), if any."""
    authorized_entry_id: str | None
    """Entry id of that candidate, if any."""
    capsule: Capsule | None
    """The capsule that candidate authorized, if any."""
    appended_text: str | None = None
    """Raw text appended to the instruction (raw_append only)."""
    resolved_instruction: str
    """The instruction u* the policy was prompted with."""
    resolved_instruction_sha256: Sha256
    """SHA-256 of the UTF-8 bytes of `resolved_instruction`."""
    resolved_prompt: str
    """The exact prompt the policy received: the renderer's output for u*."""
    resolved_prompt_sha256: Sha256
    """SHA-256 of the UTF-8 bytes of `resolved_prompt`."""
    signature_preserved: bool
    """sig(u*) == sig(l); False marks an authorized route that changed the task (W1)."""
    resolved_signature: Signature
    """sig(u*)."""
    budget: Budget
    """Slow-path work done."""
    timings: Timings
    """Per-stage wall-clock times."""
    margins: Margins | None = None
    """Distance of the route's similarity- and score-decided choices from a tie (schema 1.3; None for
    bypass routes and in older traces)."""
    grounding: Grounding | None = None
    """strict `town`, authorized routes: which instruction units ground the capsule (schema 1.4)."""


class TraceEnd(_Record):
    """Last record of a complete file: counts by kind, so removals and additions are noticed."""

    kind: Literal["trace_end"] = KIND_END
    """Record kind tag."""
    seq: Int64 = Field(default=0, ge=0)
    """Position in the file, stamped by the writer."""
    routes: Int64 = Field(ge=0)
    """Number of `Route` records in the file."""
    steps: Int64 = Field(ge=0)
    """Number of `Step` records in the file."""
    episodes: Int64 = Field(ge=0)
    """Number of `Episode` records in the file."""
    recovery: Literal["recovered", "salvaged"] | None = None
    """Set by `town trace recover`: `recovered` when the source was cut at its end (every complete record
    kept), `salvaged` when it was damaged inside and records after the damage were dropped (`--salvage`);
    None for a trace its writer closed."""
    recovered_from_sha256: Sha256 | None = None
    """SHA-256 of the damaged file the trace was recovered from."""


AnyRecord = Annotated[RunHeader | Route | Step | Episode | TraceEnd, Field(discriminator="kind")]
ANY_RECORD: TypeAdapter[RunHeader | Route | Step | Episode | TraceEnd] = TypeAdapter(AnyRecord)

MODEL_BY_KIND: dict[str, type[RunHeader | Route | Step | Episode | TraceEnd]] = {
    KIND_RUN: RunHeader,
    KIND_ROUTE: Route,
    KIND_STEP: Step,
    KIND_EPISODE: Episode,
    KIND_END: TraceEnd,
}
