"""What reading a LeRobot dataset returns and raises, and what its format readers pass between them.

`LoggedDataset` (episodes of `LoggedFrame`s) is the result; `DatasetError` the one error, its one-line message naming
the file and the field: `<file>: field '<field>': <problem>`. `DatasetInfo` (meta/info.json, checked) and
`EpisodeMeta` (one episode's metadata) are what `replay.lerobot.dataset` hands the v2.1 and v3.0 readers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from replay.lerobot.format import INSTRUCTION_STYLES, LANGUAGE_EVENTS
from schema.errors import FileFieldError


class DatasetError(FileFieldError):
    """A LeRobot dataset file is missing or unreadable, or one of its fields is wrong (one line: file and field)."""


@dataclass(frozen=True)
class LoggedFrame:
    """One logged frame: the command sent and the joint state logged with it."""

    index: int
    timestamp: float
    state: tuple[float, ...]
    action: tuple[float, ...]


@dataclass(frozen=True)
class LanguageRow:
    """One row of an episode's language annotations (`replay.lerobot.language`)."""

    # LANGUAGE_PERSISTENT or LANGUAGE_EVENTS.
    column: str
    role: str
    content: str
    style: str | None
    # Seconds since the episode started: the row's own (persistent) or its frame's (events).
    timestamp: float
    # The first frame that holds the row.
    frame: int

    @property
    def is_instruction(self) -> bool:
        """Whether the row instructs the policy (`INSTRUCTION_STYLES`, or a user's event without a style)."""
        if not self.content.strip():
            return False
        return self.style in INSTRUCTION_STYLES or (self.style is None and self.column == LANGUAGE_EVENTS
                                                    and self.role == "user")  # fmt: skip


@dataclass(frozen=True)
class LoggedEpisode:
    """One logged episode, its frames in order (frame `index` 0, 1, 2, ...)."""

    index: int
    task: str
    frames: tuple[LoggedFrame, ...]
    success: bool | None
    scene: str | None
    method: str | None
    # Its language annotations, when the dataset has the optional language columns.
    language: tuple[LanguageRow, ...] = ()


@dataclass(frozen=True)
class LoggedDataset:
    """A whole logged dataset, episodes in index order."""

    root: Path
    codebase_version: str
    fps: float
    robot_type: str | None
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    episodes: tuple[LoggedEpisode, ...]


@dataclass(frozen=True)
class DatasetInfo:
    """`meta/info.json`, checked: what every format reader needs from it."""

    path: Path
    version: str
    fps: float
    robot_type: str | None
    widths: dict[str, int]
    names: dict[str, tuple[str, ...]]
    data_path: str
    chunks_size: int
    total_episodes: int | None
    video_path: str | None
    video_keys: tuple[str, ...]
    # (dtype, shape) of every feature that declares both (what lerobot computes per-episode stats of).
    features: dict[str, tuple[str, tuple[int, ...]]] = field(default_factory=dict)


@dataclass(frozen=True)
class EpisodeMeta:
    """One episode as its metadata lists it."""

    index: int
    length: int
    tasks: tuple[str, ...]
    extras: dict[str, Any]
    # The metadata file that lists the episode, and the data file that holds its frames.
    source: Path
    data: Path
