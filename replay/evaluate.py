"""`town eval`: paired simulated evaluation on the embedded MuJoCo tabletop.

The plan is a list of work items, one per (suite, cell, episode index), each with a seed derived
from the run seed; every method runs every item from the same initial state, so outcomes pair.
Items are split over workers statically (item k goes to shard k mod jobs), so the traces depend
on the seed and the number of jobs, never on scheduling. Each worker writes one trace per method
(`eval-<method>-s<shard>.mcap`): run header with the policy and MuJoCo version, then for every
episode its route (resolved before the first action), its steps and its episode record.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import queue
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tqdm import tqdm

from schema.errors import DataError, TownError, UsageError
from schema.records import METHODS
from town_core.config import TownConfig

BACKEND = "mujoco-tabletop"
# Cells: every suite under no perturbation, then under each LIBERO-Plus axis.
DEFAULT_METHODS = ("base", "raw_append", "town")


@dataclass(frozen=True)
class EvalConfig:
    """Everything that decides an evaluation's traces (the output folder and job count aside)."""

    # Task families to run (default: all four).
    suites: tuple[str, ...]
    # Cells per suite: "none" (unperturbed) and perturbation axes.
    axes: tuple[str, ...]
    # Episodes per (suite, axis) cell.
    episodes_per_cell: int = 1
    # Prompt-authority methods; each runs every episode from the same initial state.
    methods: tuple[str, ...] = DEFAULT_METHODS
    # Checker profile of the interface.
    profile: str = "strict"
    # Prompt renderer P (the reference policy is fine-tuned on its template).
    renderer: str = "openvla-oft"
    # Memory file; None means the embedded default memory.
    memory: str | None = None
    # Run seed: every episode's seed derives from it.
    seed: int = 0
    # Side of the square camera images.
    image_size: int = 128
    # MODULE:ATTR of the frozen policy to evaluate; None means the reference policy.
    policy: str | None = None

    def __post_init__(self) -> None:
        from replay.sim.axes import CELL_AXES
        from replay.sim.tasks import SUITES

        for name, given, known in (("suite", self.suites, SUITES), ("axis", self.axes, CELL_AXES),
                                   ("method", self.methods, METHODS)):  # fmt: skip
            if not given:
                raise UsageError(f"no {name} selected")
            for value in given:
                if value not in known:
                    from schema.errors import UnknownNameError

                    raise UnknownNameError(name, value, list(known))
            if len(set(given)) != len(given):
                raise UsageError(f"a {name} is listed twice: {', '.join(given)}")
        if not 1 <= self.episodes_per_cell <= 10_000:
            raise UsageError(f"--episodes-per-cell must be between 1 and 10000, got {self.episodes_per_cell}")
        if not 32 <= self.image_size <= 512:
            raise UsageError(f"image size must be between 32 and 512, got {self.image_size}")
        TownConfig(method="town", profile=self.profile, renderer=self.renderer)  # validates profile and renderer

    @property
    def run_id(self) -> str:
        """A run id derived from the configuration, so that reruns of one seed write identical traces."""
        blob = json.dumps(asdict(self), sort_keys=True).encode()
        return "eval-" + hashlib.sha256(blob).hexdigest()[:12]

    def interface_config(self, method: str) -> TownConfig:
        """The interface configuration of one method."""
        return TownConfig(method=method, profile=self.profile, renderer=self.renderer, memory=self.memory)


@dataclass(frozen=True)
class WorkItem:
    """One initial state, run once per method."""

    index: int
    suite: str
    axis: str
    task: str
    seed: int
    instruction: str

    @property
    def episode_id(self) -> str:
        """Shared by every method's episode from this initial state."""
        return f"{self.suite}/{self.axis}/{self.index:05d}"

    @property
    def cell(self) -> str:
        """The (suite, axis) cell."""
        return f"{self.suite}/{self.axis}"


def episode_seed(run_seed: int, suite: str, axis: str, index: int) -> int:
    """The seed of one episode: a 31-bit hash of the run seed and the episode's place in the plan."""
    digest = hashlib.sha256(f"{run_seed}/{suite}/{axis}/{index}".encode()).digest()
    return int.from_bytes(digest[:4], "big") & 0x7FFFFFFF


def plan(config: EvalConfig) -> list[WorkItem]:
    """Every work item, in a fixed order; tasks rotate over a cell's episodes and across cells."""
    from replay.sim.language import rewrite
    from replay.sim.tasks import tasks

    items: list[WorkItem] = []
    for suite in config.suites:
        family = tasks(suite)
        for a, axis in enumerate(config.axes):
            for i in range(config.episodes_per_cell):
                task = family[(a + i) % len(family)]
                seed = episode_seed(config.seed, suite, axis, i)
                instruction = rewrite(task.instruction, seed) if axis == "language" else task.instruction
                items.append(WorkItem(len(items), suite, axis, task.name, seed, instruction))
    return items


@dataclass
class EvalResult:
    """What an evaluation wrote and how its episodes ended."""

    traces: list[Path] = field(default_factory=list)
    # (method, suite, axis) -> [successes, episodes]
    outcomes: dict[tuple[str, str, str], list[int]] = field(default_factory=dict)

    def add(self, method: str, suite: str, axis: str, success: bool) -> None:
        """Count one finished episode."""
        cell = self.outcomes.setdefault((method, suite, axis), [0, 0])
        cell[0] += int(success)
        cell[1] += 1


def trace_path(out: Path, method: str, shard: int) -> Path:
    """Where shard `shard` writes `method`'s episodes."""
    return out / f"eval-{method}-s{shard}.mcap"


