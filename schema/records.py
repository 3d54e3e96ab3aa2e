"""The trace records: one frozen pydantic model per record kind.

A trace file holds, in this order: one `RunHeader`, then `Route`, `Step` and `Episode` records,
then one `TraceEnd`. Every record carries `seq`, its position in the file (0 for the header,
consecutive after it; the writer stamps it, so records built in memory carry 0 until written),
so that a removed, duplicated or reordered record is noticed; `TraceEnd` repeats the per-kind
counts. JSON Schemas of these models are generated, never written by hand.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

from schema.constants import KIND_END, KIND_EPISODE, KIND_ROUTE, KIND_RUN, KIND_STEP

Sha256 = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$", description="lower-case hex SHA-256")]
RouteState = Literal["bypass", "rejected", "authorized"]
Profile = Literal["paper", "strict"]
MethodName = Literal["base", "raw_append", "capsule_top1", "reranked", "town"]


class _Record(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


# ---------------------------------------------------------------------------------------------
# Run header
# ---------------------------------------------------------------------------------------------


class Coefficients(_Record):
    """The frozen compatibility-score coefficients (paper Eq. 5)."""

    alpha_clip: float = 1.0
    alpha_obj: float = 2.0
    alpha_tgt: float = 1.5
    alpha_ctx: float = 0.8
    lambda_obj: float = 0.6
    lambda_tgt: float = 0.4
    eta: float = 0.01


class EncoderInfo(_Record):
    """Which text encoder embedded instructions and memory descriptions."""

    # Registry id with its configuration, e.g. "minilm:all-MiniLM-L6-v2" or "open_clip:ViT-B-32".
    encoder_id: str
    # SHA-256 of the weight file(s) as loaded.
    weights_sha256: Sha256
    # Embedding dimension.
    dim: int = Field(gt=0)


class MemoryInfo(_Record):
    """The frozen memory the run retrieved from."""

    # Content hash: SHA-256 of the canonical JSON of the memory's entries.
    sha256: Sha256
    entries: int = Field(ge=0)
    # Where the run loaded it from, for humans; the hash is what identifies it.
    source: str


class AdmissionInfo(_Record):
    """The admission gate g and, for `task_prior`, its frozen manifest."""

    gate: Literal["always_on", "task_prior"]
    manifest_name: str | None = None
    manifest_sha256: Sha256 | None = None
    # Labels z whose episodes invoke the slow path (task_prior only).
    allow: tuple[str, ...] = ()
    # Labels z whose episodes bypass it (task_prior only).
    skip: tuple[str, ...] = ()


class PolicyInfo(_Record):
    """The frozen policy that is the sole source of actions in executed episodes."""

    policy_id: str
    parameter_sha256: Sha256


class RunHeader(_Record):
    """First record of every trace file: everything needed to recompute a route."""

    kind: Literal["run_header"] = KIND_RUN
    seq: Literal[0] = 0
    schema_version: str
    software_version: str
    run_id: str
    # Index of this file among the run's shards (0 for a single-file run).
    shard: int = Field(default=0, ge=0)
    created_unix_ns: int
    method: MethodName
    profile: Profile
    renderer: Literal["openvla-oft", "pi05", "identity"]
    top_k: int = Field(gt=0)
    max_checks: int = Field(gt=0)
    coefficients: Coefficients
    encoder: EncoderInfo | None
    memory: MemoryInfo | None
    admission: AdmissionInfo
    policy: PolicyInfo | None = None
    mujoco_version: str | None = None


# ---------------------------------------------------------------------------------------------
# Route
# ---------------------------------------------------------------------------------------------


class Signature(_Record):
    """sig(u) = (c_obj, c_rel, c_tgt) after normalisation and the relation-alias map."""

    obj: str
    rel: str
    tgt: str


class TaskParse(_Record):
    """ParseTask(l): the task's object and target phrases, and what the parser could not represent."""

    # Normalised object phrase x_obj ("" when none was found).
    obj: str
    # Canonical relation ("" when none was found).
    rel: str
    # Normalised target phrase x_tgt ("" when none was found).
    tgt: str
    # Which fixed template matched: "pick_place", "place", "fallback" or "none".
    template: str
    # Named reasons the capsule template cannot represent the instruction faithfully
    # (e.g. "multi_task", "articulated", "object_clause"); empty when it can.
    issues: tuple[str, ...] = ()


class ContextFields(_Record):
    """A memory entry's structured context, as stored."""

    object: str
    relation: str
    target: str


