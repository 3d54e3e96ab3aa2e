"""Re-executing recorded simulated episodes and finding where they diverge from their trace.

For each episode the replayer rebuilds the environment from the recorded backend, task, axis,
seed and backend configuration, checks that the record's labels follow from them (suite, cell,
the route's instruction, the seed against the recorded run seed, the model hash, the
perturbation: `replay.sim_checks`), and runs the policy named in the run header under the
route's resolved prompt. At every step it compares, in this order, the step's position, the
task's step budget, the prompt hash, the simulator state hash (and the proprioception), and the
action with what the trace logged, then steps with the re-inferred action. The first difference
ends the episode's replay and is reported with the quantity and its size. An episode that cannot
be replayed here (unknown backend, another MuJoCo or town version, policy hash) is reported with
the reason, never silently skipped.

Steps come before their episode record in a trace, so they are buffered one episode at a time:
memory stays bounded by the longest episode, not the file.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from replay.divergence import Divergence
from replay.logged import LoggedOptions, is_logged, replay_logged
from replay.sim_checks import NO_RUN_SEED, RUN_SEED, SceneVersionError, label_divergence, run_seed_of
from schema.errors import TraceError
from schema.hashing import sha256_text
from schema.io import iter_trace
from schema.records import Episode, Route, RunHeader, Step
from town_core.policy import FrozenPolicy
from town_core.recording import flat_action

if TYPE_CHECKING:
    from replay.piper import PiperModel
    from replay.sim.env import TabletopEnv

# "identical": every step replayed bit for bit (simulated episodes; logged ones whose replay is exact);
# "tracked": a logged real-robot episode whose replay on the arm model stays within the physical tolerance.
Status = Literal["identical", "tracked", "diverged", "unreplayable"]
STATUSES: tuple[Status, ...] = ("identical", "tracked", "diverged", "unreplayable")


@dataclass(frozen=True)
class EpisodeReplay:
    """The outcome of replaying one episode."""

    file: str
    episode_id: str
    status: Status
    steps: int
    seconds: float
    divergence: Divergence | None = None
    # Why the episode could not be replayed here (status "unreplayable").
    reason: str | None = None
    # Further findings, one line each (logged episodes: errors, joint limits, spikes, plots).
    details: tuple[str, ...] = ()
    # What "tracked" was measured against (logged episodes).
    tolerance: str = ""

    def describe(self) -> str:
        """One line for the table."""
        if self.status == "identical":
            return f"identical over {self.steps} steps"
        if self.status == "tracked":
            return f"tracked within tolerance over {self.steps} steps ({self.tolerance})"
        if self.status == "unreplayable":
            return f"cannot replay here: {self.reason}"
        d = self.divergence
        assert d is not None
        where = "before the first step" if d.t < 0 else f"at step {d.t}"
        return f"diverged {where}: {d.quantity}: {d.detail}"


class _Unreplayable(Exception):  # noqa: N818 - internal control flow, never escapes this module
    pass


@dataclass
class _Context:
    header: RunHeader
    # Why no episode of this file can be replayed here, if so.
    problem: str | None
    # A policy the user supplied (replaces the reference policy), checked against the header.
    supplied: FrozenPolicy | None = None
    # Policies by image size, each checked against the header's parameter hash.
    policies: dict[int, FrozenPolicy] = field(default_factory=dict)
    # The run seed of the file's first simulated episode that records one (all must share it).
    run_seed: tuple[str, int] | None = None
    # Whether the file's "run seed not recorded" note has been given.
    noted: bool = False

    def policy(self, image_size: int) -> FrozenPolicy:
        """The header's policy for `image_size` images, or raise _Unreplayable."""
        from replay.policy.registry import for_policy_id
        from schema.errors import DataError

        if image_size not in self.policies:
            assert self.header.policy is not None
            policy: FrozenPolicy | None
            if self.supplied is not None:
                policy = self.supplied
            else:
                try:  # a registered policy, rebuilt by its id (a learned one from its committed checkpoint)
                    policy = for_policy_id(self.header.policy.policy_id, renderer=self.header.renderer,
                                           image_size=image_size)  # fmt: skip
                except DataError as err:
                    raise _Unreplayable(f"policy {self.header.policy.policy_id!r} cannot be loaded: {err}") from None
                assert policy is not None  # _problem refused unknown ids
            recorded = self.header.policy.parameter_sha256
            if policy.parameter_sha256 != recorded:
                size = "" if self.supplied is not None else f" for backend_config.image_size {image_size}"
                raise _Unreplayable(f"policy parameter hash differs{size}: recorded {recorded[:12]}..., "
                                    f"here {policy.parameter_sha256[:12]}...")  # fmt: skip
            self.policies[image_size] = policy
        return self.policies[image_size]


