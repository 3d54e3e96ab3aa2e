"""The per-episode stats of a v2.1 dataset (`meta/episodes_stats.jsonl`), checked before lerobot aggregates them.

lerobot 0.3.2 loads every line of `meta/episodes_stats.jsonl` when it opens a v2.1 dataset and aggregates them
(`lerobot.datasets.compute_stats.aggregate_stats`): each feature's `mean`, `std`, `min`, `max` and `count` are
stacked across episodes with numpy. An edited line (a stat missing, a feature's stats a string, a mean of the wrong
length, a count that is text) makes that crash with a KeyError, AttributeError, TypeError or ValueError deep inside
lerobot. The importer does not use the stats, but it reads the frames through lerobot, so it checks them first:
one line per episode of `meta/episodes.jsonl`, each with the five stats of each feature it has, every stat a list of
finite numbers of the feature's shape (`count` one positive integer), and stats of `observation.state` and
`action`, the features it imports.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from replay.lerobot.episodes import DatasetError, DatasetInfo, EpisodeMeta
from replay.lerobot.format import ACTION_FEATURE, EPISODE_INDEX, INFO_PATH, STATE_FEATURE
from replay.lerobot.tables import is_int, short_repr

# What `aggregate_feature_stats` reads of every feature's stats.
STATS = ("mean", "std", "min", "max", "count")
# lerobot keeps an image's (or a video frame's) stats per channel: shape (3, 1, 1).
IMAGE_DTYPES = frozenset({"image", "video"})
IMAGE_STATS_SHAPE = (3, 1, 1)


def check_episode_stats(path: Path, entries: Iterable[tuple[int, dict[str, Any]]], info: DatasetInfo,
                        metas: list[EpisodeMeta]) -> None:  # fmt: skip
    """Every episode's stats line of `path` (`entries`: line number, parsed object) is what lerobot can aggregate;
    `DatasetError` naming the file, line and field otherwise."""
    wanted = {m.index for m in metas}
    seen: dict[int, int] = {}
    for number, entry in entries:
        where = f"{path}:{number}"
        index, stats = entry.get(EPISODE_INDEX), entry.get("stats")
        if not is_int(index):
            raise DatasetError(where, EPISODE_INDEX, f"expected an episode index, found {short_repr(index)}")
        if index not in wanted:
            raise DatasetError(where, EPISODE_INDEX, f"stats of episode {index}, which meta/episodes.jsonl lacks")
        if index in seen:
            raise DatasetError(where, EPISODE_INDEX, f"episode {index}'s stats again (first on line {seen[index]})")
        seen[index] = number
        if not isinstance(stats, dict):
            raise DatasetError(where, "stats", f"expected an object of stats per feature, found {short_repr(stats)}")
        for feature in (STATE_FEATURE, ACTION_FEATURE):
            if feature not in stats:
                raise DatasetError(where, f"stats.{feature}", "missing: lerobot writes the stats of every feature")
        for feature, values in stats.items():
            _check_feature(where, feature, values, info)
    missing = sorted(wanted - set(seen))
    if missing:
        raise DatasetError(str(path), EPISODE_INDEX, f"no stats line for episode {missing[0]} "
                           f"({len(missing)} of {len(wanted)} episodes have none)")  # fmt: skip


def _check_feature(where: str, feature: str, values: object, info: DatasetInfo) -> None:
    """One feature's stats: the five stats, each of the shape lerobot computes for the feature's declared shape."""
    field = f"stats.{feature}"
    declared = info.features.get(feature)
    if declared is None:
        raise DatasetError(where, field, f"stats of a feature {INFO_PATH} does not declare")
    if not isinstance(values, dict):
        raise DatasetError(where, field, f"expected an object of {', '.join(STATS)}, found {short_repr(values)}")
    dtype, shape = declared
    expected = IMAGE_STATS_SHAPE if dtype in IMAGE_DTYPES else shape
    for name in STATS:
        if name not in values:
            raise DatasetError(where, field, f"missing '{name}' (lerobot aggregates {', '.join(STATS)})")
    for name, value in values.items():
        found = _shape(value)
        if found is None:
            raise DatasetError(where, f"{field}.{name}", f"expected a list of finite numbers, found "
                               f"{short_repr(value)}")  # fmt: skip
        if name == "count":
            if found != (1,) or not is_int(value[0]) or value[0] < 1:
                raise DatasetError(where, f"{field}.count", f"expected [N] with N a positive integer, found "
                                   f"{short_repr(value)}")  # fmt: skip
        elif found != expected:
            raise DatasetError(where, f"{field}.{name}", f"shape {list(found)}, the feature's stats have shape "
                               f"{list(expected)} ({INFO_PATH} declares shape {list(shape)})")  # fmt: skip


def _shape(value: object) -> tuple[int, ...] | None:
    """The shape of a non-empty, rectangular nested list of finite numbers (not booleans), else None."""
    if not isinstance(value, list) or not value:
        return None
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        return (len(value),) if all(math.isfinite(v) for v in value) else None
    inner = [_shape(v) for v in value]
    if inner[0] is None or any(s != inner[0] for s in inner):
        return None
    return (len(value), *inner[0])
