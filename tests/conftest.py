"""Shared pytest fixtures, and the hypothesis profiles of the whole suite.

Profiles (select one with `HYPOTHESIS_PROFILE=<name>`; `default` otherwise):

- `default`: no deadline (the shared 2-core machines make timings meaningless), no example
  database, and the health checks that misfire here suppressed (see `_SUPPRESSED`);
- `ci`: `default` with derandomized generation, so that a CI failure reproduces anywhere with the
  same command, and the reproduction blob printed;
- `fast`: `default` with 10 examples, for quick local feedback.

A test's own `@settings(max_examples=...)` takes precedence over every profile: only tests whose
examples are expensive set one. `pytest -m "not slow"` skips the long runs.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

import pytest
from hypothesis import HealthCheck, settings
from hypothesis.configuration import set_hypothesis_home_dir, storage_directory

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

# too_slow: data generation competes with other jobs for the cores. function_scoped_fixture: the
# shared fixtures are session- or module-scoped by design (one MiniLM load per session), but the
# arguments of `parametrize` count as function-scoped fixtures; a test that needs a fresh folder
# per example makes it inside the test.
_SUPPRESSED = [HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
settings.register_profile("default", deadline=None, database=None, suppress_health_check=_SUPPRESSED)
settings.register_profile("ci", settings.get_profile("default"), derandomize=True, print_blob=True)
settings.register_profile("fast", settings.get_profile("default"), max_examples=10)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


@pytest.fixture(scope="session", autouse=True)
def _hypothesis_home(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Hypothesis's own caches (constants, unicode data) go to a session folder, not ./.hypothesis."""
    previous = storage_directory(intent_to_write=False).home_directory
    set_hypothesis_home_dir(tmp_path_factory.mktemp("hypothesis"))
    yield
    set_hypothesis_home_dir(previous)

if TYPE_CHECKING:
    from town_core.encoders import CachedEncoder, MiniLMEncoder
    from town_core.interface import TownInterface
    from town_core.memory import Memory


@pytest.fixture(scope="session")
def minilm() -> MiniLMEncoder:
    """The real MiniLM encoder (bundled weights, CPU), loaded once per test session."""
    from town_core.encoders import MiniLMEncoder

    return MiniLMEncoder()


@pytest.fixture(scope="session")
def cached_minilm(minilm: MiniLMEncoder) -> CachedEncoder:
    """The MiniLM encoder behind a per-text cache, shared by interface tests."""
    from town_core.encoders import CachedEncoder

    return CachedEncoder(minilm)


@pytest.fixture(scope="session")
def default_memory() -> Memory:
    """The embedded 48-entry LIBERO memory."""
    from town_core.memory import load_memory

    return load_memory()


@pytest.fixture(scope="session")
def make_town(cached_minilm: CachedEncoder, default_memory: Memory) -> Callable[..., TownInterface]:
    """Build a TownInterface with the shared encoder: make_town(memory=None, **TownConfig fields)."""
    from town_core.config import TownConfig
    from town_core.interface import TownInterface

    def make(memory: Memory | None = None, run_id: str = "test", **config: object) -> TownInterface:
        return TownInterface(
            TownConfig(**config),  # type: ignore[arg-type]
            memory=memory or default_memory,
            encoder=cached_minilm,
            run_id=run_id,
        )

    return make
