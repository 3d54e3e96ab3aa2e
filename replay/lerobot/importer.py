"""`town import lerobot`: a logged LeRobot dataset (PiPER episodes behind the TOWN gate) as a town trace.

Per episode, in index order, the trace holds what `town_core.recording` writes for a simulated one: the episode's
route, then one step per frame (the logged command as `action`, the logged joint state as `proprio`, its float64
little-endian bytes hashed as `state_sha256`, the frame's `timestamp`), then the episode record, each at its MCAP log
time on the episode's own clock (`schema.clock`: the episode's start on the trace's timeline, plus the frame's
logged timestamp; the route and the episode record at the episode's first and last frame). The route comes from
the route trace the deployed gate wrote (matched by `input_id == str(episode index)`, `route_origin` "recorded") or,
without one, is resolved again from the logged task with the frozen configuration ("re_resolved").

Every step's `prompt_sha256` is the hash of the prompt the policy received, which the dataset logs as the task
string: the header's renderer applied to it. It is never taken from the route, so that a route whose prompt differs
from what the robot ran is imported as logged and `town verify` reports it under I2; the importer lists such episodes
in `ImportResult.prompt_mismatches`.

A dataset with LeRobot's language columns (`replay.lerobot.language`) also gets a route per instruction row of an
episode (a subtask, a user's interjection), written after the episode's own route with input id
`<episode index>/<column>/<k>`: resolved with the frozen configuration, or, with a route trace, the route of that
input id it holds (rows without one are counted in `ImportResult.language_unrouted`). No step runs under them: they
record what the gate decides for each instruction the episode was given.

With `foxglove=True` (`--foxglove`) the trace also carries the optional Foxglove channels (`replay.foxglove_frames`):
per frame the end-effector's pose (`world` -> `ee`), computed from the logged joint state by forward kinematics on
the PiPER MuJoCo model (`replay.piper.ee_poses`, the kinematics `town replay` compares with), the path so far every
`PATH_EVERY` frames and at the episode's last frame, each at its frame's log time; and each route as a log line.
When the logged actions are the PiPER's joint commands (in the state's layout), each pose message also holds the
replayed pose (`world` -> `ee_replayed`): the commands replayed on the model from the first logged state, as
`town replay` replays them, so that Foxglove shows where the arm and the model part.
"""

from __future__ import annotations

import hashlib
import os
import re
import sys
import uuid
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from replay.foxglove_frames import PATH_EVERY, PoseChannels, Write, pose_of
from replay.lerobot.dataset import LoggedDataset, LoggedEpisode, read_dataset
from replay.lerobot.episodes import LanguageRow
from replay.lerobot.format import ACTION_FEATURE, INFO_PATH, STATE_FEATURE
from replay.piper_report import STATE_NAMES
from schema.clock import EpisodeClock
from schema.constants import TOPIC_FOXGLOVE_ROUTE_LOG
from schema.errors import DataError, TraceError, UsageError
from schema.foxglove import FoxgloveMessage, route_log, time_of_ns
from schema.hashing import sha256_bytes, sha256_file, sha256_text
from schema.outputs import OutputError, check_file_output, publish
from schema.reader import iter_trace
from schema.records import Episode, PolicyInfo, Route, RunHeader, Step
from schema.writer import TraceWriter
from town_core.config import TownConfig
from town_core.interface import TownInterface
from town_core.render import prompt_renderer

if TYPE_CHECKING:
    from replay.piper import PiperModel

BACKEND = "lerobot"
DEFAULT_RENDERER = "pi05"
# Episode ids follow LeRobot's own file naming (episode_000042).
EPISODE_ID = "episode_{index:06d}"
# Hash prefixes shown in messages.
SHORT_HASH = 12
# Records per zstd chunk: the output is a temporary file until it is complete, so a flush per record (the writer's
# crash-safe default) would only cost time.
FLUSH_EVERY = 4096
_SHA256 = re.compile(r"[0-9a-f]{64}")


class RouteMatchError(DataError):
    """A dataset episode has no route, or more than one, in the route trace."""


