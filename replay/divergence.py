"""Where a replay first differs from its trace: the result shared by every kind of replay.

`replay.replayer` (simulated episodes) and `replay.logged` (logged real-robot episodes) both report a
`Divergence`; this module imports neither, so the dependency runs one way: replayer -> logged -> divergence.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Divergence:
    """The first place where a replay differs from its trace."""

    # Control step (0-based); -1 for a difference before the first step (initial state).
    t: int
    # Before the first step (simulated episodes, `replay.sim_checks`): "suite", "cell", "instruction", "seed",
    # "run_seed", "scene", "perturbation", "initial_state"; at a step: "steps" (a missing step, one past the
    # task's budget), "prompt", "state", "proprio", "action"; after the last: "steps" or "success".
    quantity: str
    # One line: what was logged, what the replay found.
    detail: str
    # Largest absolute difference, for numeric quantities.
    magnitude: float | None = None
