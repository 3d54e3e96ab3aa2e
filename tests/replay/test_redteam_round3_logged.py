"""Red team round 3, LeRobot import and logged replay: the holes it found, on datasets written by lerobot 0.3.2.

- routes exchanged between two imported episodes (steps re-pointed, hashes recomputed by the forger) passed
  `town verify` and replayed "tracked": I2 now checks an imported episode's route against its dataset episode
  (`verifier.imported_checks`), and replay says the episode diverged at its route;
- an edited `meta/episodes_stats.jsonl` crashed the import inside lerobot's `aggregate_stats`: it is now refused in
  one line naming the file and the field (exit 2);
- a dataset of another arm (SO-100, 6 values a frame; `robot_type` "aloha") imported, then stopped `town replay`
  with a usage error naming no file (or replayed on the PiPER model and was called "tracked"): the import says the
  episodes are not replayable on the PiPER model, and replay calls each such episode unreplayable, replaying the
  other files and writing `--json`;
- minor: a non-finite `--joint-tolerance` accepted, a divergence under a tiny tolerance printing one number twice,
  a one-frame episode called "identical", the last command's check unsaid, a route logged after its episode
  called "not in the file".
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

from replay.lerobot import synthetic  # noqa: E402
from replay.lerobot.dataset import read_dataset  # noqa: E402
from schema.records import PolicyInfo  # noqa: E402
from schema.writer import TraceWriter  # noqa: E402
from tests.verifier import forge  # noqa: E402
from town_cli.main import main  # noqa: E402
from town_core.interface import TownInterface  # noqa: E402
from verifier.scan import check_file  # noqa: E402

POLICY_INFO = PolicyInfo(policy_id="pi05-piper", parameter_sha256="ab" * 32)
POLICY = ["--policy", POLICY_INFO.policy_id, "--policy-sha256", POLICY_INFO.parameter_sha256]
LENGTHS = (12, 10, 14)
STATS = "meta/episodes_stats.jsonl"
Json = dict[str, Any]


@pytest.fixture(scope="module")
def piper_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three PiPER episodes (states simulated on the model), two tasks, written by lerobot 0.3.2."""
    root = tmp_path_factory.mktemp("rt3") / "piper"
    synthetic.write_v21(root, synthetic.episodes(3, LENGTHS, seed=7, states="simulate", tasks=synthetic.TASKS[:2]))
    return root


@pytest.fixture(scope="module")
def imported(piper_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rt3-trace") / "piper.mcap"
    assert main(["import", "lerobot", str(piper_root), "--out", str(out), *POLICY]) == 0
    return out


def _i2(path: Path) -> list[str]:
    tally = check_file(path).tallies.get("I2")
    return [] if tally is None else [o.reason for o in tally.offenders if not o.warning]


# ---------------------------------------------------------------------------------------------
# 1. routes exchanged between imported episodes
# ---------------------------------------------------------------------------------------------


def _exchange(with_input_ids: bool) -> Callable[[forge.Trace], None]:
    """Red team l10's forgery: episode 0's and episode 1's routes exchanged (both routes first, steps and records
    re-pointed; `forge.write` recomputes the prompt hashes), and with `with_input_ids` their input ids too."""

    def change(trace: forge.Trace) -> None:
        episodes = [trace.messages[i].data for i in trace.indexes(forge.EPISODE)]
        e0, e1 = episodes[0], episodes[1]
        routes = trace.routes()
        r1 = next(trace.messages[i] for i in routes if trace.messages[i].data["route_id"] == e1["route_id"])
        trace.messages.remove(r1)
        trace.messages.insert(routes[0] + 1, r1)
        a, b = e0["route_id"], e1["route_id"]
        for m in trace.messages:
            if m.topic == forge.STEP and m.data["episode_id"] in (e0["episode_id"], e1["episode_id"]):
                m.data["route_id"] = b if m.data["episode_id"] == e0["episode_id"] else a
        e0["route_id"], e1["route_id"] = b, a
        if with_input_ids:
            r0 = trace.messages[routes[0]]
            r0.data["input_id"], r1.data["input_id"] = r1.data["input_id"], r0.data["input_id"]

    return change


def _forged(src: Path, dst: Path, change: Callable[[forge.Trace], None]) -> Path:
    trace = forge.load(src)
    change(trace)
    return forge.write(trace, dst)


def test_the_untouched_import_passes_the_imported_route_checks(imported: Path) -> None:
    assert _i2(imported) == []


@pytest.mark.parametrize(("with_input_ids", "reason"), [
    (False, "episode episode_000000: its route {b} was decided for input_id '1', not for dataset episode 0"),
    (True, "episode episode_000000: its re-resolved route {b} resolved the instruction 'pick up the banana"),
], ids=["routes exchanged", "routes and their input ids exchanged"])  # fmt: skip
def test_routes_exchanged_between_imported_episodes_violate_i2_and_diverge_in_replay(
    imported: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], with_input_ids: bool, reason: str
) -> None:
    forged = _forged(imported, tmp_path / "exchanged.mcap", _exchange(with_input_ids))
    trace = forge.load(forged)
    b = next(m.data["route_id"] for m in trace.messages if m.topic == forge.EPISODE)
    found = _i2(forged)
    assert any(r.startswith(reason.format(b=b)) for r in found), found
    # Nothing else gives it away: each route has one episode, every step its route's p*.
    assert not [r for r in found if "prompt hash" in r or "already used" in r], found
    assert main(["verify", str(forged)]) == 1
    capsys.readouterr()
    assert main(["replay", str(forged)]) == 1
    out = capsys.readouterr().out
    assert "episode_000000  diverged before the first step: route: " in out
    assert "episode_000001  diverged before the first step: route: " in out
    assert "episode_000002  tracked within tolerance" in out


