"""Red team round 3, simulated replay: edited episode records must not replay "identical".

Each attack forges a real `town eval` trace with the project's forger (`tests.verifier.forge`: every hash,
seq and count recomputed), so only the edited meaning is left for replay to find. Re-runs use the real
simulator and the real reference policy, so every re-run step's state hash and action is genuine.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from replay.evaluate import EvalConfig, episode_seed, run_eval
from replay.replayer import EpisodeReplay, replay_file
from replay.sim.axes import perturbation
from replay.sim.env import TabletopEnv
from replay.sim.tasks import task_by_name
from replay.sim_checks import NO_RUN_SEED
from schema.constants import TOPIC_EPISODE, TOPIC_ROUTE, TOPIC_STEP
from tests.verifier import forge
from town_cli.main import main
from town_core.recording import flat_action

# Two cells (none, noise) of one suite; capsule_wrong_object fails its episodes (the 300-step budget spent).
CONFIG = EvalConfig(suites=("object",), axes=("none", "noise"), methods=("base", "capsule_wrong_object"),
                    episodes_per_cell=1, seed=5)  # fmt: skip
Json = dict[str, Any]


@pytest.fixture(scope="module")
def eval_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch

    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("rt3")
    run_eval(CONFIG, out, jobs=1, progress=False)
    return out


def _episodes(t: forge.Trace) -> list[Json]:
    return [m.data for m in t.messages if m.topic == TOPIC_EPISODE]


def _route(t: forge.Trace, e: Json) -> Json:
    return next(m.data for m in t.messages if m.topic == TOPIC_ROUTE and m.data["route_id"] == e["route_id"])


def _forged(src: Path, dst: Path, change: Callable[[forge.Trace], None]) -> Path:
    t = forge.load(src)
    change(t)
    return forge.write(t, dst)


def _replay(path: Path) -> list[EpisodeReplay]:
    return list(replay_file(path))


def _first(path: Path) -> EpisodeReplay:
    return _replay(path)[0]


def _diverged(r: EpisodeReplay, t: int, quantity: str) -> None:
    assert r.status == "diverged" and r.divergence is not None, r.describe()
    assert (r.divergence.t, r.divergence.quantity) == (t, quantity), r.describe()


def _rerun(t: forge.Trace, e: Json, seed: int, extra: int = 0) -> None:
    """Replace episode `e`'s steps with a genuine run from `seed` (the plan's budget plus `extra` steps)."""
    from replay.policy.registry import for_policy_id

    steps = [m for m in t.messages if m.topic == TOPIC_STEP and m.data["episode_id"] == e["episode_id"]]
    task = task_by_name(e["task"])
    env = TabletopEnv(task, e["axis"], seed, image_size=e["backend_config"]["image_size"])
    policy = for_policy_id(t.header["policy"]["policy_id"], renderer=t.header["renderer"], image_size=env.image_size)
    prompt = _route(t, e)["resolved_prompt"]
    obs, new, success = env.reset(), [], False
    policy.reset()
    while len(new) < task.max_steps + extra and not success:
        action, _ = flat_action(policy.infer(obs, prompt))
        d = dict(steps[0].data, t=len(new), action=list(action), state_sha256=env.state_sha256(),
                 proprio=[float(x) for x in obs["proprio"]])  # fmt: skip
        new.append(forge.Msg(TOPIC_STEP, d, steps[-1].log_time, steps[-1].publish_time))
        obs = env.step(action)
        success = env.success()
    at = t.messages.index(steps[0])
    for m in steps:
        t.messages.remove(m)
    t.messages[at:at] = new
    e.update(seed=seed, initial_state_sha256=env.initial_state_sha256, model_sha256=env.model_sha256, steps=len(new),
             success=success, perturbation=perturbation(e["axis"], seed).as_dict())  # fmt: skip
    env.close()


@pytest.mark.slow
def test_honest_traces_record_the_run_seed_and_replay_identically(eval_dir: Path) -> None:
    for method in CONFIG.methods:
        results = _replay(eval_dir / f"eval-{method}-s0.mcap")
        assert [r.status for r in results] == ["identical"] * 2, [r.describe() for r in results]
        assert all(not r.details for r in results)
    t = forge.load(eval_dir / "eval-base-s0.mcap")
    for e in _episodes(t):
        assert e["backend_config"] == {"image_size": 128, "run_seed": 5, "cell_index": 0}
        assert e["seed"] == episode_seed(5, "object", e["axis"], 0)


@pytest.mark.slow
def test_axis_relabelled_to_language_is_an_instruction_divergence(eval_dir: Path, tmp_path: Path) -> None:
    def change(t: forge.Trace) -> None:
        e = _episodes(t)[0]
        e.update(axis="language", cell="object/language", perturbation=perturbation("language", e["seed"]).as_dict())

    r = _first(_forged(eval_dir / "eval-base-s0.mcap", tmp_path / "lang.mcap", change))
    _diverged(r, -1, "instruction")
    assert "language axis's rewrite" in r.describe()


@pytest.mark.slow
@pytest.mark.parametrize("axis", ["light", "background", "camera"])
def test_axis_relabelled_to_a_visual_axis_is_a_scene_divergence(
        eval_dir: Path, tmp_path: Path, axis: str, capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    def change(t: forge.Trace) -> None:
        e = _episodes(t)[0]
        e.update(axis=axis, cell=f"object/{axis}", perturbation=perturbation(axis, e["seed"]).as_dict())

    dst = _forged(eval_dir / "eval-base-s0.mcap", tmp_path / f"{axis}.mcap", change)
    _diverged(_first(dst), -1, "scene")
    assert main(["replay", str(dst)]) == 1
    assert "diverged before the first step: scene:" in capsys.readouterr().out


@pytest.mark.slow
def test_a_model_hash_from_another_town_version_cannot_be_replayed_here(eval_dir: Path, tmp_path: Path) -> None:
    def change(t: forge.Trace) -> None:
        t.header["software_version"] = "0.0.1"
        _episodes(t)[0]["model_sha256"] = "0" * 64

    dst = _forged(eval_dir / "eval-base-s0.mcap", tmp_path / "old.mcap", change)
    r = _first(dst)
    assert r.status == "unreplayable" and "written by town 0.0.1" in (r.reason or ""), r.describe()
    assert main(["replay", str(dst)]) == 2


@pytest.mark.slow
@pytest.mark.parametrize(
    ("fields", "quantity"),
    [({"suite": "goal", "cell": "goal/none"}, "suite"), ({"cell": "object/noise"}, "cell")],
    ids=["suite", "cell"],
)
def test_suite_and_cell_must_follow_from_task_and_axis(eval_dir: Path, tmp_path: Path, fields: Json,
                                                       quantity: str) -> None:  # fmt: skip
    dst = _forged(eval_dir / "eval-base-s0.mcap", tmp_path / "s.mcap", lambda t: _episodes(t)[0].update(fields))
    _diverged(_first(dst), -1, quantity)


@pytest.mark.slow
def test_an_edited_perturbation_is_a_divergence(eval_dir: Path, tmp_path: Path) -> None:
    def change(t: forge.Trace) -> None:
        e = _episodes(t)[1]  # the noise cell
        e["perturbation"] = dict(e["perturbation"], severity=0.9)

    r = _replay(_forged(eval_dir / "eval-base-s0.mcap", tmp_path / "p.mcap", change))[1]
    _diverged(r, -1, "perturbation")
    assert "severity logged 0.9" in r.describe()


@pytest.mark.slow
@pytest.mark.parametrize("method", ["base", "capsule_wrong_object"])
def test_an_unjudged_episode_that_stepped_is_a_success_divergence(eval_dir: Path, tmp_path: Path, method: str) -> None:
    def change(t: forge.Trace) -> None:
        _episodes(t)[0]["success"] = None

    r = _first(_forged(eval_dir / f"eval-{method}-s0.mcap", tmp_path / "u.mcap", change))
    assert r.divergence is not None
    _diverged(r, r.divergence.t, "success")
    assert r.divergence.t > 0 and "logged success=None" in r.describe()


@pytest.mark.slow
def test_steps_past_the_budget_are_a_steps_divergence(eval_dir: Path, tmp_path: Path) -> None:
    src = eval_dir / "eval-capsule_wrong_object-s0.mcap"
    (failed,) = [e for e in _episodes(forge.load(src))[:1] if e["success"] is False and e["steps"] == 300]

    def change(t: forge.Trace) -> None:
        e = _episodes(t)[0]
        _rerun(t, e, e["seed"], extra=3)
        assert e["steps"] == 303 and e["initial_state_sha256"] == failed["initial_state_sha256"]

    r = _first(_forged(src, tmp_path / "b.mcap", change))
    _diverged(r, 300, "steps")
    assert "past the task's budget of 300 steps" in r.describe()


@pytest.mark.slow
def test_a_reseeded_episode_is_a_seed_divergence(eval_dir: Path, tmp_path: Path) -> None:
    def change(t: forge.Trace) -> None:
        e = _episodes(t)[0]
        _rerun(t, e, e["seed"] + 1)

    _diverged(_first(_forged(eval_dir / "eval-base-s0.mcap", tmp_path / "r.mcap", change)), -1, "seed")


@pytest.mark.slow
def test_episodes_of_one_file_share_one_run_seed(eval_dir: Path, tmp_path: Path) -> None:
    def change(t: forge.Trace) -> None:
        e = _episodes(t)[1]  # re-run genuinely as episode 0 of the noise cell of run seed 6
        _rerun(t, e, episode_seed(6, "object", "noise", 0))
        e["backend_config"] = dict(e["backend_config"], run_seed=6)

    first, second = _replay(_forged(eval_dir / "eval-base-s0.mcap", tmp_path / "m.mcap", change))
    assert first.status == "identical", first.describe()
    _diverged(second, -1, "run_seed")


@pytest.mark.slow
def test_a_trace_without_run_seed_replays_and_says_so_once(eval_dir: Path, tmp_path: Path) -> None:
    def change(t: forge.Trace) -> None:
        for e in _episodes(t):
            e["backend_config"] = {"image_size": 128}

    results = _replay(_forged(eval_dir / "eval-base-s0.mcap", tmp_path / "o.mcap", change))
    assert [r.status for r in results] == ["identical"] * 2
    assert [r.details for r in results] == [(NO_RUN_SEED,), ()]


@pytest.mark.slow
def test_an_edited_image_size_is_named(eval_dir: Path, tmp_path: Path) -> None:
    def change(t: forge.Trace) -> None:
        _episodes(t)[0]["backend_config"]["image_size"] = 64

    r = _first(_forged(eval_dir / "eval-base-s0.mcap", tmp_path / "i.mcap", change))
    assert r.status == "unreplayable" and "backend_config.image_size 64" in (r.reason or ""), r.describe()


@pytest.mark.slow
def test_a_removed_step_is_reported_at_its_position(eval_dir: Path, tmp_path: Path) -> None:
    def change(t: forge.Trace) -> None:
        e = _episodes(t)[0]
        victim = next(m for m in t.messages if m.topic == TOPIC_STEP and m.data["episode_id"] == e["episode_id"]
                      and m.data["t"] == 50)  # fmt: skip
        t.messages.remove(victim)

    r = _first(_forged(eval_dir / "eval-capsule_wrong_object-s0.mcap", tmp_path / "g.mcap", change))
    _diverged(r, 50, "steps")
    assert "step 50 is missing" in r.describe()
