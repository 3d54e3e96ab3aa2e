"""Deterministic policies for the logged-replay tests (importable as `--policy tests.replay.logged_policies:...`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from schema.hashing import sha256_text

# Joint offsets the policy commands relative to the state it observes (rad; the gripper in m).
OFFSETS = (0.004, -0.003, 0.002, 0.0, 0.001, -0.002, 0.0)


class OffsetPolicy:
    """Commands the observed joint state plus fixed offsets: a slow, deterministic drift."""

    policy_id = "offset-policy"
    parameter_sha256 = sha256_text(f"offset-policy {OFFSETS}")

    def infer(self, observation: Mapping[str, Any], prompt: str) -> Sequence[float]:
        state = np.asarray(observation["observation.state"], dtype=np.float64)
        return tuple(float(v) for v in state + np.asarray(OFFSETS))

    def reset(self) -> None:
        pass


class OtherPolicy(OffsetPolicy):
    """The same behaviour under another parameter hash: not the logged policy."""

    parameter_sha256 = sha256_text("another checkpoint")
