"""The record models: realistic builders (shared by the other schema tests) and model-level rules."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from pydantic import BaseModel, ValidationError

from schema.constants import KIND_BY_TOPIC, SCHEMA_VERSION, TOPIC_BY_KIND
from schema.hashing import sha256_text
from schema.records import (
    ANY_RECORD,
    MODEL_BY_KIND,
    AdmissionInfo,
    Budget,
    Candidate,
    Capsule,
    Check,
    Coefficients,
    ContextFields,
    EncoderInfo,
    Episode,
    MemoryInfo,
    PolicyInfo,
    Route,
    RunHeader,
    Signature,
    Step,
    TaskParse,
    Timings,
    TraceEnd,
)

WEIGHTS = sha256_text("all-MiniLM-L6-v2 weights")
POLICY_PARAMS = sha256_text("openvla-oft parameters")


def make_header(**changes: Any) -> RunHeader:
    """A header as a `town` run on LIBERO with the task-prior gate would write it."""
    fields: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "software_version": "0.1.0",
        "run_id": "run-2024-05-01-libero",
        "created_unix_ns": 1_714_521_600_000_000_000,
        "method": "town",
        "profile": "paper",
        "renderer": "openvla-oft",
        "top_k": 5,
        "max_checks": 2,
        "coefficients": Coefficients(),
        "encoder": EncoderInfo(encoder_id="minilm:all-MiniLM-L6-v2", weights_sha256=WEIGHTS, dim=384),
        "memory": MemoryInfo(sha256=sha256_text("memory"), entries=120, source="data/memory_libero.jsonl"),
        "admission": AdmissionInfo(
            gate="task_prior",
            manifest_name="five-suite",
            manifest_sha256=sha256_text("manifest"),
            allow=("libero_spatial", "libero_object"),
            skip=("libero_10",),
        ),
        "policy": PolicyInfo(policy_id="openvla-oft:libero", parameter_sha256=POLICY_PARAMS),
        "mujoco_version": "3.1.6",
    }
    fields.update(changes)
    return RunHeader(**fields)


def make_route(route_id: str = "route-0001", **changes: Any) -> Route:
    """An authorized route: rank 1 rejected for an object conflict, rank 2 accepted."""
    instruction = "put the black bowl on the plate"
    resolved = "put the black bowl on the plate"
    prompt = f"In: What action should the robot take to {resolved}?\nOut:"
    base_prompt = f"In: What action should the robot take to {instruction}?\nOut:"
    signature = Signature(obj="black bowl", rel="on", tgt="plate")
    candidates = (
        Candidate(
            entry_id="mem-017",
            clip_rank=1,
            similarity=0.8125,
            context=ContextFields(object="red mug", relation="on", target="plate"),
            y_obj="red mug",
            y_tgt="plate",
            m_obj=0.0,
            m_tgt=1.0,
            m_ctx=0.4,
            r_obj=1,
            r_tgt=0,
            score=2.5325,
        ),
        Candidate(
            entry_id="mem-042",
            clip_rank=2,
            similarity=0.75,
            context=ContextFields(object="black bowl", relation="onto", target="plate"),
            y_obj="black bowl",
            y_tgt="plate",
            m_obj=1.0,
            m_tgt=1.0,
            m_ctx=1.0,
            r_obj=0,
            r_tgt=0,
            score=5.03,
        ),
    )
    fields: dict[str, Any] = {
        "route_id": route_id,
        "input_id": "libero_spatial/task-3/ep-7",
        "label": "libero_spatial",
        "instruction": instruction,
        "base_prompt": base_prompt,
        "base_prompt_sha256": sha256_text(base_prompt),
        "method": "town",
        "admitted": True,
        "task": TaskParse(obj="black bowl", rel="on", tgt="plate", template="pick_place"),
        "task_signature": signature,
        "candidates": candidates,
        "order": ("mem-042", "mem-017"),
        "checks": (
            Check(rank=1, entry_id="mem-017", eligible=False, reasons=("object_conflict",)),
            Check(rank=2, entry_id="mem-042", eligible=True, reasons=()),
        ),
        "state": "authorized",
        "authorized_rank": 2,
        "authorized_entry_id": "mem-042",
        "capsule": Capsule(
            object="black bowl",
            relation="on",
            target="plate",
            text=resolved,
            fields_from="context",
            signature=signature,
        ),
        "resolved_instruction": resolved,
        "resolved_instruction_sha256": sha256_text(resolved),
        "resolved_prompt": prompt,
        "resolved_prompt_sha256": sha256_text(prompt),
        "signature_preserved": True,
        "resolved_signature": signature,
        "budget": Budget(retrievals=1, scores=2, checks=2, renders=1, resolutions=1),
        "timings": Timings(
            encode_ns=410_000, retrieve_ns=52_000, score_ns=8_000, check_ns=3_000, render_ns=900
        ),
    }
    fields.update(changes)
    return Route(**fields)


def make_step(t: int = 0, **changes: Any) -> Step:
    """One 7-DoF control step under the route's resolved prompt."""
    fields: dict[str, Any] = {
        "episode_id": "ep-0001",
        "route_id": "route-0001",
        "t": t,
        "prompt_sha256": make_route().resolved_prompt_sha256,
        "action": (0.01, -0.02, 0.0, 0.0, 0.0, 0.1, -1.0),
        "state_sha256": sha256_text(f"state {t}"),
        "generator": "openvla-oft:libero",
        "generator_sha256": POLICY_PARAMS,
    }
    fields.update(changes)
    return Step(**fields)