def replay_file(path: str | Path, *, episode_ids: Sequence[str] | None = None,
                logged: LoggedOptions | None = None) -> Iterator[EpisodeReplay]:  # fmt: skip
    # A policy supplied for logged episodes (`logged.policy`) also replays simulated ones.
    """Replay every episode of one trace (or those in `episode_ids`), yielding one result each.

    Simulated episodes re-run on the tabletop; logged (imported LeRobot) episodes replay their
    commands on the PiPER arm model with `logged` options. An episode whose route was not logged
    before it is yielded once the file is read (unreplayable: its route logged after it, or not at
    all). Raises the reader's `TraceError` for a damaged file, after yielding the episodes before it.
    """
    name = str(path)
    ctx: _Context | None = None
    routes: dict[str, Route] = {}
    steps: dict[str, list[Step]] = {}
    wanted = set(episode_ids) if episode_ids else None
    arms: dict[str, PiperModel] = {}
    # Episodes whose route was not logged before them, replayed once the file is read: is their route later, or
    # nowhere? A damaged file's error is raised after them.
    late: list[tuple[Episode, list[Step]]] = []
    damage: list[TraceError] = []
    for record in _until_damage(iter_trace(path), damage):
        if isinstance(record, RunHeader):
            supplied = logged.policy if logged is not None else None
            ctx = _Context(record, _problem(record, supplied), supplied)
        elif isinstance(record, Route):
            routes[record.route_id] = record
        elif isinstance(record, Step):
            if wanted is None or record.episode_id in wanted:
                steps.setdefault(record.episode_id, []).append(record)
        elif isinstance(record, Episode):
            if wanted is not None and record.episode_id not in wanted:
                continue
            assert ctx is not None
            episode_steps = steps.pop(record.episode_id, [])
            route = routes.get(record.route_id)
            if route is None:
                late.append((record, episode_steps))
            elif is_logged(record):
                assert ctx is not None
                yield _replay_logged_episode(name, ctx.header, route, record, episode_steps, logged or LoggedOptions(),
                                             arms)  # fmt: skip
            else:
                yield _replay_episode(name, ctx, route, record, episode_steps)
    for record, episode_steps in late:
        assert ctx is not None
        if is_logged(record):
            result = _replay_logged_episode(name, ctx.header, None, record, episode_steps, logged or LoggedOptions(),
                                            arms)  # fmt: skip
        else:
            result = _replay_episode(name, ctx, None, record, episode_steps)
        if record.route_id in routes and result.reason == _no_route(record):
            result = replace(result, reason=f"route {record.route_id} is logged after its episode (a route is logged "
                             "before the steps it decides)")  # fmt: skip
        yield result
    if damage:
        raise damage[0]


def _until_damage(records: Iterator[object], damage: list[TraceError]) -> Iterator[object]:
    """The records of `records` up to a `TraceError`, which is appended to `damage` instead of raised."""
    try:
        yield from records
    except TraceError as err:
        damage.append(err)


def _no_route(episode: Episode) -> str:
    return f"route {episode.route_id} is not in the file"


def _problem(header: RunHeader, supplied: FrozenPolicy | None) -> str | None:
    """Why this file's simulated episodes cannot be replayed here, or None."""
    import mujoco

    from replay.policy.registry import known_policy_ids, name_for_policy_id

    if header.policy is None:
        return "the run header names no policy"
    if header.mujoco_version != mujoco.__version__:
        return f"recorded with MuJoCo {header.mujoco_version}, this machine has {mujoco.__version__}"
    if supplied is not None:
        if supplied.policy_id != header.policy.policy_id:
            return f"the supplied policy is {supplied.policy_id!r}, the trace's is {header.policy.policy_id!r}"
        return None
    if name_for_policy_id(header.policy.policy_id) is None:
        return (f"policy {header.policy.policy_id!r} is not available here (known: {', '.join(known_policy_ids())}; "
                "supply it with --policy MODULE:ATTR)")  # fmt: skip
    return None