@dataclass(frozen=True)
class ImportResult:
    """What an import wrote."""

    out: Path
    episodes: int
    steps: int
    # Episodes whose route came from the route trace, and episodes whose route was resolved again.
    matched: int
    re_resolved: int
    # One line per episode whose logged prompt differs from its route's p*: "episode N: ..." with both short hashes.
    prompt_mismatches: tuple[str, ...]
    # Episodes left out because their logged `method` is not the one selected.
    skipped: int = 0
    # Routes of the episodes' language annotations (instruction rows of `language_persistent`/`language_events`),
    # and instruction rows with no route in the route trace (--routes only).
    language_routes: int = 0
    language_unrouted: int = 0
    # Why `town replay` cannot replay these episodes on the PiPER model (another robot_type, or not the PiPER's 7
    # values a frame), naming meta/info.json and the field; None for a PiPER dataset. The import itself is whole:
    # routes, steps and outcomes verify and report as any arm's.
    not_piper: str | None = None


def import_lerobot(
    root: Path,
    out: Path,
    *,
    routes: Path | None = None,
    config: TownConfig | None = None,
    policy_id: str | None = None,
    policy_sha256: str | None = None,
    force: bool = False,
    progress: bool = True,
    town: TownInterface | None = None,
    method: str | None = None,
    foxglove: bool = False,
    model: Path | None = None,
) -> ImportResult:
    """Write the LeRobot dataset at `root` as the trace `out`; nothing is written unless the whole import succeeds.

    With `routes`, the header and the routes come from that route trace (whose header must name the policy);
    without, from `town` (or `TownInterface(config or TownConfig(renderer="pi05"))`) with the policy given by
    `policy_id` and `policy_sha256`. With `method`, only the episodes whose logged `method` extra is that
    method are imported (a trace holds one method: import a mixed dataset once per method). With `foxglove`, the
    end-effector pose and path (forward kinematics of each logged state on the PiPER model `model`, default
    piper-control's) and a log line per route go to the optional Foxglove channels.
    `DatasetError`/`DataError` for bad data, `UsageError` for misuse.
    """
    root, out = Path(root), Path(out)
    if model is not None and not foxglove:
        raise UsageError("--model needs --foxglove (the model gives the end-effector poses)")
    _check_output(out, force, (root, routes, model))
    piper = _load_piper(model) if foxglove else None  # a bad model is an error before the dataset is read
    policy = _policy_option(policy_id, policy_sha256)
    if routes is not None and (config is not None or town is not None):
        raise UsageError("a route trace brings its own configuration: pass either --routes or a configuration")
    if config is not None and town is not None:
        raise UsageError("pass a configuration or an interface, not both")
    if routes is None and policy is None:
        raise UsageError("pass --policy and --policy-sha256, or --routes with a trace whose header names the policy")
    dataset = read_dataset(root)
    skipped = 0
    if method is not None:
        kept = tuple(e for e in dataset.episodes if e.method == method)
        if not kept:
            found = sorted({str(e.method) for e in dataset.episodes})
            raise UsageError(f"--method {method}: no episode of {root} logs that method (found: {', '.join(found)})")
        skipped = len(dataset.episodes) - len(kept)
        dataset = replace(dataset, episodes=kept)
        if config is not None:
            config = replace(config, method=method)
    replays = piper is not None and _check_piper_data(dataset, piper)
    language: list[list[Route]]
    if routes is not None:
        header, recorded = _read_routes(Path(routes), policy)
        if method is not None and header.method != method:
            raise UsageError(f"--method {method}: the route trace's run header says method {header.method}")
        plan = _match_routes(dataset, recorded, Path(routes))
        by_input = {r.input_id: r for r in recorded if r.input_id is not None}
        language = [[by_input[i] for i in _language_ids(e) if i in by_input] for e in dataset.episodes]
        # The routes keep the deployed gate's ids and numbering; the verifier checks them for uniqueness.
        header = header.model_copy(update={"routes_copied": True})
        origin = "recorded"
    else:
        assert policy is not None
        town = town or TownInterface(config or TownConfig(renderer=DEFAULT_RENDERER),
                                     run_id=dataset_run_id(dataset.root, method))
        header = town.trace_header(policy=policy)
        plan, language = [], []
        for e in dataset.episodes:  # resolved in the order they are written: route ids count up in file order
            plan.append(town.resolve(e.task, input_id=str(e.index)).route)
            language.append([town.resolve(row.content, input_id=i).route for i, row in _language_rows(e)])
        origin = "re_resolved"
    mismatches = _write(dataset, header, plan, language, origin, out, progress, force, piper, replays)
    steps = sum(len(e.frames) for e in dataset.episodes)
    count = len(dataset.episodes)
    matched = count if origin == "recorded" else 0
    routed = sum(len(r) for r in language)
    rows = sum(len(_language_ids(e)) for e in dataset.episodes)
    return ImportResult(out, count, steps, matched, count - matched, tuple(mismatches), skipped, routed,
                        rows - routed, _not_piper(dataset))  # fmt: skip


