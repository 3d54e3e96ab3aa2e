"""`town report` on logged (unpaired) trials: the paper's PiPER comparison, re-checked."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from schema.hashing import sha256_text
from town_core.interface import TownInterface
from town_core.recording import EpisodeRecorder
from verifier.audit_report import write_report


class Still:
    """A frozen policy that never moves (the outcome is what the logged trial says)."""

    policy_id = "pi05-piper"
    parameter_sha256 = sha256_text("pi05 checkpoint")

    def infer(self, observation: Mapping[str, Any], prompt: str) -> Sequence[float]:
        return (0.0,) * 7

    def reset(self) -> None:
        pass


def _trials(town: TownInterface, path: Path, successes: int, n: int) -> Path:
    with EpisodeRecorder(town, Still(), path, backend="lerobot:piper") as recorder:
        for i in range(n):
            episode = recorder.start("put the white mug on the plate", episode_id=f"trial-{i}", suite="kitchen")
            episode.act({}, state_sha256=sha256_text(f"{i}"))
            episode.finish(success=i < successes)  # no initial-state hash: a physical trial
    return path


def test_logged_trials_get_wilson_intervals_and_the_two_sided_fisher_test(
        make_town: Callable[..., TownInterface], tmp_path: Path) -> None:  # fmt: skip
    # The paper's physical study: 79/150 (Base) against 118/150 (TOWN-VLA), p = 3.16e-06.
    # Two runs, two run ids (as every interface draws its own): one run id's episode is loaded once.
    _trials(make_town(method="base", renderer="pi05", run_id="piper-base"), tmp_path / "base.mcap", 79, 150)
    _trials(make_town(method="town", renderer="pi05", run_id="piper-town"), tmp_path / "town.mcap", 118, 150)
    write_report([str(tmp_path / "base.mcap"), str(tmp_path / "town.mcap")], tmp_path / "report")
    text = (tmp_path / "report/report.md").read_text(encoding="utf-8")
    section = text[text.index("## Logged trials by scene (unpaired)"):]
    rows = [line for line in section.splitlines() if line.startswith("| kitchen") or line.startswith("| all scenes")]
    assert len(rows) == 2
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[1] == "base/strict" and cells[3] == "town/strict"
        assert cells[2].startswith("52.7 (79/150) [") and cells[4].startswith("78.7 (118/150) [")
        assert cells[5] == "+26.00" and cells[6] == "3.16e-06"
