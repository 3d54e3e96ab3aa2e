"""`town eval`: paired simulated evaluation on the embedded MuJoCo tabletop.

The plan is a list of work items, one per (suite, cell, episode index), each with a seed derived
from the run seed; every method runs every item from the same initial state, so outcomes pair.
Items are split over workers statically (item k goes to shard k mod jobs), so the traces depend
on the seed and the number of jobs, never on scheduling. Each worker writes one trace per method
(`eval-<method>-s<shard>.mcap`): run header with the policy and MuJoCo version, then for every
episode its route (resolved before the first action), its steps and its episode record.

A panel of policies (`policies`, e.g. the learned panel of `replay.policy.learned`) runs in the
same paired plan: every policy runs every method on every item, from the same initial state, and
each (policy, method) has its own traces, `eval-<policy>-<method>-s<shard>.mcap`, whose header
names that policy and its parameter hash.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import queue
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tqdm import tqdm

from schema.errors import DataError, TownError, UsageError
from schema.outputs import PARTIAL_SUFFIX, OutputError, check_folder_output, locked, write_text
from schema.records import METHODS
from town_core.config import DEFAULT_CAPSULE_FORM, TownConfig

BACKEND = "mujoco-tabletop"
SUMMARY_NAME = "summary.json"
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
    # The frozen policy to evaluate: a registered name (`replay.policy.registry.POLICY_NAMES`) or
    # MODULE:ATTR; None means the reference policy.
    policy: str | None = None
    # A panel of policies evaluated in one paired run (names or MODULE:ATTR); exclusive with `policy`.
    policies: tuple[str, ...] = ()
    # strict `town`: the richest capsule form a route may authorize (`town_core.grounding`).
    capsule: str = DEFAULT_CAPSULE_FORM
    # `--images`: 0 none; K > 0 writes the optional Foxglove channels (`schema.foxglove`): a camera frame
    # every K steps, the end-effector pose and path, each route decision. The records are unchanged.
    images: int = 0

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
        if not 0 <= self.images <= 10_000:
            raise UsageError(f"--image-every must be between 1 and 10000, got {self.images}")
        if not 32 <= self.image_size <= 512:
            raise UsageError(f"image size must be between 32 and 512, got {self.image_size}")
        # validates profile, renderer and capsule form
        TownConfig(method="town", profile=self.profile, renderer=self.renderer, capsule=self.capsule)
        from replay.policy.registry import check_spec

        if self.policy is not None and self.policies:
            raise UsageError("give --policy or --policies, not both")
        if self.policies and len(set(self.policies)) != len(self.policies):
            raise UsageError(f"a policy is listed twice: {', '.join(self.policies)}")
        labels = [file_label(p) for p in self.panel]
        if len(set(labels)) != len(labels):
            raise UsageError(f"two policies share a file label: {', '.join(self.panel)}")
        for spec in self.panel:
            check_spec(spec)

    @property
    def panel(self) -> tuple[str, ...]:
        """The policy specs this run evaluates, in order (just the reference policy by default)."""
        from replay.policy.registry import REFERENCE

        return self.policies or (self.policy or REFERENCE,)

    @property
    def several(self) -> bool:
        """Whether more than one policy runs, so trace names and run ids carry the policy."""
        return len(self.panel) > 1

    @property
    def run_id(self) -> str:
        """A run id derived from the configuration, so that reruns of one seed write identical traces.

        An empty `policies` is left out of the hash, so configurations without it keep their ids.
        """
        fields = asdict(self)
        if not fields["images"]:  # left out when off, so that runs without images keep their ids
            del fields["images"]
        if not fields["policies"]:
            del fields["policies"]
        blob = json.dumps(fields, sort_keys=True).encode()
        return "eval-" + hashlib.sha256(blob).hexdigest()[:12]

    def arm_run_id(self, policy: str, method: str) -> str:
        """The run id of one (policy, method)'s traces: `<run_id>-<method>`, with the policy before the
        method when several run."""
        return f"{self.run_id}-{file_label(policy)}-{method}" if self.several else f"{self.run_id}-{method}"

    def interface_config(self, method: str) -> TownConfig:
        """The interface configuration of one method."""
        return TownConfig(method=method, profile=self.profile, renderer=self.renderer, memory=self.memory,
                          capsule=self.capsule)


@dataclass(frozen=True)
class WorkItem:
    """One initial state, run once per method."""

    index: int
    suite: str
    axis: str
    task: str
    seed: int
    instruction: str
    # The episode's index within its cell: with the run seed, what its seed derives from (`episode_seed`).
    cell_index: int = 0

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
                items.append(WorkItem(len(items), suite, axis, task.name, seed, instruction, i))
    return items


@dataclass
class EvalResult:
    """What an evaluation wrote and how its episodes ended."""

    traces: list[Path] = field(default_factory=list)
    # (method, suite, axis) -> [successes, episodes], of the run's first (usually only) policy.
    outcomes: dict[tuple[str, str, str], list[int]] = field(default_factory=dict)
    # policy -> its outcomes, keyed as `outcomes`; every policy of the run, the first included.
    panel: dict[str, dict[tuple[str, str, str], list[int]]] = field(default_factory=dict)

    def add(self, method: str, suite: str, axis: str, success: bool, policy: str | None = None) -> None:
        """Count one finished episode of `policy` (None: of `outcomes`, the first policy's)."""
        table = self.outcomes
        if policy is not None:
            # The first policy counted is the first policy: its table is `outcomes` itself.
            table = self.panel.setdefault(policy, {} if self.panel else self.outcomes)
        cell = table.setdefault((method, suite, axis), [0, 0])
        cell[0] += int(success)
        cell[1] += 1


def file_label(spec: str) -> str:
    """A policy spec as a file-name part (`replay.policy.registry.file_label`)."""
    from replay.policy.registry import file_label as label

    return label(spec)


def trace_path(out: Path, method: str, shard: int, policy: str | None = None) -> Path:
    """Where shard `shard` writes `method`'s episodes (of `policy`, when a run has several)."""
    if policy is not None:
        return out / f"eval-{file_label(policy)}-{method}-s{shard}.mcap"
    return out / f"eval-{method}-s{shard}.mcap"


def arm_trace_path(config: EvalConfig, out: Path, policy: str, method: str, shard: int) -> Path:
    """The trace of (policy, method) in shard `shard` of a run of `config`."""
    return trace_path(out, method, shard, policy if config.several else None)


def eval_outputs(out: Path) -> list[Path]:
    """What an evaluation left in `out`: its traces and its summary.json."""
    if not out.is_dir():
        return []
    return sorted([*out.glob("eval-*.mcap"), *(p for p in [out / SUMMARY_NAME] if p.exists())])


def check_eval_output(out: Path, *, force: bool, inputs: Sequence[str | None] = (),
                      resume: tuple[EvalConfig, int] | None = None) -> None:  # fmt: skip
    """Raise a usage error for an `out` that `run_eval` would refuse: an odd path (a file, no parent
    folder), one holding an input, or (without `force`) one already holding an evaluation, unless
    `resume` (config, shards) names the run that left it there (`--engine ray` resumes it)."""
    check_folder_output(out, force=True, inputs=inputs)
    old = eval_outputs(out)
    if old and resume is not None and _resumable(resume[0], out, old, resume[1]):
        return
    if old and not force:
        raise UsageError(f"{out} already holds {len(old)} eval output(s); pass --force to replace them")


def summary(result: EvalResult, config: EvalConfig) -> dict[str, object]:
    """The content of summary.json: the run id, the policies, the trace names and the outcomes per cell."""
    panel = result.panel or {config.panel[0]: result.outcomes}
    return {
        "run_id": config.run_id,
        "policies": list(config.panel),
        "traces": [p.name for p in result.traces],
        "outcomes": [{"policy": policy, "method": m, "suite": s, "axis": a, "successes": k, "episodes": n}
                     for policy in config.panel for (m, s, a), (k, n) in sorted(panel.get(policy, {}).items())],
    }  # fmt: skip


def run_eval(config: EvalConfig, out: Path, *, jobs: int = 1, force: bool = False, progress: bool = True,
             engine: str = "local", address: str | None = None, workers: int | None = None) -> EvalResult:
    """Run every work item under every method; `jobs` worker processes, one trace per method per worker.

    Writes the traces and summary.json into the folder `out` (created if absent; its parent must
    exist). A folder already holding an evaluation (`eval_outputs`) is refused without `force`.
    Without one to replace, the traces are written in place, created exclusively, so a killed run
    leaves its truncated traces (and no summary.json) for `town verify` and `town trace recover`.
    With one (`force`), the new traces go to `out/.eval.<random>.partial/` and are swapped in only
    once the run has finished: the old summary.json is removed first, the traces moved, the old
    traces the new run does not rewrite removed, the new summary.json written last. So
    summary.json always describes the traces beside it, and a killed or failed run leaves the old
    evaluation intact (its own traces stay in the partial folder, which folder searches skip).
    A second run into the same `out` while one runs stops at once (`OutputError`).

    `engine="ray"` runs the same shards as Ray tasks (`replay.ray_engine`; `address` joins a cluster,
    `workers` sizes a local one). Rerun after a lost driver, it resumes in place: an `out` holding
    only this run's traces (no summary.json) is not refused, its finished shards are kept, the rest run.
    """
    items = plan(config)
    jobs = max(1, min(jobs, len(items)))
    if config.memory is not None:
        from town_core.memory import load_memory

        load_memory(config.memory)  # a malformed memory fails here, before anything is created
    # Odd paths here; the existing outputs are checked again under the lock below.
    resume = (config, jobs) if engine == "ray" else None
    check_eval_output(out, force=force, inputs=(config.memory,), resume=resume)
    created = not out.exists()
    try:
        out.mkdir(exist_ok=True)
    except OSError as err:
        raise OutputError(out, f"cannot create: {err.strerror or err}") from err
    try:
        with locked(out):
            old = eval_outputs(out)
            resuming = engine == "ray" and bool(old) and not force and _resumable(config, out, old, jobs)
            if old and not force and not resuming:
                raise UsageError(f"{out} already holds {len(old)} eval output(s); pass --force to replace them")
            fresh = old and not resuming
            work = Path(tempfile.mkdtemp(dir=out, prefix=".eval.", suffix=PARTIAL_SUFFIX)) if fresh else out
            try:
                result = _run_into(config, work, items, jobs, progress, engine, address, workers)
            except BaseException:
                if work != out and not any(work.iterdir()):
                    work.rmdir()  # failed before its first trace: nothing to keep
                raise
            _install(out, work, old, result, config)
    except BaseException:
        if created and not any(out.iterdir()):
            out.rmdir()  # a run that wrote nothing leaves no folder
        raise
    return result


def _install(out: Path, work: Path, old: list[Path], result: EvalResult, config: EvalConfig) -> None:
    """Move a finished run's traces from `work` into `out` (see `run_eval`) and write summary.json last."""
    if work != out:
        (out / SUMMARY_NAME).unlink(missing_ok=True)  # first: no summary may describe a mix of runs
        from schema.signing import drop_signature

        for path in old:  # then the old traces' signatures: none may sit beside bytes it does not sign
            if path.suffix == ".mcap":
                drop_signature(path)
        moved = []
        for trace in result.traces:
            os.replace(trace, out / trace.name)
            moved.append(out / trace.name)
        result.traces = moved
        kept = {p.name for p in moved}
        for path in old:
            if path.name not in kept:
                path.unlink(missing_ok=True)
        work.rmdir()
    write_text(out / SUMMARY_NAME, json.dumps(summary(result, config), indent=2) + "\n", force=False)


def _resumable(config: EvalConfig, out: Path, old: list[Path], jobs: int) -> bool:
    """Whether `out` holds only traces this run (with `jobs` shards) writes, and no summary.json yet."""
    names = {arm_trace_path(config, out, p, m, k).name
             for k in range(jobs) for p in config.panel for m in config.methods}  # fmt: skip
    return all(path.name in names for path in old)


def _run_into(config: EvalConfig, out: Path, items: list[WorkItem], jobs: int, progress: bool,
              engine: str = "local", address: str | None = None, workers: int | None = None) -> EvalResult:
    shards = [items[k::jobs] for k in range(jobs)]
    result = EvalResult(traces=[arm_trace_path(config, out, p, m, k) for k in range(jobs) for p in config.panel
                                for m in config.methods])  # fmt: skip
    for policy in config.panel:
        result.panel[policy] = {} if result.panel else result.outcomes
    bar = tqdm(total=len(items) * len(config.methods) * len(config.panel), desc="eval", unit="episode",
               file=sys.stderr, disable=not progress or None, leave=False)  # fmt: skip

    def done(method: str, suite: str, axis: str, success: bool, policy: str) -> None:
        result.add(method, suite, axis, success, policy)
        bar.update(1)

    with bar:
        if engine == "ray":
            from replay.ray_engine import run_shards

            run_shards(config, out, shards, done, run_shard=run_shard, arm_trace_path=arm_trace_path,
                       address=address, workers=workers)
        elif jobs == 1:
            run_shard(config, out, 0, shards[0], done)
        else:
            _run_parallel(config, out, shards, done)
    return result


def run_shard(
    config: EvalConfig, out: Path, shard: int, items: list[WorkItem], done: Callable[[str, str, str, bool, str], None]
) -> None:
    """Run `items` under every policy and method into this shard's traces, calling `done` after each episode
    with (method, suite, axis, success, policy)."""
    import mujoco

    from replay.policy.registry import build_policy
    from replay.runner import run_episode
    from replay.sim.env import TabletopEnv
    from replay.sim.render import FrameRenderer
    from replay.sim.tasks import task_by_name
    from town_core.interface import TownInterface
    from town_core.recording import EpisodeRecorder

    policies = [build_policy(spec, renderer=config.renderer, image_size=config.image_size) for spec in config.panel]
    arms = [(spec, method) for spec in config.panel for method in config.methods]
    recorders = []
    encoder = None
    renderer = FrameRenderer(config.image_size, config.image_size)  # its GL context opens at the first frame
    try:
        for spec, method in arms:
            run_id = config.arm_run_id(spec, method)
            town = TownInterface(config.interface_config(method), encoder=encoder, run_id=run_id,
                                 route_prefix=f"{run_id}-s{shard}")  # fmt: skip
            encoder = encoder or town.encoder
            policy = policies[config.panel.index(spec)]
            recorders.append(EpisodeRecorder(town, policy, arm_trace_path(config, out, spec, method, shard),
                                             backend=BACKEND, mujoco_version=mujoco.__version__,
                                             shard=shard, foxglove=config.images > 0))  # fmt: skip
        for item in items:
            task = task_by_name(item.task)
            # One simulator per initial state (compiled and settled once), reset for each policy and method.
            env = TabletopEnv(task, item.axis, item.seed, image_size=config.image_size, renderer=renderer)
            try:
                for (spec, method), recorder in zip(arms, recorders, strict=True):
                    episode = recorder.start(item.instruction, episode_id=item.episode_id, suite=item.suite,
                                             task=item.task, axis=item.axis, cell=item.cell,
                                             seed=item.seed)  # fmt: skip
                    record = run_episode(env, episode, task.max_steps, image_every=config.images,
                                         run_seed=config.seed, cell_index=item.cell_index)  # fmt: skip
                    done(method, item.suite, item.axis, bool(record.success), spec)
            finally:
                env.close()
    except BaseException:
        # A failed shard must not leave traces that read as complete: abort them (they verify as truncated).
        for recorder in recorders:
            recorder.abort()
        raise
    else:
        for recorder in recorders:
            recorder.close()
    finally:
        renderer.close()  # the worker's one GL context


def _run_parallel(
    config: EvalConfig, out: Path, shards: list[list[WorkItem]], done: Callable[[str, str, str, bool, str], None]
) -> None:
    # spawn, not fork: torch and the EGL context do not survive a fork.
    ctx = mp.get_context("spawn")
    messages = ctx.Queue()
    workers = [ctx.Process(target=_worker, args=(config, out, k, shard, messages), daemon=True)
               for k, shard in enumerate(shards)]  # fmt: skip
    for w in workers:
        w.start()
    finished = 0
    # The TownError a worker raised: errors pickle, so it is re-raised here with its own class.
    failure: TownError | None = None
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
                failure = message[1]
                break
    finally:
        if failure is not None or finished < len(workers):
            for w in workers:
                w.terminate()
        for w in workers:
            w.join()
    if failure is not None:
        raise failure


def _worker(config: EvalConfig, out: Path, shard: int, items: list[WorkItem], messages: mp.Queue) -> None:  # type: ignore[type-arg]
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        run_shard(config, out, shard, items, lambda *outcome: messages.put(("episode", *outcome)))
    except TownError as err:
        messages.put(("error", err))
        return
    messages.put(("finished",))


def tally(result: EvalResult, method: str, key: str | None = None, policy: str | None = None) -> tuple[int, int]:
    """(successes, episodes) of `method` (of `policy`; None: the first policy), over everything or one suite or axis."""
    outcomes = result.outcomes if policy is None or not result.panel else result.panel.get(policy, {})
    successes = episodes = 0
    for (m, suite, axis), (k, n) in outcomes.items():
        if m == method and key in (None, suite, axis):
            successes, episodes = successes + k, episodes + n
    return successes, episodes


def format_summary(result: EvalResult, config: EvalConfig) -> str:
    """The end-of-run table: success per method (per policy, when several ran), overall, by suite and by axis."""
    keys: list[str | None] = [None, *config.suites, *config.axes]
    names = ["total" if k is None else k for k in keys]
    arms = [(p, m, f"{p} {m}" if config.several else m) for p in config.panel for m in config.methods]
    width = max(21, *(len(label) + 2 for _, _, label in arms))
    lines = ["success (successes/episodes)", f"{'policy method' if config.several else 'method':<{width}}"
             + "".join(f"{k:>11}" for k in names)]  # fmt: skip
    for policy, method, label in arms:
        cells = ["{}/{}".format(*tally(result, method, k, policy)).rjust(11) for k in keys]
        lines.append(f"{label:<{width}}" + "".join(cells))
    return "\n".join(lines)
