"""Deterministic policies for the replay tests (importable as `--policy tests.replay.logged_policies:...`)."""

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


class HoldStillPolicy:
    """For the tabletop: commands the gripper's current pose, opening its fingers (a user's own policy)."""

    policy_id = "hold-still"
    parameter_sha256 = sha256_text("hold-still v1")

    def infer(self, observation: Mapping[str, Any], prompt: str) -> Sequence[float]:
        x, y, z, yaw, _ = (float(v) for v in observation["proprio"])
        return (x, y, z + 0.001 * len(prompt) % 0.01, yaw, 0.0)

    def reset(self) -> None:
        pass