def _not_piper(dataset: LoggedDataset) -> str | None:
    """Why the dataset's episodes are not the PiPER's, which `town replay` replays (`replay.logged`), or None."""
    from replay.logged import PIPER_WIDTH, is_piper_robot_type

    info = dataset.root / INFO_PATH
    if not is_piper_robot_type(dataset.robot_type):
        return f"{info}: field 'robot_type': {dataset.robot_type!r} is not the AgileX PiPER"
    for feature in (STATE_FEATURE, ACTION_FEATURE):
        widths = sorted({len(f.state if feature == STATE_FEATURE else f.action) for e in dataset.episodes
                         for f in e.frames} - {PIPER_WIDTH})  # fmt: skip
        if widths:
            return (f"{info}: field 'features.{feature}.shape': {widths[0]} values a frame, not the PiPER's "
                    f"{PIPER_WIDTH}")  # fmt: skip
    return None


def _load_piper(model: Path | None) -> PiperModel:
    """The PiPER model the end-effector poses are computed on (`replay.piper.load_piper_model`)."""
    from replay.piper import load_piper_model

    return load_piper_model(model)


def _check_piper_data(dataset: LoggedDataset, piper: PiperModel) -> bool:
    """Whether the logged commands replay on the arm: every action in the state's 7-layout (7 values, named as the
    state's columns or unnamed). `UsageError` unless every frame's state is the PiPER's 7-layout (what forward
    kinematics takes), or when the commands would replay but the dataset's fps is beyond the model's timestep."""
    from replay.piper import simulate

    widths = sorted({len(f.state) for e in dataset.episodes for f in e.frames} - {len(STATE_NAMES)})
    if widths:
        raise UsageError(f"{dataset.root / INFO_PATH}: field 'features.{STATE_FEATURE}.shape': --foxglove needs the "
                         f"PiPER's {len(STATE_NAMES)} joint values per frame ({', '.join(STATE_NAMES)}), found "
                         f"{widths[0]}")  # fmt: skip
    frames = [f for e in dataset.episodes for f in e.frames]
    if not frames or any(len(f.action) != len(STATE_NAMES) for f in frames):
        return False
    if dataset.action_names and dataset.state_names and dataset.action_names != dataset.state_names:
        return False  # another action space (an end-effector pose, say) of the same width
    simulate(piper, [frames[0].action], dataset.fps)  # the fps check of every episode's replay, before writing
    return True


Poses = tuple[np.ndarray, np.ndarray]


def _episode_poses(piper: PiperModel, episode: LoggedEpisode, fps: float, replays: bool) -> tuple[Poses, Poses | None]:
    """The end-effector poses of the episode's logged states and (with `replays`) of its commands replayed on the
    model from the first logged state (positions T x 3, quaternions T x 4 w-first; `replay.piper.ee_poses`)."""
    from replay.piper import ee_poses, simulate

    states = np.array([f.state for f in episode.frames], dtype=np.float64)
    if not replays:
        return ee_poses(piper, states), None
    actions = np.array([f.action for f in episode.frames], dtype=np.float64)
    return ee_poses(piper, states), ee_poses(piper, simulate(piper, actions, fps, initial_state=states[0]))


def _foxglove(writer: TraceWriter, log_time_ns: int) -> Write:
    """Writes a Foxglove message at `log_time_ns`."""

    def write(topic: str, message: FoxgloveMessage) -> None:
        writer.write_foxglove(topic, message, log_time_ns)

    return write


def _language_rows(episode: LoggedEpisode) -> list[tuple[str, LanguageRow]]:
    """The episode's instruction rows with their route input ids: `<episode index>/<column>/<k>`, k counting the
    column's instruction rows of the episode from 0."""
    counts: dict[str, int] = {}
    found = []
    for row in episode.language:
        if row.is_instruction:
            k = counts.get(row.column, 0)
            counts[row.column] = k + 1
            found.append((f"{episode.index}/{row.column}/{k}", row))
    return found


def _language_ids(episode: LoggedEpisode) -> list[str]:
    return [i for i, _ in _language_rows(episode)]


