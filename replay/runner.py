"""The episode loop shared by evaluation: the simulator steps, the recorder writes."""

from __future__ import annotations

from typing import TYPE_CHECKING

from schema.records import Episode, Scalar

if TYPE_CHECKING:
    from replay.sim.env import TabletopEnv
    from town_core.recording import RecordedEpisode


def backend_config(env: TabletopEnv, *, run_seed: int | None = None,
                   cell_index: int | None = None) -> dict[str, Scalar]:  # fmt: skip
    """What the replayer needs besides task, axis and seed to rebuild `env`, and where the seed came from:
    `run_seed` and `cell_index` (the episode's index in its cell), from which `replay.evaluate.episode_seed`
    derives the seed, so that replay can check it (`replay.sim_checks`)."""
    config: dict[str, Scalar] = {"image_size": env.image_size}
    if run_seed is not None and cell_index is not None:
        config.update(run_seed=run_seed, cell_index=cell_index)
    return config


def run_episode(env: TabletopEnv, episode: RecordedEpisode, max_steps: int, *, image_every: int = 0,
                run_seed: int | None = None, cell_index: int | None = None) -> Episode:  # fmt: skip
    """Run one recorded episode from `env`'s initial state until success or `max_steps`.

    Each step records the hash of the simulator state the policy observed and its proprioception;
    the episode ends at the first step after which the goal holds, as LIBERO's evaluation does.
    Records are placed on the episode's sim clock: step t at t x the control period, the episode
    record when its last action has run. `image_every` > 0 also writes the Foxglove camera frames
    (every `image_every` steps), end-effector pose and path (`replay.foxglove_frames`). `run_seed` and
    `cell_index` (both or neither) are recorded in the episode's backend_config.
    """
    from replay.foxglove_frames import EpisodeFrames
    from replay.sim.env import CONTROL_DT  # the simulator is loaded already: `env` is one

    frames = EpisodeFrames(episode, image_every=image_every, control_dt=CONTROL_DT) if image_every > 0 else None
    obs = env.reset()
    success = False
    for _ in range(max_steps):
        action = episode.act(obs, state_sha256=env.state_sha256(), proprio=obs["proprio"], time_s=env.t * CONTROL_DT)
        if frames is not None:
            frames.step(env, obs, env.t)
        obs = env.step(action)
        success = env.success()
        if success:
            break
    if frames is not None:
        frames.finish(env.t)
    return episode.finish(
        time_s=env.t * CONTROL_DT,
        success=success,
        initial_state_sha256=env.initial_state_sha256,
        model_sha256=env.model_sha256,
        backend_config=backend_config(env, run_seed=run_seed, cell_index=cell_index),
        perturbation=env.perturbation.as_dict(),
    )
