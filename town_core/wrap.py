"""Wrappers for users' own loops: the gate and the trace around an openpi or a LeRobot policy.

    policy = wrap(openpi_policy, out="traces/run.mcap", policy_id="pi05-libero", parameter_sha256=digest)
    for episode in episodes:
        obs = env.reset()
        while not done:
            actions = policy.infer(obs)["actions"]       # obs["prompt"]: the task, as the benchmark gives it
            ...
        policy.reset(success=done)                      # ends the episode: its record is written
    policy.close()

`wrap` returns an object with the wrapped policy's own verb: `infer(obs) -> dict` for an openpi
`BasePolicy` (`WrappedPolicy`), `select_action(batch)` for a LeRobot policy (`WrappedLeRobotPolicy`,
whose instruction is `batch["task"]`). Either resolves the episode's prompt once, at its first call,
through `TownInterface`; hands the policy the observation with the resolved prompt in place of the
instruction (every other key as given); refuses another instruction until `reset()` ends the
episode; and records every call as a step of an `EpisodeRecorder` trace: the action (an action
chunk with its shape), a hash of the observation's other fields and its state vector if it has one.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, cast

import numpy as np

from schema.errors import PromptLockError, UsageError
from town_core.config import TownConfig
from town_core.interface import TownInterface
from town_core.recording import EpisodeRecorder, RecordedEpisode

# Observation keys that hold the robot's state vector, in the order they are looked for: openpi's
# LIBERO and DROID examples, its ALOHA example, LeRobot's feature name.
STATE_KEYS = ("observation/state", "state", "observation.state")
# The key that carries the instruction: openpi's observation, LeRobot's batch.
OPENPI_PROMPT_KEY, LEROBOT_TASK_KEY = "prompt", "task"


# ---------------------------------------------------------------------------------------------
# What a step records about an observation
# ---------------------------------------------------------------------------------------------


def _as_array(value: Any) -> np.ndarray | None:
    """A numpy view of an array-like (numpy, a CPU tensor), None for anything else."""
    if isinstance(value, np.ndarray | np.generic):
        return np.asarray(value)
    if hasattr(value, "detach") and hasattr(value, "cpu"):  # a torch tensor, without importing torch
        return np.asarray(value.detach().cpu().numpy())
    return None


class _Encoding:
    """A stand-in for a hash that keeps the bytes `_feed` gives it (a map key's encoding, to order keys by)."""

    def __init__(self) -> None:
        self.data = bytearray()

    def update(self, data: bytes) -> None:
        self.data += data


def _key_order(key: Any) -> tuple[int, str]:
    """Where a map key sorts: text keys first, in text order (so a map of text keys hashes as it always
    has), then every other key (bytes, numbers, ...) by its typed encoding."""
    if isinstance(key, str):
        return 0, key
    encoding = _Encoding()
    _feed(encoding, key)
    return 1, encoding.data.hex()


def _feed(h: Any, value: Any) -> None:
    """Feed `value` to the hash `h` in a form that is unambiguous and independent of key order.

    Map keys are fed with their type, as values are: the bytes key b"k" and the text key "b'k'" differ."""
    array = _as_array(value)
    if array is not None:
        data = np.ascontiguousarray(array)
        header = f"{data.dtype.str}{list(data.shape)}".encode()
        h.update(b"A" + struct.pack("<Q", len(header)) + header + struct.pack("<Q", data.nbytes))
        h.update(data.tobytes())
    elif isinstance(value, Mapping):
        items = sorted(value.items(), key=lambda item: _key_order(item[0]))
        h.update(b"M" + struct.pack("<Q", len(items)))
        for key, item in items:
            _feed(h, key)
            _feed(h, item)
    elif isinstance(value, str | bytes | bytearray):
        raw = value.encode("utf-8", "surrogatepass") if isinstance(value, str) else bytes(value)
        h.update((b"S" if isinstance(value, str) else b"B") + struct.pack("<Q", len(raw)) + raw)
    elif isinstance(value, list | tuple):
        h.update(b"L" + struct.pack("<Q", len(value)))
        for item in value:
            _feed(h, item)
    else:  # None, bool, int, float: their repr, tagged with the type
        text = f"{type(value).__name__}:{value!r}".encode()
        h.update(b"V" + struct.pack("<Q", len(text)) + text)


def observation_sha256(observation: Mapping[str, Any], *, exclude: Iterable[str] = (OPENPI_PROMPT_KEY,)) -> str:
    """SHA-256 of an observation's fields other than `exclude` (its instruction).

    Promises: the same for equal observations whatever their key order or container (a dict decoded
    from openpi's wire format and the dict the client packed hash alike); arrays count with their
    dtype and shape; a changed pixel changes the hash.
    """
    skipped = set(exclude)
    h = hashlib.sha256(b"town-observation-v1\0")
    _feed(h, {k: v for k, v in observation.items() if k not in skipped})
    return h.hexdigest()


def observation_proprio(observation: Mapping[str, Any], keys: Sequence[str] = STATE_KEYS) -> tuple[float, ...]:
    """The state vector of the first of `keys` the observation holds, flattened; () when it holds none."""
    for key in keys:
        if key in observation:
            value = observation[key]
            array = _as_array(value)
            try:
                return tuple(np.asarray(array if array is not None else value, dtype=np.float64).ravel().tolist())
            except (TypeError, ValueError):
                return ()
    return ()


def parameter_sha256(module: Any) -> str:
    """SHA-256 of a torch module's `state_dict()` (names, dtypes, shapes and bytes, in name order)."""
    import torch  # bfloat16 has no numpy dtype; its bytes, viewed as uint8, do

    h = hashlib.sha256(b"town-state-dict-v1\0")
    for name, tensor in sorted(module.state_dict().items()):
        flat = tensor.detach().cpu().contiguous()
        _feed(h, name)
        _feed(h, f"{flat.dtype}{list(flat.shape)}")
        _feed(h, flat.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------
# The wrappers
# ---------------------------------------------------------------------------------------------


class _Inner:
    """The wrapped policy as a `FrozenPolicy`: called with the resolved prompt in the instruction's place."""

    def __init__(self, policy: Any, policy_id: str, sha256: str, verb: str, key: str) -> None:
        self.policy, self.policy_id, self.parameter_sha256 = policy, policy_id, sha256
        self._verb, self._key = verb, key
        self.last: Any = None

    def infer(self, observation: Mapping[str, Any], prompt: str) -> Sequence[float]:
        given = observation[self._key]
        # LeRobot batches carry the task as a list (one string per batch element).
        value: Any = [prompt] if isinstance(given, list) else (prompt,) if isinstance(given, tuple) else prompt
        self.last = getattr(self.policy, self._verb)({**observation, self._key: value})
        if self._verb == "infer":
            if not isinstance(self.last, Mapping) or "actions" not in self.last:
                raise UsageError("the wrapped policy's infer(obs) returned no 'actions' (openpi's BasePolicy does)")
            return cast("Sequence[float]", self.last["actions"])
        action = _as_array(self.last)
        action = np.asarray(self.last if action is None else action)
        # select_action on a batch of one: (1, D) is one action of D values.
        return cast("Sequence[float]", action[0] if action.ndim == 2 and action.shape[0] == 1 else action)

    def reset(self) -> None:
        reset = getattr(self.policy, "reset", None)
        if callable(reset):
            reset()


class _Wrapped:
    """What both wrappers share: the recorder, the open episode and its locked instruction."""

    _key: str

    def __init__(self, policy: Any, *, verb: str, out: str | Path, policy_id: str, parameter_sha256: str | None,
                 town: TownInterface | None, backend: str, episode_prefix: str) -> None:  # fmt: skip
        if not callable(getattr(policy, verb, None)):
            raise UsageError(f"the wrapped policy has no {verb}() method")
        digest = parameter_sha256 or _module_sha256(policy)
        self.town = town if town is not None else TownInterface(TownConfig(renderer="pi05"))
        self._inner = _Inner(policy, policy_id, digest, verb, self._key)
        # A flush per step: a killed process loses at most the call in flight.
        self.recorder = EpisodeRecorder(self.town, self._inner, out, backend=backend, flush_every=1)
        self._episode: RecordedEpisode | None = None
        self._instruction: str | None = None
        self._prefix, self._count = episode_prefix, 0
        self._meta: dict[str, Any] = {}

    @property
    def episode(self) -> RecordedEpisode | None:
        """The open episode (its route, prompt and step count), None between episodes."""
        return self._episode

    def start_episode(self, *, episode_id: str | None = None, **meta: Any) -> None:
        """Name the next episode and give its record's fields (suite, task, axis, cell, seed); optional."""
        if self._episode is not None:
            raise UsageError(f"episode {self._episode.episode_id} is still open; reset() ends it")
        self._meta = {"episode_id": episode_id, **meta}

    def _step(self, observation: Mapping[str, Any], instruction: Any) -> None:
        if not isinstance(instruction, str):
            raise UsageError(f"the instruction ({self._key!r}) must be a string, got {type(instruction).__name__}")
        if self._episode is None:
            meta = dict(self._meta)
            self._count += 1
            episode_id = meta.pop("episode_id", None) or f"{self._prefix}-{self._count:06d}"
            self._episode = self.recorder.start(instruction, episode_id=episode_id, **meta)
            self._instruction, self._meta = instruction, {}
        elif instruction != self._instruction:
            raise PromptLockError(f"episode {self._episode.episode_id}: the instruction changed within the episode "
                                  f"at step {self._episode.steps}; reset() ends it first")  # fmt: skip
        self._episode.act(observation, state_sha256=observation_sha256(observation, exclude=(self._key,)),
                          proprio=observation_proprio(observation))  # fmt: skip

    def reset(self, success: bool | None = None, **outcome: Any) -> None:
        """End the open episode (its record gets `success` and `outcome`'s fields); then reset the policy."""
        if self._episode is not None:
            episode, self._episode, self._instruction = self._episode, None, None
            episode.finish(success=success, **outcome)
        self._inner.reset()

    def close(self) -> None:
        """Close the trace (an open episode stays without its record, as after a crash)."""
        self.recorder.close()

    def __enter__(self) -> _Wrapped:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:  # fmt: skip
        self.recorder.__exit__(exc_type, exc, tb)


class WrappedPolicy(_Wrapped):
    """An openpi `BasePolicy` behind the gate: `infer(obs) -> dict`, `reset()`."""

    _key = OPENPI_PROMPT_KEY

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """The wrapped policy's reply to `obs` with `obs["prompt"]` resolved (once per episode); records the step."""
        if self._key not in obs:
            raise UsageError("the observation has no 'prompt': the gate resolves the instruction it carries")
        self._step(obs, obs[self._key])
        return dict(self._inner.last)


class WrappedLeRobotPolicy(_Wrapped):
    """A LeRobot policy behind the gate: `select_action(batch)` with the instruction in `batch["task"]`."""

    _key = LEROBOT_TASK_KEY

    def select_action(self, batch: Mapping[str, Any]) -> Any:
        """The wrapped policy's action for `batch` with its task resolved (once per episode); the step is recorded."""
        task = batch.get(self._key)
        if isinstance(task, list | tuple):
            if len(task) != 1:
                raise UsageError(f"batch['task'] holds {len(task)} tasks: the gate runs one episode at a time")
            task = task[0]
        self._step(batch, task)
        return self._inner.last


def _module_sha256(policy: Any) -> str:
    if not callable(getattr(policy, "state_dict", None)):
        raise UsageError("pass parameter_sha256: the policy's parameter hash (it has no state_dict() to hash)")
    return parameter_sha256(policy)


def wrap(policy: Any, *, out: str | Path, policy_id: str, parameter_sha256: str | None = None,
         town: TownInterface | None = None, backend: str | None = None,
         episode_prefix: str = "episode") -> WrappedPolicy | WrappedLeRobotPolicy:  # fmt: skip
    """`policy` behind the gate, recording to the trace `out` (which must not exist): a `WrappedPolicy`
    for an object with `infer` (openpi), a `WrappedLeRobotPolicy` for one with `select_action` (LeRobot).

    `policy_id` and `parameter_sha256` name the frozen policy in the trace (for a torch module the
    hash defaults to `parameter_sha256(policy)`); `town` is the interface (default: strict profile,
    `pi05` renderer, which passes the instruction's bytes as the prompt); `backend` names what runs
    the episodes in their records (default "openpi" or "lerobot"); episodes are numbered
    `<episode_prefix>-000001`, ... unless `start_episode(episode_id=...)` names one.
    """
    if callable(getattr(policy, "infer", None)):
        return WrappedPolicy(policy, verb="infer", out=out, policy_id=policy_id, parameter_sha256=parameter_sha256,
                             town=town, backend=backend or "openpi", episode_prefix=episode_prefix)  # fmt: skip
    if callable(getattr(policy, "select_action", None)):
        return WrappedLeRobotPolicy(policy, verb="select_action", out=out, policy_id=policy_id,
                                    parameter_sha256=parameter_sha256, town=town, backend=backend or "lerobot",
                                    episode_prefix=episode_prefix)  # fmt: skip
    raise UsageError("wrap() takes a policy with infer(obs) (openpi) or select_action(batch) (LeRobot)")
