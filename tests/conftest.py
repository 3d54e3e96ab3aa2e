"""Shared pytest fixtures."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import TYPE_CHECKING

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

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
