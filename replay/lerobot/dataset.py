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
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from schema.errors import FileFieldError

SUPPORTED_VERSIONS = ("v2.1", "v3.0")
INFO_PATH = "meta/info.json"
# v2.1 layout (lerobot 0.3.2's names).
V21_TASKS_PATH = "meta/tasks.jsonl"
V21_EPISODES_PATH = "meta/episodes.jsonl"
V21_EPISODES_STATS_PATH = "meta/episodes_stats.jsonl"
V21_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_CHUNKS_SIZE = 1000
# v3.0 layout (lerobot-dataset 0.4's names).
V3_TASKS_PATH = "meta/tasks.parquet"
V3_EPISODES_GLOB = "meta/episodes/chunk-*/file-*.parquet"
V3_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V3_DATA_CHUNK, V3_DATA_FILE = "data/chunk_index", "data/file_index"
# pandas writes tasks.parquet with the task strings as its index; another writer may name the column.
V3_TASK_COLUMN = "task"
# Features and frame columns every importable dataset has.
STATE_FEATURE, ACTION_FEATURE = "observation.state", "action"
EPISODE_INDEX, FRAME_INDEX, TIMESTAMP, TASK_INDEX = "episode_index", "frame_index", "timestamp", "task_index"
LENGTH, TASKS = "length", "tasks"
# Per-episode extras a deployment may add to the episode metadata, with the type each must have.
EXTRAS: dict[str, type] = {"success": bool, "scene": str, "method": str}
# lerobot 0.3.2's default tolerance on the 1/fps spacing of timestamps (LeRobotDataset's `tolerance_s`).
LEROBOT_TOLERANCE_S = 1e-4
# lerobot wants a repo id even for a local root; it is used only to talk to the Hub, which a local read never does.
LOCAL_REPO_ID = "local/dataset"

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]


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
class LoggedEpisode:
    """One logged episode, its frames in order (frame `index` 0, 1, 2, ...)."""

    index: int
    task: str
    frames: tuple[LoggedFrame, ...]
    success: bool | None
    scene: str | None
    method: str | None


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
class _Info:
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


@dataclass(frozen=True)
class _EpisodeMeta:
    index: int
    length: int
    tasks: tuple[str, ...]
    extras: dict[str, Any]
    # The metadata file that lists the episode, and the data file that holds its frames.
    source: Path
    data: Path


@dataclass(frozen=True)
class _Frames:
    """The frame columns of one data table as numpy arrays."""

    path: Path
    episode: IntArray
    frame: IntArray
    timestamp: FloatArray
    task: IntArray
    matrices: dict[str, FloatArray]


def read_dataset(root: Path) -> LoggedDataset:
    """Every episode of the LeRobot dataset at `root`, checked; `DatasetError` naming file and field otherwise."""
    root = Path(root)
    info = _read_info(root)
    # The format readers import this module's helpers, so they are imported here, not at the top.
    if info.version == "v2.1":
        from replay.lerobot.v21 import _read_v21

        return _read_v21(root, info)
    from replay.lerobot.v30 import _read_v3

    return _read_v3(root, info)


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
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise DatasetError(str(path), "<json>", f"not valid JSON at line {err.lineno} column {err.colno}") from err


def _is_int(value: object) -> TypeGuard[int]:
    """Whether `value` is an int and not a bool."""
    return isinstance(value, int) and not isinstance(value, bool)


def _names(path: Path, field: str, value: object, width: int) -> tuple[str, ...]:
    """A feature's column names (empty when it has none), one per value of its shape."""
    # lerobot writes a list of names; older datasets nest one list under a key ({"motors": [...]}).
    if isinstance(value, dict) and len(value) == 1:
        value = next(iter(value.values()))
    if value is None:
        return ()
    if not isinstance(value, list) or not all(isinstance(n, str) for n in value):
        raise DatasetError(str(path), field, f"expected a list of names, found {_short(value)}")
    if len(value) != width:
        raise DatasetError(str(path), field, f"{len(value)} names for shape [{width}]")
    return tuple(value)