def _replay_episode(file: str, ctx: _Context, route: Route | None, episode: Episode,
                    logged: list[Step]) -> EpisodeReplay:  # fmt: skip
    start = time.perf_counter()

    notes: list[str] = []

    def result(status: Status, divergence: Divergence | None = None, reason: str | None = None,
               n: int = 0) -> EpisodeReplay:  # fmt: skip
        return EpisodeReplay(file, episode.episode_id, status, n, time.perf_counter() - start, divergence, reason,
                             details=tuple(notes))  # fmt: skip

    try:
        env = _environment(ctx, route, episode)
    except _Unreplayable as why:
        return result("unreplayable", reason=str(why))
    try:
        assert route is not None
        try:
            divergence = label_divergence(ctx.header, route, episode, env.task, env) or _run_seed(ctx, episode, notes)
        except SceneVersionError as why:
            return result("unreplayable", reason=str(why))
        if divergence is not None:
            return result("diverged", divergence)
        try:
            policy = ctx.policy(env.image_size)
        except _Unreplayable as why:
            return result("unreplayable", reason=str(why))
        divergence, n = _compare(env, policy, route, episode, logged)
    finally:
        env.close()
    return result("identical" if divergence is None else "diverged", divergence, n=n)


def _run_seed(ctx: _Context, episode: Episode, notes: list[str]) -> Divergence | None:
    """A divergence when `episode`'s run seed is not the one its file's episodes share; notes a missing one once."""
    seed = run_seed_of(episode)
    if seed is None:
        if RUN_SEED not in episode.backend_config and not ctx.noted:
            ctx.noted = True
            notes.append(NO_RUN_SEED)
        return None
    if ctx.run_seed is None:
        ctx.run_seed = (episode.episode_id, seed)
    elif ctx.run_seed[1] != seed:
        first, other = ctx.run_seed
        return Divergence(-1, "run_seed", f"run seed {seed}, but episode {first} of this file has run seed {other}")
    return None


def _replay_logged_episode(file: str, header: RunHeader, route: Route | None, episode: Episode, logged: list[Step],
                           options: LoggedOptions, arms: dict[str, PiperModel]) -> EpisodeReplay:  # fmt: skip
    from replay.piper import load_piper_model

    start = time.perf_counter()
    if route is None:
        return EpisodeReplay(file, episode.episode_id, "unreplayable", 0, 0.0,
                             reason=_no_route(episode))  # fmt: skip
    key = options.model_path or ""
    if key not in arms:
        arms[key] = load_piper_model(options.model_path)
    try:
        outcome = replay_logged(route, episode, logged, arms[key], options, header)
    except ValueError as why:  # the supplied policy is not the logged one; action chunks
        return EpisodeReplay(file, episode.episode_id, "unreplayable", 0, time.perf_counter() - start,
                             reason=str(why))  # fmt: skip
    divergence = outcome.divergence
    if divergence is None and len(logged) != episode.steps:
        said = f"episode record says {episode.steps} steps, {len(logged)} logged"
        divergence = Divergence(len(logged), "steps", said)
    status: Status = "diverged" if divergence is not None else "identical" if outcome.exact else "tracked"
    return EpisodeReplay(file, episode.episode_id, status, len(logged), time.perf_counter() - start, divergence,
                         details=tuple(outcome.lines), tolerance=outcome.tolerance)  # fmt: skip


def _environment(ctx: _Context, route: Route | None, episode: Episode) -> TabletopEnv:
    from replay.evaluate import BACKEND
    from replay.sim.env import TabletopEnv
    from replay.sim.tasks import task_by_name

    if episode.backend != BACKEND:  # before the header's problems: a served episode has no simulator to compare
        raise _Unreplayable(f"unknown backend {episode.backend!r} (this replayer runs {BACKEND} and logged "
                            "LeRobot episodes)")  # fmt: skip
    if ctx.problem is not None:
        raise _Unreplayable(ctx.problem)
    if route is None:
        raise _Unreplayable(_no_route(episode))
    if episode.task is None or episode.axis is None or episode.seed is None:
        raise _Unreplayable("the episode record lacks its task, axis or seed")
    try:
        task = task_by_name(episode.task)
    except KeyError:
        raise _Unreplayable(f"unknown task {episode.task!r}") from None
    size = episode.backend_config.get("image_size", 128)
    if not isinstance(size, int) or isinstance(size, bool):
        raise _Unreplayable(f"backend_config.image_size is {size!r}, not an integer")
    try:
        env = TabletopEnv(task, episode.axis, episode.seed, image_size=size)
    except ValueError as err:
        raise _Unreplayable(str(err)) from None
    return env


