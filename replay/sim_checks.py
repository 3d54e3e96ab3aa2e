"""What a simulated episode's record must agree with before its first step is replayed.

The replayer rebuilds an episode from its task, axis and seed; everything else the record says about
where the episode ran follows from those three (and, for traces that record it, the run seed), so an
edited label is a divergence before step 0 (`Divergence.t == -1`), never a silent "identical":

- `suite` and `cell`: the task's suite, and `<suite>/<axis>`;
- `instruction`: the route's instruction is what the axis gives the task (the language axis's rewrite
  of the task's instruction under the seed, else the task's own instruction), as `replay.evaluate.plan`;
- `scene`: the MJCF rebuilt from the record hashes as logged (same MuJoCo version: the replayer has
  refused another one already; another town version is "cannot replay here");
- `perturbation`: the recorded parameters are the rebuilt perturbation's (`Perturbation.as_dict`);
- `seed`: with `backend_config.run_seed` and `cell_index` recorded, the seed is the plan's
  `episode_seed(run_seed, suite, axis, cell_index)`; one file's episodes share one run seed (`run_seed`,
  checked by the replayer).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

from replay.divergence import Divergence
from schema.records import Episode, Route, RunHeader

if TYPE_CHECKING:
    from replay.sim.env import TabletopEnv
    from replay.sim.tasks import SimTask

RUN_SEED = "run_seed"
CELL_INDEX = "cell_index"
NO_RUN_SEED = "run seed not recorded (a trace from before run_seed): the episode's seed is not checked against the plan"


class SceneVersionError(Exception):
    """The model hash differs and the trace was written by another town version (not a divergence)."""


def expected_instruction(task: SimTask, axis: str, seed: int) -> str:
    """The instruction an episode of `task` on `axis` with `seed` runs under (`replay.evaluate.plan`)."""
    from replay.sim.language import rewrite

    return rewrite(task.instruction, seed) if axis == "language" else task.instruction


def run_seed_of(episode: Episode) -> int | None:
    """The run seed recorded in the episode's backend_config, or None for a trace without one."""
    value = episode.backend_config.get(RUN_SEED)
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def label_divergence(header: RunHeader, route: Route, episode: Episode, task: SimTask,
                     env: TabletopEnv) -> Divergence | None:  # fmt: skip
    """The first label of `episode` that its task, axis and seed (rebuilt into `env`) contradict, or None.

    Raises `SceneVersionError` when the model hash differs and the header names another town version.
    """
    assert episode.axis is not None and episode.seed is not None
    axis, seed = episode.axis, episode.seed
    if episode.suite != task.suite:
        return Divergence(-1, "suite", f"logged {episode.suite!r}, but task {task.name!r} is of suite {task.suite!r}")
    cell = f"{task.suite}/{axis}"
    if episode.cell != cell:
        return Divergence(-1, "cell", f"logged {episode.cell!r}, but suite and axis give {cell!r}")
    want = expected_instruction(task, axis, seed)
    if route.instruction != want:
        source = f"the language axis's rewrite under seed {seed}" if axis == "language" else "the task's instruction"
        return Divergence(-1, "instruction", f"the route's instruction {route.instruction!r} is not {source} "
                                             f"{want!r} (axis {axis!r})")  # fmt: skip
    if episode.model_sha256 is not None and env.model_sha256 != episode.model_sha256:
        _check_version(header)
        said = f"{env.model_sha256[:12]}..., logged {episode.model_sha256[:12]}..."
        return Divergence(-1, "scene", f"the model rebuilt from task, axis {axis!r} and seed hashes {said}")
    rebuilt = _normal(env.perturbation.as_dict())
    logged = _normal(episode.perturbation)
    if logged != rebuilt:
        keys = sorted(k for k in {*logged, *rebuilt} if logged.get(k) != rebuilt.get(k))
        shown = ", ".join(f"{k} logged {logged.get(k, '<absent>')!r}, rebuilt {rebuilt.get(k, '<absent>')!r}"
                          for k in keys[:3])  # fmt: skip
        return Divergence(-1, "perturbation", shown + (f" (and {len(keys) - 3} more)" if len(keys) > 3 else ""))
    return _seed_divergence(episode, axis, seed)


def _seed_divergence(episode: Episode, axis: str, seed: int) -> Divergence | None:
    from replay.evaluate import episode_seed

    config = episode.backend_config
    if RUN_SEED not in config:
        return None
    run_seed, index = config.get(RUN_SEED), config.get(CELL_INDEX)
    for name, value in ((RUN_SEED, run_seed), (CELL_INDEX, index)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            return Divergence(-1, "seed", f"backend_config.{name} is {value!r}, not a non-negative integer")
    assert isinstance(run_seed, int) and isinstance(index, int)
    want = episode_seed(run_seed, str(episode.suite), axis, index)
    if seed != want:
        return Divergence(-1, "seed", f"logged seed {seed}, but run seed {run_seed} gives episode {index} of cell "
                                      f"{episode.cell} the seed {want}")  # fmt: skip
    return None


def _check_version(header: RunHeader) -> None:
    from importlib.metadata import PackageNotFoundError, version

    from schema.constants import DISTRIBUTION

    try:
        here = version(DISTRIBUTION)
    except PackageNotFoundError:  # pragma: no cover - the package is installed wherever town runs
        return
    if header.software_version != here:
        raise SceneVersionError(f"model hash differs and the trace was written by town {header.software_version} "
                                f"(this is {here}): its scene code may differ")  # fmt: skip


def _normal(values: Mapping[str, object]) -> dict[str, object]:
    return {k: tuple(v) if isinstance(v, list | tuple) else v for k, v in values.items()}