def _read_info(root: Path) -> _Info:
    """`meta/info.json`, checked: a supported version, positive fps, 1-D state and action features."""
    path = root / INFO_PATH
    info = _read_json(path)
    if not isinstance(info, dict):
        raise DatasetError(str(path), "<json>", f"expected a JSON object, found a {type(info).__name__}")
    version = info.get("codebase_version")
    if version not in SUPPORTED_VERSIONS:
        shown = "missing" if version is None else f"{_short(version)} is not a supported version"
        raise DatasetError(str(path), "codebase_version", f"{shown} ({', '.join(SUPPORTED_VERSIONS)})")
    fps = info.get("fps")
    if not isinstance(fps, int | float) or isinstance(fps, bool) or not math.isfinite(fps) or fps <= 0:
        raise DatasetError(str(path), "fps", f"expected a positive number, found {_short(fps)}")
    robot_type = info.get("robot_type")
    if robot_type is not None and not isinstance(robot_type, str):
        raise DatasetError(str(path), "robot_type", f"expected a string or null, found {_short(robot_type)}")
    features = info.get("features")
    if not isinstance(features, dict):
        raise DatasetError(str(path), "features", f"expected an object, found {_short(features)}")
    widths: dict[str, int] = {}
    names: dict[str, tuple[str, ...]] = {}
    for key in (STATE_FEATURE, ACTION_FEATURE):
        feature = features.get(key)
        if not isinstance(feature, dict):
            raise DatasetError(str(path), f"features.{key}", f"missing: an imported dataset needs '{key}'")
        shape = feature.get("shape")
        if not (isinstance(shape, list) and len(shape) == 1 and _is_int(shape[0]) and shape[0] > 0):
            raise DatasetError(str(path), f"features.{key}.shape", f"expected [N] with N > 0, found {_short(shape)}")
        widths[key] = shape[0]
        names[key] = _names(path, f"features.{key}.names", feature.get("names"), shape[0])
    default_data = V21_DATA_PATH if version == "v2.1" else V3_DATA_PATH
    data_path = info.get("data_path", default_data)
    if not isinstance(data_path, str):
        raise DatasetError(str(path), "data_path", f"expected a format string, found {_short(data_path)}")
    chunks_size = info.get("chunks_size", V21_CHUNKS_SIZE)
    if not _is_int(chunks_size) or chunks_size <= 0:
        raise DatasetError(str(path), "chunks_size", f"expected a positive integer, found {_short(chunks_size)}")
    total = info.get("total_episodes")
    if total is not None and (not _is_int(total) or total < 0):
        raise DatasetError(str(path), "total_episodes", f"expected a count, found {_short(total)}")
    video_path = info.get("video_path")
    video_keys = tuple(k for k, f in features.items() if isinstance(f, dict) and f.get("dtype") == "video")
    return _Info(path, version, float(fps), robot_type, widths, names, data_path, chunks_size, total,
                 video_path if isinstance(video_path, str) else None, video_keys)  # fmt: skip


def _format_path(info: _Info, pattern: str, field: str, **values: Any) -> str:
    """`pattern` filled with `values`; `DatasetError` on `field` of info.json when it does not fit them."""
    try:
        return pattern.format(**values)
    except (KeyError, IndexError, ValueError) as err:
        keys = ", ".join("{" + k + "}" for k in values)
        raise DatasetError(str(info.path), field, f"{pattern!r} is not a pattern over {keys}") from err


# ---------------------------------------------------------------------------------------------
# Shared: parquet tables, frame columns, assembling episodes
# ---------------------------------------------------------------------------------------------


def _short(value: object) -> str:
    """`repr(value)`, cut to 60 characters for a one-line message."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _first_line(err: BaseException) -> str:
    """The first line of an error's message (messages here are one line)."""
    lines = str(err).strip().splitlines()
    return lines[0] if lines else type(err).__name__


def _parquet_schema(path: Path) -> pa.Schema:
    """The schema of the parquet file `path`; `DatasetError` when it is missing or unreadable (e.g. truncated)."""
    if not path.is_file():
        raise DatasetError(str(path), "<file>", "missing")
    try:
        return pq.read_schema(path)
    except (pa.ArrowException, OSError) as err:
        raise DatasetError(str(path), "<file>", f"not a readable parquet file: {_first_line(err)}") from err


def _parquet_rows(path: Path) -> int:
    """The row count of the parquet file `path`, from its footer."""
    _parquet_schema(path)
    try:
        rows: int = pq.read_metadata(path).num_rows
    except (pa.ArrowException, OSError) as err:
        raise DatasetError(str(path), "<file>", f"not a readable parquet file: {_first_line(err)}") from err
    return rows


