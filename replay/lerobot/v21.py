"""LeRobot v2.1 datasets, read through lerobot 0.3.2 itself (after checks that keep it off the Hub)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from replay.lerobot.episodes import DatasetError, DatasetInfo, EpisodeMeta, LoggedDataset
from replay.lerobot.format import (
    EPISODE_INDEX,
    FRAME_COLUMNS,
    INFO_PATH,
    LENGTH,
    LOCAL_REPO_ID,
    TASK_INDEX,
    TASKS,
    TIMESTAMP,
    V21_EPISODES_PATH,
    V21_EPISODES_STATS_PATH,
    V21_TASKS_PATH,
)
from replay.lerobot.stats import check_episode_stats
from replay.lerobot.tables import (
    assemble_dataset,
    assemble_episode,
    check_episode_metas,
    episode_extras,
    first_line,
    format_path,
    frame_columns,
    is_int,
    parquet_rows,
    parquet_schema,
    read_table,
    rows_by_episode,
    short_repr,
    timestamp_problem,
    vector_column,
)
from schema.jsonsafe import loads_bounded


def _jsonl(path: Path) -> list[tuple[int, dict[str, Any]]]:
    """(line number, object) of each non-blank line of a JSON-lines file."""
    if not path.is_file():
        raise DatasetError(str(path), "<file>", "missing")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise DatasetError(str(path), "<file>", f"cannot read: {type(err).__name__}: {err}") from err
    entries = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            value = loads_bounded(line, where=f"{path}:{number}",
                                  error=lambda e: DatasetError(e.where, e.field, e.problem))  # fmt: skip
        except json.JSONDecodeError as err:
            raise DatasetError(f"{path}:{number}", "<json>", f"not valid JSON at column {err.colno}") from err
        except ValueError as err:  # a number of more than 4300 digits: Python refuses to convert it
            raise DatasetError(f"{path}:{number}", "<json>", f"unreadable JSON: {str(err).split(';')[0]}") from err
        if not isinstance(value, dict):
            raise DatasetError(f"{path}:{number}", "<json>", f"expected an object, found {short_repr(value)}")
        entries.append((number, value))
    return entries


def _v21_tasks(root: Path) -> dict[int, str]:
    """task_index -> task of `meta/tasks.jsonl`."""
    path = root / V21_TASKS_PATH
    tasks: dict[int, str] = {}
    for number, entry in _jsonl(path):
        index, task = entry.get(TASK_INDEX), entry.get("task")
        if not is_int(index) or index in tasks:
            raise DatasetError(f"{path}:{number}", TASK_INDEX, f"expected a new integer, found {short_repr(index)}")
        if not isinstance(task, str):
            raise DatasetError(f"{path}:{number}", "task", f"expected a string, found {short_repr(task)}")
        tasks[index] = task
    return tasks


def _v21_episodes(root: Path, info: DatasetInfo) -> list[EpisodeMeta]:
    """The episodes of `meta/episodes.jsonl`, checked, each with its data file."""
    path = root / V21_EPISODES_PATH
    if not path.is_file() and info.total_episodes == 0:
        raise DatasetError(str(info.path), "total_episodes", "0: the dataset is empty")
    metas = []
    for number, entry in _jsonl(path):
        where = f"{path}:{number}"
        index, length, tasks = entry.get(EPISODE_INDEX), entry.get(LENGTH), entry.get(TASKS, [])
        if not is_int(index) or index < 0:
            raise DatasetError(where, EPISODE_INDEX, f"expected an index >= 0, found {short_repr(index)}")
        if not is_int(length) or length < 1:
            raise DatasetError(where, LENGTH, f"expected a frame count >= 1, found {short_repr(length)}")
        if not isinstance(tasks, list) or not all(isinstance(t, str) for t in tasks):
            raise DatasetError(where, TASKS, f"expected a list of strings, found {short_repr(tasks)}")
        chunk = index // info.chunks_size
        data = root / format_path(info, info.data_path, "data_path", episode_chunk=chunk, episode_index=index)
        metas.append(EpisodeMeta(index, length, tuple(tasks), episode_extras(Path(where), f"episode {index}", entry),
                                 path, data))  # fmt: skip
    check_episode_metas(info, metas, path)
    return metas


def _v21_files(root: Path, info: DatasetInfo, metas: list[EpisodeMeta]) -> None:
    """Every file lerobot will open is here and readable, and holds what the metadata says (else it would try the
    Hub, or fail with an index error deep inside)."""
    indices = sorted(m.index for m in metas)
    if indices != list(range(len(indices))):
        gap = next(k for k, v in enumerate(indices) if k != v)
        raise DatasetError(str(root / V21_EPISODES_PATH), EPISODE_INDEX,
                           f"episodes are not numbered 0..{len(indices) - 1}: episode {gap} is missing")  # fmt: skip
    # lerobot loads and aggregates the per-episode stats of a v2.1 dataset (it does not need them for the frames).
    stats_path = root / V21_EPISODES_STATS_PATH
    check_episode_stats(stats_path, _jsonl(stats_path), info, metas)
    for meta in metas:
        rows = parquet_rows(meta.data)
        _check_frame_schema(meta.data, parquet_schema(meta.data), info)
        if rows != meta.length:
            problem = f"episode {meta.index} declares {meta.length} frames, {meta.data} holds {rows}"
            raise DatasetError(str(meta.source), LENGTH, problem)
        for key in info.video_keys:
            chunk = meta.index // info.chunks_size
            video = root / format_path(info, info.video_path or "", "video_path", episode_chunk=chunk,
                                       video_key=key, episode_index=meta.index)  # fmt: skip
            if not video.is_file():
                raise DatasetError(str(video), "<file>", f"missing: video '{key}' of episode {meta.index}")
    expected = {m.data.resolve() for m in metas}
    for stray in sorted((root / "data").rglob("*.parquet")):
        if stray.resolve() not in expected:
            raise DatasetError(str(stray), EPISODE_INDEX, f"a data file of no episode in {V21_EPISODES_PATH}")


def _check_frame_schema(path: Path, schema: pa.Schema, info: DatasetInfo) -> None:
    """The data file has every frame column, state and action of the declared width."""
    for name in FRAME_COLUMNS:
        if name not in schema.names:
            raise DatasetError(str(path), name, "missing column")
    for key, width in info.widths.items():
        kind = schema.field(key).type
        if pa.types.is_fixed_size_list(kind) and kind.list_size != width:
            raise DatasetError(str(path), key, f"rows of {kind.list_size} values, {INFO_PATH} declares shape [{width}]")


def _timestamp_problem(info: DatasetInfo, metas: list[EpisodeMeta]) -> DatasetError | None:
    """The first frame whose timestamp is not 1/fps after its predecessor's, within lerobot's tolerance."""
    for meta in metas:
        stamps = vector_column(meta.data, read_table(meta.data, [TIMESTAMP]), TIMESTAMP, np.float64)
        found = timestamp_problem(meta.data, meta.index, stamps, info.fps)
        if found is not None:
            return found
    return None


def read_v21(root: Path, info: DatasetInfo) -> LoggedDataset:
    """A v2.1 dataset, loaded by lerobot 0.3.2 once the files it opens are known to be sound."""
    tasks = _v21_tasks(root)
    metas = _v21_episodes(root, info)
    _v21_files(root, info, metas)
    # Imported here: lerobot (torch, datasets) takes seconds to import, and v3.0 reads never need it.
    from datasets.exceptions import DatasetGenerationError
    from datasets.utils.tqdm import are_progress_bars_disabled, disable_progress_bars, enable_progress_bars
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    # datasets draws a bar per internal pass over the files; the importer draws its own.
    quiet = are_progress_bars_disabled()
    disable_progress_bars()
    try:
        dataset = LeRobotDataset(LOCAL_REPO_ID, root=root)
    except ValueError as err:  # lerobot's check that timestamps are 1/fps apart within each episode, mostly
        found = _timestamp_problem(info, metas)
        if found is not None:
            raise found from err
        raise DatasetError(str(root / "data"), "<file>", f"lerobot cannot load the frames: {first_line(err)}") from err
    except (pa.ArrowException, DatasetGenerationError) as err:
        raise DatasetError(str(root / "data"), "<file>", f"lerobot cannot load the frames: {first_line(err)}") from err
    finally:
        if not quiet:
            enable_progress_bars()
    # What lerobot loaded is authoritative; the checks above only made sure it would load.
    tasks = {int(k): str(v) for k, v in dataset.meta.tasks.items()}
    table = dataset.hf_dataset.with_format("arrow")[:]
    frames = frame_columns(root / "data", table, info)
    rows = rows_by_episode(frames)
    episodes = []
    for meta in metas:
        # lerobot's episode entry is the episodes.jsonl line as written, extra keys included.
        entry = dataset.meta.episodes[meta.index]
        extras = episode_extras(meta.source, f"episode {meta.index}", entry)
        meta = EpisodeMeta(meta.index, int(entry[LENGTH]), meta.tasks, extras, meta.source, meta.data)
        mine = rows.get(meta.index, np.array([], dtype=np.int64))
        # Problems with an episode's frames name its own file, not the folder lerobot loaded.
        episodes.append(assemble_episode(meta, replace(frames, path=meta.data), mine, tasks, root / V21_TASKS_PATH))
    return assemble_dataset(root, info, episodes)
