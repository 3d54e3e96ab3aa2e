"""Real traces for the verifier's tests, built once per session with the real interface.

`strict_trace` and `paper_trace` route 60 original LIBERO instructions (authorized and rejected
routes); `task_prior_trace` routes labelled instructions through the five-suite manifest (bypass
routes); `episode_trace` adds executed episodes: a header naming a frozen policy, each route followed
by its steps and its episode record.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from schema.hashing import sha256_text
from schema.io import TraceWriter
from schema.records import Episode, PolicyInfo, Step
from town_core.encoders import CachedEncoder
from town_core.interface import TownInterface
from town_core.libero import libero_tasks
from town_core.memory import Memory

FIVE_SUITE_ALLOW = ("spatial_red_stick", "spatial_mug", "spatial_yellow_book")
FIVE_SUITE_SKIP = ("spatial_standard", "object_mug")
POLICY = PolicyInfo(policy_id="test-policy", parameter_sha256=sha256_text("test-policy parameters"))
# Steps per executed episode, one episode per route of the episode trace.
EPISODE_STEPS = (3, 1, 4, 2)


@dataclass(frozen=True)
class Traces:
    """The honest traces, by name (the names mutation tests refer to)."""

    strict: Path
    paper: Path
    task_prior: Path
    episode: Path

    def by_name(self, name: str) -> Path:
        """The trace called `name` ("strict", "paper", "task_prior" or "episode")."""
        path: Path = getattr(self, name)
        return path


def libero_instructions() -> list[str]:
    """60 original LIBERO instructions: 10 of each small suite and 20 of libero_90."""
    tasks = libero_tasks()
    chosen = []
    for suite, n in (("libero_spatial", 10), ("libero_object", 10), ("libero_goal", 10), ("libero_10", 10),
                     ("libero_90", 20)):  # fmt: skip
        chosen += [t.instruction for t in tasks if t.suite == suite][:n]
    return chosen


@pytest.fixture(scope="session")
def warm_encoder(cached_minilm: CachedEncoder, default_memory: Memory) -> CachedEncoder:
    """The shared cached encoder, holding at least one text.

    TownInterface takes `encoder or CachedEncoder(build_encoder(...))`, and an empty CachedEncoder is
    falsy (it defines __len__): without this warm-up every interface would load its own MiniLM.
    """
    cached_minilm.encode([e.description for e in default_memory.entries])
    return cached_minilm


@pytest.fixture(scope="session")
def town(make_town: Callable[..., TownInterface], warm_encoder: CachedEncoder) -> Callable[..., TownInterface]:
    """`make_town`, sharing the warmed encoder."""
    return make_town


@pytest.fixture(scope="session")
def strict_town(town: Callable[..., TownInterface]) -> TownInterface:
    """town, strict, openvla-oft, always_on, with qualified capsules: the 60 original instructions then
    authorize canonical and qualified capsules (under the default `template` form an original instruction
    grounds its own entry's wording; the golden traces and tests/town_core/test_grounding.py cover that)."""
    return town(profile="strict", capsule="qualified", run_id="strict")


@pytest.fixture(scope="session")
def paper_town(town: Callable[..., TownInterface]) -> TownInterface:
    """town under the paper profile."""
    return town(profile="paper", run_id="paper")


def route_into(interface: TownInterface, path: Path, instructions: list[str],
               labels: list[str | None] | None = None) -> Path:  # fmt: skip
    """Resolve every instruction with `interface`, writing each route into a new trace at `path`."""
    labels = labels or [None] * len(instructions)
    with interface.open_trace(path, compact=False) as writer:
        for i, (text, label) in enumerate(zip(instructions, labels, strict=True)):
            writer.write(interface.resolve(text, label=label, input_id=f"in-{i}").route)
    return path


@pytest.fixture(scope="session")
def trace_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where the session's honest traces live."""
    return tmp_path_factory.mktemp("honest")


@pytest.fixture(scope="session")
def strict_trace(strict_town: TownInterface, trace_dir: Path) -> Path:
    """60 LIBERO instructions routed under strict."""
    return route_into(strict_town, trace_dir / "libero_strict.mcap", libero_instructions())


@pytest.fixture(scope="session")
def paper_trace(paper_town: TownInterface, trace_dir: Path) -> Path:
    """The same 60 instructions routed under paper (authorized routes that change the task: W1 warnings)."""
    return route_into(paper_town, trace_dir / "libero_paper.mcap", libero_instructions())


@pytest.fixture(scope="session")
def task_prior_trace(town: Callable[..., TownInterface], trace_dir: Path) -> Path:
    """libero_spatial instructions under task_prior with five-suite labels: admitted and bypass routes."""
    interface = town(admission="task_prior", run_id="prior")
    # libero_spatial's tasks, which strict grounds, with two of libero_10's two-step tasks, which it
    # rejects, at admitted positions (labels cycle allow, allow, allow, skip, skip).
    texts = [t.instruction for t in libero_tasks() if t.suite == "libero_spatial"]
    texts[5:7] = [t.instruction for t in libero_tasks() if t.suite == "libero_10"][:2]
    labels: list[str | None] = [(FIVE_SUITE_ALLOW + FIVE_SUITE_SKIP)[i % 5] for i in range(len(texts))]
    return route_into(interface, trace_dir / "task_prior.mcap", texts, labels)


@pytest.fixture(scope="session")
def episode_trace(town: Callable[..., TownInterface], trace_dir: Path) -> Path:
    """A header naming a frozen policy; each route followed by its steps and its episode record."""
    path = trace_dir / "episodes.mcap"
    interface = town(profile="strict", run_id="episodes")
    header = interface.header.model_copy(update={"policy": POLICY})
    texts = libero_instructions()[:: len(libero_instructions()) // len(EPISODE_STEPS)][: len(EPISODE_STEPS)]
    with TraceWriter(path, header, compact=False) as writer:
        for e, (text, n) in enumerate(zip(texts, EPISODE_STEPS, strict=True)):
            route = interface.resolve(text, input_id=f"episode-{e}").route
            writer.write(route)
            for t in range(n):
                writer.write(Step(episode_id=f"ep-{e}", route_id=route.route_id, t=t,
                                  prompt_sha256=route.resolved_prompt_sha256, action=(0.1 * t, -0.5, 1.0, float(e)),
                                  state_sha256=sha256_text(f"state {e} {t}"), generator=POLICY.policy_id,
                                  generator_sha256=POLICY.parameter_sha256))  # fmt: skip
            writer.write(Episode(episode_id=f"ep-{e}", route_id=route.route_id, backend="test", steps=n))
    return path


@pytest.fixture(scope="session")
def traces(strict_trace: Path, paper_trace: Path, task_prior_trace: Path, episode_trace: Path) -> Traces:
    """Every honest trace."""
    return Traces(strict_trace, paper_trace, task_prior_trace, episode_trace)


def write_one_step_episode(writer: TraceWriter, town: TownInterface, policy: PolicyInfo, input_id: str,
                           episode_id: str, success: bool, initial_state: str, **episode: object) -> None:  # fmt: skip
    """An episode of the audit tests: its route (one LIBERO instruction), one step and its record, with
    `success`, the hash of `initial_state` as its initial state, and `episode`'s fields (suite, cell, seed, ...)."""
    route = writer.write(town.resolve("put the black bowl on the plate", input_id=input_id).route)
    writer.write(Step(episode_id=episode_id, route_id=route.route_id, t=0, prompt_sha256=route.resolved_prompt_sha256,
                      action=(0.0,), state_sha256=sha256_text(episode_id), generator=policy.policy_id,
                      generator_sha256=policy.parameter_sha256))  # fmt: skip
    writer.write(Episode(episode_id=episode_id, route_id=route.route_id, backend="test", steps=1, success=success,
                         initial_state_sha256=sha256_text(initial_state), **episode))
