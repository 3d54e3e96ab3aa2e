"""The frozen-policy wrapper: one resolved prompt per episode, the policy the only actor.

A policy is any object with `policy_id`, `parameter_sha256`, `infer(observation, prompt)` and
`reset()` (LeRobot's `select_action`/`reset` and openpi's `infer` fit with a three-line adapter).
`PromptLockedPolicy` holds the episode's prompt, fixed before the first action, and refuses any other prompt until the
episode ends; it never edits actions.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

from schema.errors import PromptLockError, UsageError
from schema.hashing import sha256_text


@runtime_checkable
class FrozenPolicy(Protocol):
    """A policy with fixed parameters, identified by id and parameter hash."""

    policy_id: str
    parameter_sha256: str

    def infer(self, observation: Mapping[str, Any], prompt: str) -> Sequence[float]:
        """The action for `observation` under `prompt`."""
        ...

    def reset(self) -> None:
        """Clear per-episode state (an action queue, a plan); called before each episode."""
        ...


class PromptLockedPolicy:
    """Wraps a frozen policy so that each episode runs under exactly one prompt."""

    def __init__(self, policy: FrozenPolicy) -> None:
        self.policy = policy
        self._prompt: str | None = None
        self._steps = 0

    @property
    def prompt(self) -> str | None:
        """The current episode's prompt, or None between episodes."""
        return self._prompt

    @property
    def prompt_sha256(self) -> str | None:
        """SHA-256 of the current episode's prompt."""
        return None if self._prompt is None else sha256_text(self._prompt)

    def start_episode(self, prompt: str) -> None:
        """Fix the prompt for a new episode (resolve it before calling this)."""
        if self._prompt is not None:
            raise PromptLockError("an episode is already running; call end_episode() first")
        self.policy.reset()
        self._prompt, self._steps = prompt, 0

    def act(self, observation: Mapping[str, Any], prompt: str | None = None) -> Sequence[float]:
        """The frozen policy's action under the episode's prompt; a different `prompt` is refused."""
        if self._prompt is None:
            raise PromptLockError("no episode is running; call start_episode(prompt) first")
        if prompt is not None and prompt != self._prompt:
            raise PromptLockError(
                f"prompt changed within an episode at step {self._steps}: "
                f"expected sha256 {sha256_text(self._prompt)[:12]}, got {sha256_text(prompt)[:12]}"
            )
        self._steps += 1
        return self.policy.infer(observation, self._prompt)

    def end_episode(self) -> int:
        """End the episode; returns its number of steps."""
        if self._prompt is None:
            raise PromptLockError("no episode is running")
        steps, self._prompt, self._steps = self._steps, None, 0
        return steps


def _built(spec: str, target: object) -> object:
    """What calling the class or factory `target` without arguments gives; a usage error for anything
    that cannot be called so (`json:dumps`, a module constant), never a traceback."""
    if not callable(target):
        raise UsageError(f"--policy {spec!r}: not a frozen policy, nor a class or factory that builds one")
    try:
        inspect.signature(target).bind()
    except TypeError:
        raise UsageError(f"--policy {spec!r}: {spec.partition(':')[2]} needs arguments; expected a frozen policy, "
                         "or a class or factory called without arguments") from None  # fmt: skip
    except ValueError:  # no signature to inspect (some builtins): let the call decide
        pass
    return target()


def load_policy(spec: str) -> FrozenPolicy:
    """The policy `module:attribute` names: a policy object, or a class or factory called without arguments."""
    module_name, _, attribute = spec.partition(":")
    if not module_name or not attribute:
        raise UsageError(f"--policy {spec!r}: expected MODULE:ATTRIBUTE, e.g. my_robot.policies:make_policy")
    try:
        target = getattr(importlib.import_module(module_name), attribute)
    except ImportError as err:
        raise UsageError(f"--policy {spec!r}: cannot import {module_name}: {err}") from None
    except AttributeError:
        raise UsageError(f"--policy {spec!r}: {module_name} has no attribute {attribute!r}") from None
    # A class passes the protocol's attribute check too: instantiate classes and factories.
    policy = _built(spec, target) if isinstance(target, type) or not isinstance(target, FrozenPolicy) else target
    if not isinstance(policy, FrozenPolicy):
        raise UsageError(f"--policy {spec!r}: not a frozen policy (needs policy_id, parameter_sha256, infer, reset)")
    return policy