def run_eval(config: EvalConfig, out: Path, *, jobs: int = 1, force: bool = False, progress: bool = True) -> EvalResult:
    """Run every work item under every method; `jobs` worker processes, one trace per method per worker."""
    items = plan(config)
    jobs = max(1, min(jobs, len(items)))
    if config.memory is not None:
        from town_core.memory import load_memory

        load_memory(config.memory)  # a malformed memory fails here, before anything is created
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out} is a file; --out names a folder")
    existing = sorted(out.glob("eval-*.mcap")) if out.is_dir() else []
    if existing and not force:
        raise UsageError(f"{out} already holds {len(existing)} eval trace(s); pass --force to replace them")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(f"cannot create {out}: {err.strerror or err}") from err
    for path in existing:
        path.unlink()
    shards = [items[k::jobs] for k in range(jobs)]
    result = EvalResult(traces=[trace_path(out, m, k) for k in range(jobs) for m in config.methods])
    bar = tqdm(total=len(items) * len(config.methods), desc="eval", unit="episode", file=sys.stderr,
               disable=not progress or None, leave=False)  # fmt: skip

    def done(method: str, suite: str, axis: str, success: bool) -> None:
        result.add(method, suite, axis, success)
        bar.update(1)

    with bar:
        if jobs == 1:
            run_shard(config, out, 0, shards[0], done)
        else:
            _run_parallel(config, out, shards, done)
    return result


def run_shard(
    config: EvalConfig, out: Path, shard: int, items: list[WorkItem], done: Callable[[str, str, str, bool], None]
) -> None:
    """Run `items` under every method into this shard's traces, calling `done` after each episode."""
    import mujoco

    from replay.policy.reference import ReferencePolicy
    from replay.runner import run_episode
    from replay.sim.env import TabletopEnv
    from replay.sim.tasks import task_by_name
    from town_core.interface import TownInterface
    from town_core.policy import FrozenPolicy, load_policy
    from town_core.recording import EpisodeRecorder

    policy: FrozenPolicy = (load_policy(config.policy) if config.policy
                            else ReferencePolicy(renderer=config.renderer, image_size=config.image_size))  # fmt: skip
    recorders = []
    encoder = None
    try:
        for method in config.methods:
            run_id = f"{config.run_id}-{method}"
            town = TownInterface(config.interface_config(method), encoder=encoder, run_id=run_id,
                                 route_prefix=f"{run_id}-s{shard}")  # fmt: skip
            encoder = encoder or town.encoder
            recorders.append(EpisodeRecorder(town, policy, trace_path(out, method, shard), backend=BACKEND,
                                             mujoco_version=mujoco.__version__, shard=shard))  # fmt: skip
        for item in items:
            task = task_by_name(item.task)
            for method, recorder in zip(config.methods, recorders, strict=True):
                env = TabletopEnv(task, item.axis, item.seed, image_size=config.image_size)
                try:
                    episode = recorder.start(item.instruction, episode_id=item.episode_id, suite=item.suite,
                                             task=item.task, axis=item.axis, cell=item.cell,
                                             seed=item.seed)  # fmt: skip
                    record = run_episode(env, episode, task.max_steps)
                finally:
                    env.close()
                done(method, item.suite, item.axis, bool(record.success))
    finally:
        for recorder in recorders:
            recorder.close()


def _run_parallel(
    config: EvalConfig, out: Path, shards: list[list[WorkItem]], done: Callable[[str, str, str, bool], None]
) -> None:
    # spawn, not fork: torch and the EGL context do not survive a fork.
    ctx = mp.get_context("spawn")
    messages = ctx.Queue()
    workers = [ctx.Process(target=_worker, args=(config, out, k, shard, messages), daemon=True)
               for k, shard in enumerate(shards)]  # fmt: skip
    for w in workers:
        w.start()
    finished, failure = 0, None
    try:
        while finished < len(workers):
            try:
                message = messages.get(timeout=1.0)
            except queue.Empty:
                dead = [w for w in workers if w.exitcode not in (None, 0)]
                if dead:
                    code = dead[0].exitcode
                    raise DataError(f"eval worker {workers.index(dead[0])} died with exit code {code}") from None
                continue
            if message[0] == "episode":
                done(*message[1:])
            elif message[0] == "finished":
                finished += 1
            else:
                failure = message
                break
    finally:
        if failure is not None or finished < len(workers):
            for w in workers:
                w.terminate()
        for w in workers:
            w.join()
    if failure is not None:
        _, kind, text = failure
        raise UsageError(text) if kind == "usage" else DataError(text)


def _worker(config: EvalConfig, out: Path, shard: int, items: list[WorkItem], messages: mp.Queue) -> None:  # type: ignore[type-arg]
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        run_shard(config, out, shard, items, lambda *outcome: messages.put(("episode", *outcome)))
    except UsageError as err:
        messages.put(("error", "usage", str(err)))
        return
    except TownError as err:
        messages.put(("error", "data", str(err)))
        return
    messages.put(("finished",))


def tally(result: EvalResult, method: str, key: str | None = None) -> tuple[int, int]:
    """(successes, episodes) of `method`, over everything or over one suite or one axis."""
    successes = episodes = 0
    for (m, suite, axis), (k, n) in result.outcomes.items():
        if m == method and key in (None, suite, axis):
            successes, episodes = successes + k, episodes + n
    return successes, episodes


def format_summary(result: EvalResult, config: EvalConfig) -> str:
    """The end-of-run table: success per method, overall, by suite and by axis."""
    keys: list[str | None] = [None, *config.suites, *config.axes]
    names = ["total" if k is None else k for k in keys]
    lines = ["success (successes/episodes)", f"{'method':<21}" + "".join(f"{k:>11}" for k in names)]
    for method in config.methods:
        cells = ["{}/{}".format(*tally(result, method, k)).rjust(11) for k in keys]
        lines.append(f"{method:<21}" + "".join(cells))
    return "\n".join(lines)