def _check_output(out: Path, force: bool, inputs: tuple[Path | None, ...]) -> None:
    """`out` may be written: not a folder, absent unless `force`, in an existing folder, not an input
    (`schema.outputs.check_file_output`), and not inside the dataset folder `inputs[0]` (whose files
    are all inputs: `--force` would replace one, e.g. its meta/info.json)."""
    root = inputs[0]
    if root is not None and os.path.realpath(out).startswith(os.path.realpath(root).rstrip(os.sep) + os.sep):
        raise OutputError(out, f"lies inside the dataset folder {root}; an output never replaces an input")
    check_file_output(out, force=force, inputs=inputs)


def dataset_run_id(root: Path, method: str | None = None) -> str:
    """The run id of a re-resolving import: `import-` and 16 hex digits of the SHA-256 of the dataset's `meta/` and
    `data/` files (and the `--method` filter), so that one dataset imported twice, under any configuration, has
    one run and one set of episode ids, and an audit database loads its episodes once (`verifier.db_repeats`)."""
    digest = hashlib.sha256((method or "").encode() + b"\0")
    top = len(root.parts)
    for path in sorted(p for p in root.rglob("*") if p.is_file() and p.parts[top] in ("meta", "data")):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0" + sha256_file(path).encode())
    return "import-" + digest.hexdigest()[:16]


def _policy_option(policy_id: str | None, policy_sha256: str | None) -> PolicyInfo | None:
    """The policy named by the options, None when neither is given."""
    if policy_id is None and policy_sha256 is None:
        return None
    if policy_id is None or policy_sha256 is None:
        raise UsageError("pass --policy and --policy-sha256 together")
    if not policy_id:
        raise UsageError("--policy must not be empty")
    if not _SHA256.fullmatch(policy_sha256):
        raise UsageError(f"--policy-sha256 must be 64 lowercase hex digits, got {policy_sha256!r}")
    return PolicyInfo(policy_id=policy_id, parameter_sha256=policy_sha256)


def _read_routes(path: Path, policy: PolicyInfo | None) -> tuple[RunHeader, list[Route]]:
    """The route trace's header (which must name the policy) and its routes; other records are ignored."""
    if not path.is_file():
        raise UsageError(f"{path}: no such route trace")
    header: RunHeader | None = None
    found: list[Route] = []
    for record in iter_trace(path):
        if isinstance(record, RunHeader):
            header = record
        elif isinstance(record, Route):
            found.append(record)
    assert header is not None  # iter_trace raises unless the header comes first
    if header.policy is None:
        raise TraceError(str(path), "record 0 (run header)", "field 'policy': the header names no policy; pass the "
                         "route trace of the deployed gate, whose header names it")  # fmt: skip
    if policy is not None and policy != header.policy:
        raise UsageError(
            f"--policy {policy.policy_id} ({policy.parameter_sha256[:SHORT_HASH]}...) differs from the "
            f"route trace's {header.policy.policy_id} ({header.policy.parameter_sha256[:SHORT_HASH]}...)"
        )
    return header, found


def _match_routes(dataset: LoggedDataset, recorded: list[Route], path: Path) -> list[Route]:
    """Each dataset episode's one route (by input_id == str(index)), in episode order."""
    by_input: dict[str, list[Route]] = {}
    for route in recorded:
        if route.input_id is not None:
            by_input.setdefault(route.input_id, []).append(route)
    plan = []
    for episode in dataset.episodes:
        candidates = by_input.get(str(episode.index), [])
        if not candidates:
            raise RouteMatchError(f"{path}: episode {episode.index}: no route with input_id '{episode.index}'")
        if len(candidates) > 1:
            ids = ", ".join(r.route_id for r in candidates)
            raise RouteMatchError(f"{path}: episode {episode.index}: {len(candidates)} routes with input_id "
                                  f"'{episode.index}' ({ids})")  # fmt: skip
        plan.append(candidates[0])
    return plan


def _episode_record(dataset: LoggedDataset, episode: LoggedEpisode, route: Route, origin: str) -> Episode:
    """The episode record of one imported episode (scalars only in `backend_config`)."""
    config: dict[str, str | int | float | bool] = {
        "codebase_version": dataset.codebase_version,
        "fps": dataset.fps,
        "episode_index": episode.index,
        "dataset": str(dataset.root),
    }
    if dataset.robot_type is not None:
        config["robot_type"] = dataset.robot_type
    if episode.method is not None:
        # The deployment's own arm label (e.g. "base" or "town"); the run header's method is the gate's.
        config["method"] = episode.method
    return Episode(
        episode_id=EPISODE_ID.format(index=episode.index),
        route_id=route.route_id,
        backend=f"{BACKEND}:{dataset.robot_type}" if dataset.robot_type else BACKEND,
        suite=episode.scene,
        task=episode.task,
        seed=None,
        backend_config=config,
        route_origin="recorded" if origin == "recorded" else "re_resolved",
        steps=len(episode.frames),
        success=episode.success,
    )