def test_recorded_routes_exchanged_violate_i2(piper_root: Path, make_town: Callable[..., TownInterface],
                                              tmp_path: Path) -> None:  # fmt: skip
    # The deployed gate's route trace: dataset episode k's route has input id "k" (`town import --routes`).
    town = make_town(renderer="pi05", run_id="gate")
    gate = tmp_path / "gate.mcap"
    tasks = {e.index: e.task for e in read_dataset(piper_root).episodes}
    with TraceWriter(gate, town.header.model_copy(update={"policy": POLICY_INFO})) as writer:
        for index, task in tasks.items():
            writer.write(town.resolve(task, input_id=str(index)).route)
    out = tmp_path / "recorded.mcap"
    assert main(["import", "lerobot", str(piper_root), "--out", str(out), "--routes", str(gate)]) == 0
    assert _i2(out) == []
    found = _i2(_forged(out, tmp_path / "exchanged.mcap", _exchange(with_input_ids=False)))
    assert any("episode episode_000000: its route " in r and "was decided for input_id '1', not for dataset "
               "episode 0" in r for r in found), found  # fmt: skip


def test_an_imported_record_whose_index_is_not_its_id_violates_i2(imported: Path, tmp_path: Path) -> None:
    def change(trace: forge.Trace) -> None:
        trace.messages[trace.indexes(forge.EPISODE)[2]].data["backend_config"]["episode_index"] = "2"

    found = _i2(_forged(imported, tmp_path / "index.mcap", change))
    assert any("episode_000002: imported (re_resolved route) but backend_config.episode_index is '2'" in r
               for r in found), found  # fmt: skip


# ---------------------------------------------------------------------------------------------
# 2. meta/episodes_stats.jsonl edited
# ---------------------------------------------------------------------------------------------


def _each(edit: Callable[[Json], object]) -> Callable[[list[Json]], list[Json]]:
    def apply(lines: list[Json]) -> list[Json]:
        for line in lines:
            edit(line["stats"])
        return lines

    return apply