class Candidate(_Record):
    """One retrieved memory entry with the components of its compatibility score."""

    entry_id: str
    # 1-based position in the encoder's similarity order (rank_clip).
    clip_rank: int = Field(ge=1)
    # Inner product of normalised embeddings (s_clip).
    similarity: float
    context: ContextFields
    # ParseContext(h) = (y_obj, y_tgt), normalised.
    y_obj: str
    y_tgt: str
    m_obj: float
    m_tgt: float
    m_ctx: float
    r_obj: Literal[0, 1]
    r_tgt: Literal[0, 1]
    # The compatibility score s(h, x); None when the method does not score.
    score: float | None


class Check(_Record):
    """One hard-checker inspection of a reranked candidate."""

    # 1-based position in the reranked order.
    rank: int = Field(ge=1)
    entry_id: str
    eligible: bool
    # Named conflict reasons R(h, l); eligible iff empty.
    reasons: tuple[str, ...]


class Capsule(_Record):
    """The canonical instruction `put <object> <relation> <target>` and where its fields came from."""

    object: str
    relation: str
    target: str
    text: str
    # "context" (paper: fields from the accepted entry) or "task" (strict: from the task's own parse).
    fields_from: Literal["context", "task"]
    signature: Signature


class Budget(_Record):
    """How much slow-path work the route did (I3)."""

    retrievals: int = Field(ge=0)
    scores: int = Field(ge=0)
    checks: int = Field(ge=0)
    renders: int = Field(ge=0)
    resolutions: int = Field(ge=0)


class Timings(_Record):
    """Wall-clock nanoseconds per stage; informative only, never part of a decision."""

    encode_ns: int = 0
    retrieve_ns: int = 0
    score_ns: int = 0
    check_ns: int = 0
    render_ns: int = 0


class Route(_Record):
    """One prompt-authority decision: inputs, proposals, checks, and the resolved prompt."""

    kind: Literal["route"] = KIND_ROUTE
    seq: int = Field(default=0, ge=0)
    route_id: str
    # The caller's id for this input, if it gave one.
    input_id: str | None
    # Benchmark label z (oracle admission only).
    label: str | None
    instruction: str
    base_prompt: str
    base_prompt_sha256: Sha256
    method: MethodName
    admitted: bool
    task: TaskParse
    task_signature: Signature
    # Retrieved candidates in clip-rank order.
    candidates: tuple[Candidate, ...]
    # Entry ids in inspection order (reranked for town/reranked, clip order otherwise).
    order: tuple[str, ...]
    checks: tuple[Check, ...]
    state: RouteState
    # 1-based rank in `order` of the candidate that rendered the prompt (j*), if any.
    authorized_rank: int | None
    authorized_entry_id: str | None
    capsule: Capsule | None
    # Raw text appended to the instruction (raw_append only).
    appended_text: str | None = None
    resolved_instruction: str
    resolved_instruction_sha256: Sha256
    resolved_prompt: str
    resolved_prompt_sha256: Sha256
    # sig(u*) == sig(l); False marks an authorized route that changed the task (W1).
    signature_preserved: bool
    resolved_signature: Signature
    budget: Budget
    timings: Timings


# ---------------------------------------------------------------------------------------------
# Executed episodes
# ---------------------------------------------------------------------------------------------


class Step(_Record):
    """One control step of an executed episode."""

    kind: Literal["step"] = KIND_STEP
    seq: int = Field(default=0, ge=0)
    episode_id: str
    route_id: str
    t: int = Field(ge=0)
    prompt_sha256: Sha256
    action: tuple[float, ...]
    state_sha256: Sha256
    # policy_id of the generator of this action.
    generator: str
    generator_sha256: Sha256


class Episode(_Record):
    """An executed episode: where it ran, from which initial state, and its outcome."""

    kind: Literal["episode"] = KIND_EPISODE
    seq: int = Field(default=0, ge=0)
    episode_id: str
    route_id: str
    backend: str
    suite: str | None = None
    task: str | None = None
    axis: str | None = None
    cell: str | None = None
    seed: int | None = None
    initial_state_sha256: Sha256 | None = None
    steps: int = Field(ge=0)
    success: bool | None = None


class TraceEnd(_Record):
    """Last record of a complete file: counts by kind, so removals and additions are noticed."""

    kind: Literal["trace_end"] = KIND_END
    seq: int = Field(default=0, ge=0)
    routes: int = Field(ge=0)
    steps: int = Field(ge=0)
    episodes: int = Field(ge=0)


AnyRecord = Annotated[RunHeader | Route | Step | Episode | TraceEnd, Field(discriminator="kind")]
ANY_RECORD: TypeAdapter[RunHeader | Route | Step | Episode | TraceEnd] = TypeAdapter(AnyRecord)

MODEL_BY_KIND: dict[str, type[_Record]] = {
    KIND_RUN: RunHeader,
    KIND_ROUTE: Route,
    KIND_STEP: Step,
    KIND_EPISODE: Episode,
    KIND_END: TraceEnd,
}