def make_episode(**changes: Any) -> Episode:
    """A finished, successful LIBERO episode."""
    fields: dict[str, Any] = {
        "episode_id": "ep-0001",
        "route_id": "route-0001",
        "backend": "libero-mujoco",
        "suite": "libero_spatial",
        "task": "pick_up_the_black_bowl_and_place_it_on_the_plate",
        "axis": "language",
        "cell": "paraphrase",
        "seed": 7,
        "initial_state_sha256": sha256_text("initial state"),
        "steps": 2,
        "success": True,
    }
    fields.update(changes)
    return Episode(**fields)


def make_body() -> list[Route | Step | Episode]:
    """Records of every writable kind, in a realistic order: a route, its steps, its episode."""
    return [
        make_route(),
        make_step(0),
        make_step(1),
        make_episode(),
        make_route("route-0002", state="bypass"),
    ]


def all_models() -> list[type[BaseModel]]:
    """Every record and nested model."""
    return [
        RunHeader, Route, Step, Episode, TraceEnd, Coefficients, EncoderInfo, MemoryInfo, AdmissionInfo,
        PolicyInfo, Signature, TaskParse, ContextFields, Candidate, Check, Capsule, Budget, Timings,
    ]  # fmt: skip


@pytest.mark.parametrize(
    "record",
    [
        make_header(),
        make_route(),
        make_step(),
        make_episode(),
        TraceEnd(seq=6, routes=2, steps=2, episodes=1),
    ],
    ids=["run_header", "route", "step", "episode", "trace_end"],
)
def test_json_round_trip_through_any_record(record: BaseModel) -> None:
    assert ANY_RECORD.validate_json(record.model_dump_json()) == record


def test_kinds_topics_and_models_agree() -> None:
    assert set(MODEL_BY_KIND) == set(TOPIC_BY_KIND) == set(KIND_BY_TOPIC.values())
    for kind, model in MODEL_BY_KIND.items():
        assert model.model_fields["kind"].default == kind


@pytest.mark.parametrize("model", all_models(), ids=lambda model: model.__name__)
def test_every_field_has_a_description(model: type[BaseModel]) -> None:
    missing = [name for name, field in model.model_fields.items() if not field.description]
    assert missing == [], f"{model.__name__}: fields without a docstring: {missing}"
    assert model.__doc__


def test_records_are_frozen() -> None:
    route = make_route()
    with pytest.raises(ValidationError, match="frozen"):
        route.state = "rejected"  # type: ignore[misc]


MALFORMED_RECORDS: list[tuple[type[BaseModel], dict[str, Any], str]] = [
    (Route, {"base_prompt_sha256": "ABC"}, "base_prompt_sha256"),
    (Route, {"base_prompt_sha256": sha256_text("x").upper()}, "base_prompt_sha256"),
    (Route, {"seq": -1}, "seq"),
    (Route, {"state": "accepted"}, "state"),
    (Route, {"method": "gpt"}, "method"),
    (Route, {"surprise": 1}, "surprise"),
    (RunHeader, {"seq": 3}, "seq"),
    (RunHeader, {"top_k": 0}, "top_k"),
    (Step, {"t": -1}, "t"),
    (Episode, {"steps": -2}, "steps"),
]


@pytest.mark.parametrize(
    ("model", "changes", "field"),
    MALFORMED_RECORDS,
    ids=[
        "short_hash",
        "upper_case_hash",
        "negative_seq",
        "unknown_state",
        "unknown_method",
        "extra_field",
        "header_seq_not_zero",
        "top_k_zero",
        "negative_t",
        "negative_steps",
    ],
)
def test_malformed_record_is_refused(model: type[BaseModel], changes: dict[str, Any], field: str) -> None:
    builders: dict[type[BaseModel], Callable[[], BaseModel]] = {
        RunHeader: make_header,
        Route: make_route,
        Step: make_step,
        Episode: make_episode,
    }
    good = builders[model]()
    data = {**good.model_dump(mode="json"), **changes}
    with pytest.raises(ValidationError) as caught:
        model.model_validate(data)
    assert caught.value.errors()[0]["loc"][0] == field


@pytest.mark.parametrize(
    ("changes", "field"),
    [({"clip_rank": 0}, "clip_rank"), ({"r_obj": 2}, "r_obj"), ({"similarity": "high"}, "similarity")],
    ids=["clip_rank_zero", "r_obj_not_0_or_1", "similarity_not_a_number"],
)
def test_malformed_candidate_is_refused(changes: dict[str, Any], field: str) -> None:
    data = {**make_route().candidates[0].model_dump(mode="json"), **changes}
    with pytest.raises(ValidationError) as caught:
        Candidate.model_validate(data)
    assert caught.value.errors()[0]["loc"] == (field,)