def _compare(env: TabletopEnv, policy: FrozenPolicy, route: Route, episode: Episode,
             logged: list[Step]) -> tuple[Divergence | None, int]:  # fmt: skip
    prompt = route.resolved_prompt
    prompt_hash = sha256_text(prompt)
    obs = env.reset()
    if episode.initial_state_sha256 is not None and env.initial_state_sha256 != episode.initial_state_sha256:
        return Divergence(-1, "initial_state", _hashes(episode.initial_state_sha256, env.initial_state_sha256)), 0
    policy.reset()
    success = False
    budget = env.task.max_steps
    for i, step in enumerate(logged):
        t = step.t
        if t != i:
            said = f"step {i} is missing (the next logged step is t={t})" if t > i else f"step t={t} is logged again"
            return Divergence(i, "steps", said), i
        if t >= budget:
            return Divergence(t, "steps", f"step {t} is past the task's budget of {budget} steps"), t
        if step.prompt_sha256 != prompt_hash:
            return Divergence(t, "prompt", _hashes(step.prompt_sha256, prompt_hash)), t
        proprio = tuple(float(p) for p in obs["proprio"])
        state = env.state_sha256()
        if state != step.state_sha256:
            gap = _gap(step.proprio, proprio) if step.proprio else None
            extra = f"; proprio differs by up to {gap:.3g}" if gap else "; proprio equal"
            return Divergence(t, "state", _hashes(step.state_sha256, state) + extra, gap), t
        if step.proprio and tuple(step.proprio) != proprio:
            gap = _gap(step.proprio, proprio)
            return Divergence(t, "proprio", f"differs by up to {gap:.3g}", gap), t
        action, shape = flat_action(policy.infer(obs, prompt))
        if shape != step.action_shape:
            replayed = list(shape or (len(action),))
            return Divergence(t, "action", f"shape logged {list(step.chunk_shape)}, replayed {replayed}"), t
        if action != tuple(step.action):
            gap = _gap(step.action, action)
            index = _first_index(step.action, action)
            detail = f"action[{index}] logged {_at(step.action, index)}, replayed {_at(action, index)}"
            return Divergence(t, "action", detail + (f" (max |diff| {gap:.3g})" if gap is not None else ""), gap), t
        if success:
            return Divergence(t, "steps", "the goal already held: the episode should have ended"), t
        obs = env.step(action)
        success = env.success()
    n = len(logged)
    if n != episode.steps:
        return Divergence(n, "steps", f"episode record says {episode.steps} steps, {n} logged"), n
    if not success and n < budget:
        return Divergence(n, "steps", f"logged {n} steps, but the goal does not hold and the budget is not spent"), n
    # Only an episode that never stepped may be unjudged: the replay judged this one.
    if (episode.success is not None or n > 0) and success != episode.success:
        return Divergence(n, "success", f"logged success={episode.success}, replayed {success}"), n
    return None, n


def _hashes(logged: str, replayed: str) -> str:
    return f"logged {logged[:12]}..., replayed {replayed[:12]}..."


def _gap(a: Sequence[float], b: Sequence[float]) -> float | None:
    if len(a) != len(b):
        return None
    return max((abs(x - y) for x, y in zip(a, b, strict=True)), default=0.0)


def _first_index(a: Sequence[float], b: Sequence[float]) -> int:
    for i, (x, y) in enumerate(zip(a, b, strict=False)):
        if x != y and not (math.isnan(x) and math.isnan(y)):
            return i
    return min(len(a), len(b))


def _at(values: Sequence[float], i: int) -> str:
    return repr(values[i]) if i < len(values) else "<missing>"