def _read_table(path: Path, required: Sequence[str], optional: Iterable[str] = ()) -> pa.Table:
    """The `required` columns of `path` and those of `optional` it has; `DatasetError` for a missing column."""
    schema = _parquet_schema(path)
    for name in required:
        if name not in schema.names:
            raise DatasetError(str(path), name, "missing column")
    columns = [*required, *(n for n in optional if n in schema.names and n not in required)]
    try:
        return pq.read_table(path, columns=columns)
    except (pa.ArrowException, OSError) as err:
        raise DatasetError(str(path), "<file>", f"not a readable parquet file: {_first_line(err)}") from err


def _vector(path: Path, table: pa.Table, name: str, dtype: type[np.int64] | type[np.float64]) -> Any:
    """The scalar column `name` as a numpy array of `dtype`, without nulls."""
    column = table.column(name)
    if column.null_count:
        raise DatasetError(str(path), name, f"{column.null_count} null values")
    kind = column.type
    numeric = (
        pa.types.is_integer(kind) if dtype is np.int64 else pa.types.is_integer(kind) or pa.types.is_floating(kind)
    )
    if not numeric:
        raise DatasetError(str(path), name, f"expected {'integers' if dtype is np.int64 else 'numbers'}, found {kind}")
    return np.asarray(column.to_numpy(), dtype=dtype)


def _matrix(path: Path, table: pa.Table, name: str, width: int) -> FloatArray:
    """The list column `name` as an (rows, width) float64 array, every row of exactly `width` numbers."""
    column = table.column(name)
    array = column.combine_chunks() if column.num_chunks != 1 else column.chunk(0)
    kind = array.type
    if array.null_count:
        raise DatasetError(str(path), name, f"{array.null_count} null rows")
    if pa.types.is_fixed_size_list(kind):
        if kind.list_size != width:
            raise DatasetError(
                str(path), name, f"rows of {kind.list_size} values, {INFO_PATH} declares shape [{width}]"
            )
    elif pa.types.is_list(kind) or pa.types.is_large_list(kind):
        lengths = np.asarray(pc.list_value_length(array).to_numpy(zero_copy_only=False))
        wrong = np.flatnonzero(lengths != width)
        if wrong.size:
            row = int(wrong[0])
            raise DatasetError(
                str(path), name, f"row {row} has {lengths[row]} values, {INFO_PATH} declares shape [{width}]"
            )
    else:
        raise DatasetError(str(path), name, f"expected a list of numbers per frame, found {kind}")
    values = array.flatten()
    if not (pa.types.is_floating(values.type) or pa.types.is_integer(values.type)):
        raise DatasetError(str(path), name, f"expected numbers, found {values.type}")
    if values.null_count:
        raise DatasetError(str(path), name, f"{values.null_count} null values")
    return np.asarray(values.to_numpy(zero_copy_only=False), dtype=np.float64).reshape(-1, width)


def _frames(path: Path, table: pa.Table, info: _Info) -> _Frames:
    """The frame columns of one data table, checked for type and width."""
    return _Frames(
        path=path,
        episode=_vector(path, table, EPISODE_INDEX, np.int64),
        frame=_vector(path, table, FRAME_INDEX, np.int64),
        timestamp=_vector(path, table, TIMESTAMP, np.float64),
        task=_vector(path, table, TASK_INDEX, np.int64),
        matrices={key: _matrix(path, table, key, width) for key, width in info.widths.items()},
    )


FRAME_COLUMNS = (EPISODE_INDEX, FRAME_INDEX, TIMESTAMP, TASK_INDEX, STATE_FEATURE, ACTION_FEATURE)


def _rows_by_episode(frames: _Frames) -> dict[int, IntArray]:
    """Row numbers of each episode in `frames`, in stored order."""
    order = np.argsort(frames.episode, kind="stable")
    keys, starts = np.unique(frames.episode[order], return_index=True)
    bounds = [*starts.tolist(), len(order)]
    return {int(k): order[bounds[i] : bounds[i + 1]] for i, k in enumerate(keys.tolist())}


def _non_finite(values: FloatArray) -> tuple[int, str] | None:
    """(first row, "NaN" or "an infinite value") of `values`, or None when every value is finite."""
    bad = ~np.isfinite(values)
    if not bad.any():
        return None
    row = int(np.flatnonzero(bad.reshape(len(values), -1).any(axis=1))[0])
    return row, "NaN" if np.isnan(values[row]).any() else "an infinite value"


