"""The records of executed episodes: `Step` (one policy call) and `Episode` (its outcome).

`schema.records` re-exports both, with every other record kind; import them from there.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_validator

from schema.constants import KIND_EPISODE, KIND_STEP
from schema.record_types import Dimension, Int64, Parameter, Scalar, Sha256, SignedInt64, _Record


class Step(_Record):
    """One control step of an executed episode: one call of the frozen policy and the action it returned.

    An action is one vector or, for policies that return several actions per call (openpi, LeRobot's
    chunking policies), an action chunk: `action` then holds its values in row-major order and
    `action_shape` its shape.
    """

    kind: Literal["step"] = KIND_STEP
    """Record kind tag."""
    seq: Int64 = Field(default=0, ge=0)
    """Position in the file, stamped by the writer."""
    episode_id: str
    """Episode the step belongs to."""
    route_id: str
    """Route whose resolved prompt the episode ran under."""
    t: Int64 = Field(ge=0)
    """0-based index of the step within its episode."""
    prompt_sha256: Sha256
    """SHA-256 of the UTF-8 bytes of the prompt the policy received at this step."""
    action: tuple[float, ...]
    """The action the policy returned: one action, or an action chunk's values in row-major order (see
    `action_shape`)."""
    # Left out of the message when None, so that a 1-D action's step is written as before schema 1.4.
    action_shape: tuple[Dimension, ...] | None = Field(default=None, exclude_if=lambda v: v is None)
    """Shape of an action chunk, e.g. (H, D) for H actions of D values as openpi and LeRobot policies return
    them; the product of its dimensions is the length of `action` (schema 1.4). None (left out of the message):
    `action` is one 1-D action, as in every older trace."""
    state_sha256: Sha256
    """SHA-256 of the backend state the action was computed from (for MuJoCo: the float64 bytes of
    `mj_getState(mjSTATE_INTEGRATION)`)."""
    proprio: tuple[float, ...] = ()
    """The proprioceptive reading the policy saw at this step (empty when not logged)."""
    timestamp: float | None = None
    """Seconds since the episode started, for logged episodes (a LeRobot frame's `timestamp`; `town serve`: since
    the episode's first request)."""
    generator: str
    """policy_id of the generator of this action."""
    generator_sha256: Sha256
    """Parameter SHA-256 of the generator."""

    @model_validator(mode="after")
    def _shape_fits(self) -> Step:
        shape = self.action_shape
        if shape is not None:
            if not shape:
                raise ValueError("action_shape: a chunk has at least one dimension (leave it out for a 1-D action)")
            if math.prod(shape) != len(self.action):
                raise ValueError(f"action_shape {list(shape)} holds {math.prod(shape)} values, action has "
                                 f"{len(self.action)}")  # fmt: skip
        return self

    @property
    def chunk_shape(self) -> tuple[int, ...]:
        """The action's shape: `action_shape`, or (len(action),) for a 1-D action."""
        return self.action_shape if self.action_shape is not None else (len(self.action),)


class Episode(_Record):
    """An executed episode: where it ran, from which initial state, and its outcome."""

    kind: Literal["episode"] = KIND_EPISODE
    """Record kind tag."""
    seq: Int64 = Field(default=0, ge=0)
    """Position in the file, stamped by the writer."""
    episode_id: str
    """Id of the episode, unique within the run."""
    route_id: str
    """Route whose resolved prompt the episode ran under."""
    backend: str
    """Execution backend (simulator or robot) that ran the episode."""
    suite: str | None = None
    """Benchmark suite, if any."""
    task: str | None = None
    """Benchmark task name, if any."""
    axis: str | None = None
    """Benchmark perturbation axis, if any."""
    cell: str | None = None
    """Benchmark cell, if any."""
    seed: SignedInt64 | None = None
    """Seed of the episode's initial state, if any."""
    initial_state_sha256: Sha256 | None = None
    """SHA-256 of the initial state, if the backend exposes it."""
    model_sha256: Sha256 | None = None
    """SHA-256 of the backend's model (for MuJoCo: the MJCF text), if it has one."""
    backend_config: dict[str, Scalar] = {}
    """What, besides task, axis and seed, the backend needs to rebuild the episode (image size, rates)."""
    perturbation: dict[str, Parameter] = {}
    """What the episode's perturbation changed, and by how much (informative; derived from the seed)."""
    route_origin: Literal["recorded", "re_resolved"] | None = None
    """Imported episodes: "recorded" when the route comes from the deployed gate's route trace,
    "re_resolved" when the importer resolved it again with the frozen configuration."""
    steps: Int64 = Field(ge=0)
    """Number of control steps executed."""
    success: bool | None = None
    """Whether the task succeeded; None when not judged."""
