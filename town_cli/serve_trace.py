"""The trace of a `town serve` run: one file, many concurrent episodes, every record flushed as written.

`EpisodeRecorder` runs one episode at a time and asks the policy itself; a proxy relays many
clients at once and its actions come from the upstream server. `ServeRecorder` writes the same
records (the run header naming the frozen policy, each episode's route before its first step, one
step per request with the action chunk, the episode record with its outcome), interleaved across
connections, each flushed to the operating system before the reply goes back: a killed proxy leaves
a trace `town trace recover` completes, holding every action a client received. All calls come from
the event loop's thread.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

from schema.errors import NonFiniteActionError
from schema.records import Episode, PolicyInfo, RunHeader, Scalar, Step
from schema.writer import TraceWriter
from town_core.interface import Resolution, TownInterface

# Which rule opened an episode, and which closed it (the episode record's backend_config).
OPENED_BY_CONTROL, OPENED_BY_PROMPT = "control_frame", "prompt_change"
# "protocol_error": the client broke the protocol (the proxy refused its frame and closed the connection).
CLOSED_BY = ("episode_end", "episode_start", "prompt_change", "disconnect", "upstream_error", "protocol_error",
             "shutdown")  # fmt: skip


@dataclass
class ServeEpisode:
    """One open episode of one connection."""

    episode_id: str
    # The connection's number (1, 2, ... in the order clients connected).
    connection: int
    # OPENED_BY_CONTROL (an `episode_start` frame) or OPENED_BY_PROMPT (a new prompt without one).
    opened_by: str
    # The instruction l the client sent (None until the first frame of an explicit episode).
    instruction: str | None = None
    # The episode's one route, once resolved.
    resolution: Resolution | None = None
    steps: int = 0
    # Monotonic time of the first step, for the steps' timestamps.
    started: float | None = None
    # SHA-256 of the upstream's metadata frame on this connection.
    metadata_sha256: str = ""
    extra: dict[str, Scalar] = field(default_factory=dict)


class ServeRecorder:
    """Writes one proxy run's trace (see the module docstring)."""

    def __init__(self, town: TownInterface, path: str | Path, policy: PolicyInfo, *, backend: str,
                 upstream: str) -> None:  # fmt: skip
        self.header: RunHeader = town.trace_header(policy=policy)
        self.policy = policy
        self.backend, self.upstream = backend, upstream
        self.path = Path(path)
        self.writer = TraceWriter(path, self.header, flush_every=1)
        self._ids: set[str] = set()
        self.episodes = 0

    def reserve(self, episode_id: str) -> bool:
        """Claim `episode_id` for this run; False when an episode of the run already has it."""
        if episode_id in self._ids:
            return False
        self._ids.add(episode_id)
        return True

    def route(self, episode: ServeEpisode, resolution: Resolution) -> None:
        """Write the episode's route (before its first step)."""
        self.writer.write(resolution.route)
        episode.resolution = resolution

    def step(self, episode: ServeEpisode, action: tuple[float, ...], shape: tuple[int, ...] | None, *,
             state_sha256: str, proprio: tuple[float, ...]) -> None:  # fmt: skip
        """Write the episode's next step: the action chunk the upstream returned for one request."""
        assert episode.resolution is not None
        for index, value in enumerate(action):
            if not math.isfinite(value):
                raise NonFiniteActionError(episode.episode_id, episode.steps, index, value)
        now = time.monotonic()
        if episode.started is None:
            episode.started = now
        self.writer.write(Step(
            episode_id=episode.episode_id,
            route_id=episode.resolution.route.route_id,
            t=episode.steps,
            prompt_sha256=episode.resolution.prompt_sha256,
            action=action,
            action_shape=shape,
            state_sha256=state_sha256,
            proprio=proprio,
            timestamp=now - episode.started,
            generator=self.policy.policy_id,
            generator_sha256=self.policy.parameter_sha256,
        ))  # fmt: skip
        episode.steps += 1

    def finish(self, episode: ServeEpisode, *, closed_by: str, success: bool | None) -> Episode | None:
        """Write the episode record; None (nothing written) for an episode that never resolved a route.

        An episode in which no step ran has no outcome to judge (I2): its `success` is None whatever the client
        or an upstream error said, and `backend_config["unjudged"]` says what was dropped."""
        if episode.resolution is None:
            return None
        config: dict[str, Scalar] = {
            "opened_by": episode.opened_by,
            "closed_by": closed_by,
            "connection": episode.connection,
            "upstream": self.upstream,
            "upstream_metadata_sha256": episode.metadata_sha256,
            **episode.extra,
        }
        if episode.steps == 0 and success is not None:
            config["unjudged"] = f"no step ran; {closed_by} said success {str(success).lower()}"
            success = None
        record = self.writer.write(Episode(
            episode_id=episode.episode_id,
            route_id=episode.resolution.route.route_id,
            backend=self.backend,
            steps=episode.steps,
            success=success,
            backend_config=config,
        ))  # fmt: skip
        self.episodes += 1
        return record

    def close(self) -> None:
        """Close the trace (`TraceEnd`, compaction)."""
        self.writer.close()

    def abort(self) -> None:
        """Leave the trace as a killed proxy would: every record written, no `TraceEnd`."""
        self.writer.abort()
