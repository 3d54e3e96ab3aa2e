"""I2 on imported episodes (`town import lerobot`): each episode ran under its own dataset episode's route.

The importer writes, for dataset episode N, the episode record `episode_{N:06d}` with `backend_config.episode_index`
N, its logged `task`, and `route_origin`: "recorded" when the route is the deployed gate's route of input id "N"
(matched in `--routes`), "re_resolved" when the importer resolved the logged task again with the frozen
configuration (the route's `instruction` is then the task itself, and its `input_id` "N"). Two episodes whose routes
were exchanged (steps re-pointed, prompt hashes recomputed) pass every other I2 check: each route still has one
episode and every step matches its route's p*. What gives them away is that a route decided for another dataset
episode: its `input_id` is not the episode's index, or (re-resolved) its instruction is not the episode's task.

`verifier.scan` hands `ImportedRoutes.route_message` the raw message of every route of a file that holds steps or
episodes (only `input_id` and `instruction` are decoded, by msgspec, and kept), and calls `ImportedRoutes.findings`
for each episode record.
Episode records without `route_origin` (simulated, served, wrapped episodes) are not concerned.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import msgspec

from schema.records import Episode

# What the importer writes (`replay.lerobot.importer`): the dataset index in backend_config, the episode id from it.
EPISODE_INDEX_KEY = "episode_index"
EPISODE_ID_FORMAT = "episode_{index:06d}"


class _RouteFacts(msgspec.Struct, frozen=True):
    """The fields of a route message these checks read (the rest is skipped by the decoder: ~2 us a route)."""

    route_id: str
    input_id: str | None = None
    instruction: str | None = None


_DECODER = msgspec.json.Decoder(_RouteFacts)


@dataclass
class ImportedRoutes:
    """Route id -> (input id, instruction) of a file's routes, to check imported episodes against."""

    routes: dict[str, _RouteFacts] = field(default_factory=dict)

    def route_message(self, data: bytes) -> None:
        """Remember the input id and instruction of one route message (one whose route id, input id or
        instruction is not a string as the schema says is S1's to report, and is skipped here)."""
        try:
            facts = _DECODER.decode(data)
        except (msgspec.DecodeError, RecursionError):
            return
        self.routes[facts.route_id] = facts

    def findings(self, episode: Episode) -> list[str]:
        """I2 reasons why imported `episode` did not run under its own dataset episode's route (none for an episode
        that was not imported, or whose route was not logged before it: `verifier.scan` reports that already)."""
        if episode.route_origin is None:
            return []
        where = f"episode {episode.episode_id}"
        index = episode.backend_config.get(EPISODE_INDEX_KEY)
        if not isinstance(index, int) or isinstance(index, bool) or index < 0:
            return [f"{where}: imported ({episode.route_origin} route) but backend_config.{EPISODE_INDEX_KEY} is "
                    f"{index!r}, not a dataset episode index"]  # fmt: skip
        reasons = []
        if episode.episode_id != EPISODE_ID_FORMAT.format(index=index):
            reasons.append(f"{where}: backend_config.{EPISODE_INDEX_KEY} is {index}, but the importer names "
                           f"dataset episode {index} {EPISODE_ID_FORMAT.format(index=index)}")  # fmt: skip
        route = self.routes.get(episode.route_id)
        if route is None:
            return reasons
        if route.input_id != str(index):
            reasons.append(
                f"{where}: its route {episode.route_id} was decided for input_id {route.input_id!r}, not "
                f"for dataset episode {index} (input_id '{index}'): routes exchanged between episodes"
            )
        if episode.route_origin == "re_resolved" and route.instruction != episode.task:
            reasons.append(
                f"{where}: its re-resolved route {episode.route_id} resolved the instruction "
                f"{_short(route.instruction)}, not the episode's logged task {_short(episode.task)}"
            )
        return reasons


def _short(text: str | None) -> str:
    """`repr(text)`, cut to 60 characters for a one-line reason."""
    shown = repr(text)
    return shown if len(shown) <= 60 else shown[:57] + "..."