def _episode(
    meta: _EpisodeMeta, frames: _Frames, rows: IntArray, tasks: dict[int, str], tasks_path: Path
) -> LoggedEpisode:
    """One episode's frames, checked against its metadata."""
    where, i = str(frames.path), meta.index
    if len(rows) != meta.length:
        raise DatasetError(
            str(meta.source), LENGTH, f"episode {i} declares {meta.length} frames, {where} holds {len(rows)}"
        )
    frame_index = frames.frame[rows]
    wrong = np.flatnonzero(frame_index != np.arange(len(rows)))
    if wrong.size:
        k = int(wrong[0])
        raise DatasetError(where, FRAME_INDEX, f"episode {i}: row {k} of the episode has frame_index {frame_index[k]}, "
                           f"expected {k} (frames out of order or duplicated)")  # fmt: skip
    task_index = frames.task[rows]
    changed = np.flatnonzero(task_index != task_index[0]) if len(rows) else np.array([], dtype=np.int64)
    if changed.size:
        k = int(changed[0])
        raise DatasetError(where, TASK_INDEX, f"episode {i} frame {k}: task_index {task_index[k]} after "
                           f"{task_index[0]}; an episode runs under one task")  # fmt: skip
    task = tasks.get(int(task_index[0])) if len(rows) else (meta.tasks[0] if meta.tasks else None)
    if task is None:
        shown = int(task_index[0]) if len(rows) else None
        raise DatasetError(where, TASK_INDEX, f"episode {i} frame 0: task_index {shown} names no task in {tasks_path}")
    if meta.tasks and task not in meta.tasks:
        raise DatasetError(str(meta.source), TASKS, f"episode {i} lists {list(meta.tasks)}, its frames run {task!r}")
    timestamps = frames.timestamp[rows]
    bad = _non_finite(timestamps)
    if bad is not None:
        raise DatasetError(where, TIMESTAMP, f"episode {i} frame {bad[0]}: {bad[1]}")
    columns = {}
    for key, matrix in frames.matrices.items():
        values = matrix[rows]
        bad = _non_finite(values)
        if bad is not None:
            raise DatasetError(where, key, f"episode {i} frame {bad[0]}: {bad[1]}")
        columns[key] = values.tolist()
    logged = tuple(
        LoggedFrame(index=k, timestamp=t, state=tuple(s), action=tuple(a))
        for k, (t, s, a) in enumerate(
            zip(timestamps.tolist(), columns[STATE_FEATURE], columns[ACTION_FEATURE], strict=True)
        )
    )
    return LoggedEpisode(index=i, task=task, frames=logged, success=meta.extras.get("success"),
                         scene=meta.extras.get("scene"), method=meta.extras.get("method"))  # fmt: skip


def _extras(path: Path, where: str, values: dict[str, Any]) -> dict[str, Any]:
    """The episode extras of `values` (None where absent), each of its declared type."""
    for name, kind in EXTRAS.items():
        value = values.get(name)
        if value is not None and (not isinstance(value, kind) or (kind is not bool and isinstance(value, bool))):
            raise DatasetError(str(path), name, f"{where}: expected {kind.__name__} or null, found {_short(value)}")
    return {name: values.get(name) for name in EXTRAS}


def _dataset(root: Path, info: _Info, episodes: list[LoggedEpisode]) -> LoggedDataset:
    """The dataset of `episodes`, in index order."""
    return LoggedDataset(
        root=root,
        codebase_version=info.version,
        fps=info.fps,
        robot_type=info.robot_type,
        state_names=info.names[STATE_FEATURE],
        action_names=info.names[ACTION_FEATURE],
        episodes=tuple(sorted(episodes, key=lambda e: e.index)),
    )


def _check_metas(info: _Info, metas: list[_EpisodeMeta], listing: Path) -> None:
    """At least one episode, no index twice, and as many as info.json's `total_episodes` says."""
    if not metas:
        raise DatasetError(str(listing), EPISODE_INDEX, "no episodes: the dataset is empty")
    seen: set[int] = set()
    for meta in metas:
        if meta.index in seen:
            raise DatasetError(str(meta.source), EPISODE_INDEX, f"episode {meta.index} is listed twice")
        seen.add(meta.index)
    if info.total_episodes is not None and info.total_episodes != len(metas):
        raise DatasetError(str(info.path), "total_episodes",
                           f"{info.total_episodes}, but {listing} lists {len(metas)} episodes")  # fmt: skip
