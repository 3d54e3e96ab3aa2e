"""Reading a logged LeRobot dataset from disk: v2.1 through lerobot 0.3.2 itself, v3.0 from its parquet layout.

`read_dataset(root)` returns every episode of the dataset with its frames (timestamp, `observation.state`, `action`),
its task string and the per-episode extras `success`, `scene` and `method` when the episode metadata carries them.
Everything is checked before anything is returned; a problem is a `DatasetError` whose one-line message names the
file and the field: `<file>: field '<field>': <problem>`.

v2.1 (`meta/info.json`, `meta/tasks.jsonl`, `meta/episodes.jsonl`, one `data/chunk-CCC/episode_EEEEEE.parquet` per
episode) is loaded with `lerobot.datasets.lerobot_dataset.LeRobotDataset`, after checks that guarantee lerobot finds
every file it wants locally (it would otherwise go to the Hub). v3.0 (`meta/info.json`, `meta/tasks.parquet`,
`meta/episodes/chunk-CCC/file-FFF.parquet`, `data/chunk-CCC/file-FFF.parquet` holding many episodes each) is read with
pyarrow: no v3 writer package is needed at run time.

This module reads `meta/info.json` and dispatches to the format's reader (`replay.lerobot.v21`, `replay.lerobot.v30`);
the format constants are in `replay.lerobot.format`, the result types in `replay.lerobot.episodes`, and what the
readers share in `replay.lerobot.tables`. The result types and the error are re-exported here.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from replay.lerobot.episodes import DatasetError, DatasetInfo, LoggedDataset, LoggedEpisode, LoggedFrame
from replay.lerobot.format import (
    ACTION_FEATURE,
    INFO_PATH,
    STATE_FEATURE,
    SUPPORTED_VERSIONS,
    V3_DATA_PATH,
    V21_CHUNKS_SIZE,
    V21_DATA_PATH,
    V21_VERSION,
)
from replay.lerobot.tables import is_int, short_repr
from replay.lerobot.v21 import read_v21
from replay.lerobot.v30 import read_v3
from schema.jsonsafe import loads_bounded

__all__ = ["DatasetError", "LoggedDataset", "LoggedEpisode", "LoggedFrame", "read_dataset"]


def read_dataset(root: Path) -> LoggedDataset:
    """Every episode of the LeRobot dataset at `root`, checked; `DatasetError` naming file and field otherwise."""
    root = Path(root)
    info = _read_info(root)
    if info.version == V21_VERSION:
        return read_v21(root, info)
    return read_v3(root, info)


# ---------------------------------------------------------------------------------------------
# meta/info.json
# ---------------------------------------------------------------------------------------------


def _read_json(path: Path) -> Any:
    """The parsed JSON of `path`; `DatasetError` when it is missing, unreadable or not JSON."""
    if not path.is_file():
        raise DatasetError(str(path), "<file>", "missing: not a LeRobot dataset")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise DatasetError(str(path), "<file>", f"cannot read: {type(err).__name__}: {err}") from err
    try:
        return loads_bounded(text, where=str(path), error=lambda e: DatasetError(e.where, e.field, e.problem))
    except json.JSONDecodeError as err:
        raise DatasetError(str(path), "<json>", f"not valid JSON at line {err.lineno} column {err.colno}") from err
    except ValueError as err:  # a number of more than 4300 digits: Python refuses to convert it
        raise DatasetError(str(path), "<json>", f"unreadable JSON: {str(err).split(';')[0]}") from err


def _names(path: Path, field: str, value: object, width: int) -> tuple[str, ...]:
    """A feature's column names (empty when it has none), one per value of its shape."""
    # lerobot writes a list of names; older datasets nest one list under a key ({"motors": [...]}).
    if isinstance(value, dict) and len(value) == 1:
        value = next(iter(value.values()))
    if value is None:
        return ()
    if not isinstance(value, list) or not all(isinstance(n, str) for n in value):
        raise DatasetError(str(path), field, f"expected a list of names, found {short_repr(value)}")
    if len(value) != width:
        raise DatasetError(str(path), field, f"{len(value)} names for shape [{width}]")
    return tuple(value)


def _read_info(root: Path) -> DatasetInfo:
    """`meta/info.json`, checked: a supported version, positive fps, 1-D state and action features."""
    path = root / INFO_PATH
    info = _read_json(path)
    if not isinstance(info, dict):
        raise DatasetError(str(path), "<json>", f"expected a JSON object, found a {type(info).__name__}")
    version = info.get("codebase_version")
    if version not in SUPPORTED_VERSIONS:
        shown = "missing" if version is None else f"{short_repr(version)} is not a supported version"
        raise DatasetError(str(path), "codebase_version", f"{shown} ({', '.join(SUPPORTED_VERSIONS)})")
    fps = info.get("fps")
    if not isinstance(fps, int | float) or isinstance(fps, bool) or not math.isfinite(fps) or fps <= 0:
        raise DatasetError(str(path), "fps", f"expected a positive number, found {short_repr(fps)}")
    robot_type = info.get("robot_type")
    if robot_type is not None and not isinstance(robot_type, str):
        raise DatasetError(str(path), "robot_type", f"expected a string or null, found {short_repr(robot_type)}")
    features = info.get("features")
    if not isinstance(features, dict):
        raise DatasetError(str(path), "features", f"expected an object, found {short_repr(features)}")
    widths: dict[str, int] = {}
    names: dict[str, tuple[str, ...]] = {}
    for key in (STATE_FEATURE, ACTION_FEATURE):
        feature = features.get(key)
        if not isinstance(feature, dict):
            raise DatasetError(str(path), f"features.{key}", f"missing: an imported dataset needs '{key}'")
        shape = feature.get("shape")
        if not (isinstance(shape, list) and len(shape) == 1 and is_int(shape[0]) and shape[0] > 0):
            raise DatasetError(
                str(path), f"features.{key}.shape", f"expected [N] with N > 0, found {short_repr(shape)}"
            )
        widths[key] = shape[0]
        names[key] = _names(path, f"features.{key}.names", feature.get("names"), shape[0])
    default_data = V21_DATA_PATH if version == V21_VERSION else V3_DATA_PATH
    data_path = info.get("data_path", default_data)
    if not isinstance(data_path, str):
        raise DatasetError(str(path), "data_path", f"expected a format string, found {short_repr(data_path)}")
    chunks_size = info.get("chunks_size", V21_CHUNKS_SIZE)
    if not is_int(chunks_size) or chunks_size <= 0:
        raise DatasetError(str(path), "chunks_size", f"expected a positive integer, found {short_repr(chunks_size)}")
    total = info.get("total_episodes")
    if total is not None and (not is_int(total) or total < 0):
        raise DatasetError(str(path), "total_episodes", f"expected a count, found {short_repr(total)}")
    video_path = info.get("video_path")
    video_keys = tuple(k for k, f in features.items() if isinstance(f, dict) and f.get("dtype") == "video")
    declared = {k: (f["dtype"], tuple(f["shape"])) for k, f in features.items()
                if isinstance(f, dict) and isinstance(f.get("dtype"), str) and isinstance(f.get("shape"), list)
                and all(is_int(n) and n >= 0 for n in f["shape"])}  # fmt: skip
    return DatasetInfo(path, version, float(fps), robot_type, widths, names, data_path, chunks_size, total,
                       video_path if isinstance(video_path, str) else None, video_keys, declared)  # fmt: skip
