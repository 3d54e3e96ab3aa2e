"""`town report` names, per pair of arms, the episodes that have no partner on the same initial state."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from schema.hashing import sha256_text
from tests.verifier.test_unpaired_report import Still
from town_core.interface import TownInterface
from town_core.recording import EpisodeRecorder
from verifier.audit_report import write_report


def _arm(town: TownInterface, path: Path, states: list[str]) -> Path:
    with EpisodeRecorder(town, Still(), path, backend="mujoco-tabletop") as recorder:
        for i, state in enumerate(states):
            episode = recorder.start("put the white mug on the plate", episode_id=f"object/none/{i:05d}",
                                     suite="object", task="mug", axis="none", cell="object/none")  # fmt: skip
            episode.act({}, state_sha256=sha256_text(f"{state}/0"))
            episode.finish(success=i % 2 == 0, initial_state_sha256=sha256_text(state))
    return path


def _section(tmp_path: Path) -> str:
    write_report([str(tmp_path / "base.mcap"), str(tmp_path / "town.mcap")], tmp_path / "report")
    text = (tmp_path / "report/report.md").read_text(encoding="utf-8")
    return text[text.index("## Episodes without a partner") :] if "## Episodes without a partner" in text else ""


def test_an_episode_reseeded_in_one_arm_is_named_unpaired(make_town: Callable[..., TownInterface],
                                                          tmp_path: Path) -> None:  # fmt: skip
    # Episode 1 of the town arm starts from another initial state (re-run from another seed): both arms' episode 1
    # lose their partner, and episode 0 still pairs.
    _arm(make_town(method="base", run_id="eval-x-base"), tmp_path / "base.mcap", ["s0", "s1"])
    _arm(make_town(method="town", run_id="eval-x-town"), tmp_path / "town.mcap", ["s0", "s1-reseeded"])
    rows = [line for line in _section(tmp_path).splitlines() if line.startswith("| pi05-piper")]
    assert len(rows) == 1
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    assert cells == ["pi05-piper", "base/strict", "town/strict", "1: object/none/00001", "1: object/none/00001"]


def test_fully_paired_arms_get_no_section(make_town: Callable[..., TownInterface], tmp_path: Path) -> None:
    _arm(make_town(method="base", run_id="eval-y-base"), tmp_path / "base.mcap", ["s0", "s1"])
    _arm(make_town(method="town", run_id="eval-y-town"), tmp_path / "town.mcap", ["s0", "s1"])
    assert _section(tmp_path) == ""