STATS_EDITS: dict[str, tuple[Callable[[list[Json]], list[Json]], str]] = {
    "std dropped": (_each(lambda s: s["action"].pop("std")), ":1: field 'stats.action': missing 'std'"),
    "feature a string": (_each(lambda s: s.update(action="n/a")), ":1: field 'stats.action': expected an object"),
    "short mean": (_each(lambda s: s["action"].update(mean=s["action"]["mean"][:3])),
                   ":1: field 'stats.action.mean': shape [3], the feature's stats have shape [7]"),
    "count text": (_each(lambda s: s["action"].update(count=["many"])), ":1: field 'stats.action.count': expected"),
    "mean as text numbers": (_each(lambda s: s["action"].update(mean=[str(v) for v in s["action"]["mean"]])),
                             ":1: field 'stats.action.mean': expected a list of finite numbers"),
    "empty stats": (_each(lambda s: s.clear()), ":1: field 'stats.observation.state': missing"),
    "one episode only": (lambda lines: lines[:1], ": field 'episode_index': no stats line for episode 1"),
    "an episode twice": (lambda lines: [*lines, lines[0]], ":4: field 'episode_index': episode 0's stats again"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(STATS_EDITS))
def test_edited_episode_stats_are_refused_in_one_line_before_lerobot_reads_them(
    piper_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str
) -> None:
    edit, message = STATS_EDITS[case]
    root = tmp_path / "dataset"
    shutil.copytree(piper_root, root)
    path = root / STATS
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    path.write_text("".join(json.dumps(line) + "\n" for line in edit(lines)))
    out = tmp_path / "t.mcap"
    assert main(["import", "lerobot", str(root), "--out", str(out), *POLICY]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{path}{message}" in err[0], err
    assert not out.exists()


# ---------------------------------------------------------------------------------------------
# 3. datasets of other arms
# ---------------------------------------------------------------------------------------------


def _other_arm(root: Path, robot_type: str) -> Path:
    """One 30-frame episode of a 6-joint arm, written by lerobot 0.3.2 (red team l05's dataset)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    names = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
    spec = {"dtype": "float32", "shape": (6,), "names": names}
    dataset = LeRobotDataset.create("town/other_arm", fps=30, root=root, robot_type=robot_type, use_videos=False,
                                    features={"observation.state": dict(spec), "action": dict(spec)})  # fmt: skip
    commands = np.cumsum(np.random.default_rng(0).normal(0, 0.01, (30, 6)), axis=0).astype(np.float32)
    for t in range(30):
        dataset.add_frame({"observation.state": commands[max(t - 1, 0)], "action": commands[t]},
                          task="put the bowl on the plate")  # fmt: skip
    dataset.save_episode()
    return root


@pytest.mark.parametrize(("make", "note", "reason"), [
    (lambda r, base: _other_arm(r, "so100"), "meta/info.json: field 'robot_type': 'so100' is not the AgileX PiPER",
     "robot_type 'so100' is not the AgileX PiPER"),
    (lambda r, base: _other_arm(r, "piper"), "meta/info.json: field 'features.observation.state.shape': 6 values a "
     "frame, not the PiPER's 7", "step t=0 logs 6 state values and 6 command values"),
    (lambda r, base: _robot_type(shutil.copytree(base, r), "aloha"), "field 'robot_type': 'aloha' is not the AgileX "
     "PiPER", "robot_type 'aloha' is not the AgileX PiPER"),
], ids=["so100", "6 values named piper", "aloha"])  # fmt: skip
def test_another_arm_imports_with_a_note_and_only_its_episodes_are_unreplayable(
    piper_root: Path, imported: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
    make: Callable[[Path, Path], Path], note: str, reason: str,
) -> None:  # fmt: skip
    root = make(tmp_path / "other", piper_root)
    out = tmp_path / "other.mcap"
    assert main(["import", "lerobot", str(root), "--out", str(out), *POLICY]) == 0
    printed = capsys.readouterr().out
    assert "not replayable on the PiPER model" in printed and note in printed, printed
    assert main(["verify", str(out)]) == 0  # the gate's audit holds for any arm
    capsys.readouterr()
    report = tmp_path / "replay.json"
    # The other arm first: the PiPER trace after it is still replayed, and the JSON written.
    assert main(["replay", str(out), str(imported), "--json", str(report)]) == 2
    printed = capsys.readouterr().out
    assert f"{out}  episode_000000  cannot replay here: {reason}" in printed, printed
    assert printed.count(f"{imported}  episode_") == len(LENGTHS) and "tracked within tolerance" in printed
    rows = json.loads(report.read_text())["episodes"]
    assert [r["status"] for r in rows if r["file"] == str(out)] == ["unreplayable"] * len(
        {r["episode_id"] for r in rows if r["file"] == str(out)})
    assert all(r["status"] == "tracked" for r in rows if r["file"] == str(imported))


def _robot_type(root: object, robot_type: str) -> Path:
    path = Path(str(root)) / "meta/info.json"
    info = json.loads(path.read_text())
    info["robot_type"] = robot_type
    path.write_text(json.dumps(info, indent=4))
    return Path(str(root))


def test_a_piper_dataset_imports_without_the_note(piper_root: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    assert main(["import", "lerobot", str(piper_root), "--out", str(tmp_path / "t.mcap"), *POLICY]) == 0
    assert "not replayable" not in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------
# 4. minor: tolerances, tiny episodes, the last command, a route logged late
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", ["inf", "nan", "-1", "-inf"])
@pytest.mark.parametrize("option", ["--joint-tolerance", "--action-tolerance"])
def test_a_tolerance_that_is_not_finite_and_non_negative_is_a_usage_error(
    imported: Path, capsys: pytest.CaptureFixture[str], option: str, value: str
) -> None:
    assert main(["replay", str(imported), f"{option}={value}"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{option} must be a finite non-negative number" in err[0], err


def test_a_zero_tolerance_divergence_prints_the_difference(imported: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    assert main(["replay", str(imported), "--episode", "episode_000000", "--joint-tolerance", "0"]) == 1
    line = next(x for x in capsys.readouterr().out.splitlines() if "diverged at step" in x)
    # float32 states replayed in float64: the two values print alike to 6 digits, the difference does not.
    assert " (differ by " in line and " rad) (beyond the tolerance: 0 per joint)" in line, line


def test_a_one_frame_episode_is_not_called_identical(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "tiny"
    episodes = synthetic.episodes(2, 12, seed=3, states="simulate", tasks=synthetic.TASKS[:2])
    first = dataclasses.replace(episodes[0], actions=episodes[0].actions[:1], states=episodes[0].states[:1])
    synthetic.write_v21(root, [first, episodes[1]])
    out = tmp_path / "tiny.mcap"
    assert main(["import", "lerobot", str(root), "--out", str(out), *POLICY]) == 0
    capsys.readouterr()
    assert main(["replay", str(out)]) == 2
    printed = capsys.readouterr().out
    assert "episode_000000  cannot replay here: an episode of 1 frame: its only state precedes its only command" \
        in printed and "identical" not in printed.split("\n")[0], printed  # fmt: skip
    assert "episode_000001  tracked within tolerance over 12 steps" in printed


def test_the_last_command_is_said_to_be_checked_for_limits_and_spikes_only(
    imported: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["replay", str(imported), "--episode", "episode_000002"]) == 0
    assert (f"last command (step {LENGTHS[2] - 1}) followed by no logged state: checked against the joint limits "
            "and for spikes only") in capsys.readouterr().out  # fmt: skip


def test_a_route_logged_after_its_episode_is_said_to_be(imported: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    def change(trace: forge.Trace) -> None:
        route = trace.messages.pop(trace.routes()[0])
        trace.messages.insert(trace.indexes(forge.EPISODE)[0] + 1, route)  # just after episode 0's record

    forged = _forged(imported, tmp_path / "late.mcap", change)
    report = tmp_path / "late.json"
    assert main(["replay", str(forged), "--json", str(report)]) == 2
    printed = capsys.readouterr().out
    route = next(r["reason"] for r in json.loads(report.read_text())["episodes"] if r["episode_id"] == "episode_000000")
    assert "is logged after its episode" in route and "not in the file" not in printed, printed
    assert printed.count("tracked within tolerance over") == 2


def test_an_episode_waiting_for_its_route_is_reported_before_the_damage(imported: Path, tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    def change(trace: forge.Trace) -> None:
        route = trace.messages.pop(trace.routes()[0])
        trace.messages.insert(trace.indexes(forge.EPISODE)[0] + 1, route)

    cut = forge.cut_at_end(_forged(imported, tmp_path / "late.mcap", change), tmp_path / "cut.mcap")
    assert main(["replay", str(cut)]) == 2
    captured = capsys.readouterr()
    assert "episode_000000  cannot replay here: route " in captured.out and "logged after its episode" in captured.out
    assert f"{cut}: cannot read further" in captured.err and "1 damaged file(s)" in captured.out