def _write(dataset: LoggedDataset, header: RunHeader, plan: list[Route], language: list[list[Route]], origin: str,
           out: Path, progress: bool, force: bool, piper: PiperModel | None = None,
           replays: bool = False) -> list[str]:  # fmt: skip
    """Write the trace to a temporary file beside `out` and rename it into place; returns the prompt mismatches.

    With `piper`, also the Foxglove channels: each route as a log line, each frame's end-effector pose (and, with
    `replays`, its replayed pose), the path.
    """
    assert header.policy is not None
    render = prompt_renderer(header.renderer)
    generator, generator_sha256 = header.policy.policy_id, header.policy.parameter_sha256
    mismatches: list[str] = []
    # Hidden and unique, in the same folder so that the final rename is atomic and never crosses file systems.
    partial = out.with_name(f".{out.name}.{uuid.uuid4().hex[:12]}.partial")
    total = sum(len(e.frames) for e in dataset.episodes)
    bar = tqdm(total=total, unit="step", desc=f"import {dataset.root.name}", file=sys.stderr,
               disable=not progress or None)  # fmt: skip
    try:
        with bar, TraceWriter(partial, header, flush_every=FLUSH_EVERY) as writer:
            clock = EpisodeClock(writer.now)
            for episode, route, spoken in zip(dataset.episodes, plan, language, strict=True):
                start = clock.start()
                # Logged timestamps, from the episode's first frame (0 in what lerobot writes).
                first = episode.frames[0].timestamp if episode.frames else 0.0
                prompt_sha256 = sha256_text(render(episode.task))
                if prompt_sha256 != route.resolved_prompt_sha256:
                    mismatches.append(
                        f"episode {episode.index}: logged prompt {prompt_sha256[:SHORT_HASH]}..., route "
                        f"{route.route_id} p* {route.resolved_prompt_sha256[:SHORT_HASH]}..."
                    )
                # The episode's route, then the routes of its language annotations (no steps run under them).
                for written in (route, *spoken):
                    writer.write(written, log_time_ns=start)
                    if piper is not None:
                        _foxglove(writer, start)(TOPIC_FOXGLOVE_ROUTE_LOG, route_log(written, start))
                episode_id = EPISODE_ID.format(index=episode.index)
                poses, replayed, channels = None, None, PoseChannels()
                if piper is not None and episode.frames:
                    poses, replayed = _episode_poses(piper, episode, dataset.fps, replays)
                for i, frame in enumerate(episode.frames):
                    state = np.asarray(frame.state, dtype="<f8")
                    log_time_ns = clock.at(max(0.0, frame.timestamp - first))
                    writer.write(
                        Step(
                            episode_id=episode_id,
                            route_id=route.route_id,
                            t=frame.index,
                            prompt_sha256=prompt_sha256,
                            action=frame.action,
                            state_sha256=sha256_bytes(state.tobytes()),
                            proprio=frame.state,
                            timestamp=frame.timestamp,
                            generator=generator,
                            generator_sha256=generator_sha256,
                        ),
                        log_time_ns=log_time_ns,
                    )
                    if poses is not None:  # the frame's end-effector pose, and the path so far
                        write, stamp = _foxglove(writer, log_time_ns), time_of_ns(log_time_ns)
                        again = None if replayed is None else pose_of(replayed[0][i], replayed[1][i])
                        channels.pose(write, stamp, pose_of(poses[0][i], poses[1][i]), again)
                        if i % PATH_EVERY == 0 or i == len(episode.frames) - 1:
                            channels.path(write, stamp)
                writer.write(_episode_record(dataset, episode, route, origin), log_time_ns=clock.latest())
                bar.update(len(episode.frames))
        # Exclusive without force (a concurrent import to `out` loses), os.replace with it.
        if force:  # the signature of a trace being replaced signs the old bytes
            from schema.signing import drop_signature

            drop_signature(out)
        publish(partial, out, force=force)
    finally:
        # Only the partial file is ever removed: whatever was at `out` stays until the rename replaces it.
        partial.unlink(missing_ok=True)
    return mismatches
