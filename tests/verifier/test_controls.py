"""The prompt-form controls verify when honest, and each of their checks fires on a violating edit."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from schema.hashing import sha256_text
from tests.verifier.conftest import libero_instructions, route_into
from tests.verifier.tamper import Json, Tamper, _edit, _set_prompt
from town_core.interface import TownInterface
from verifier.scan import check_file

CONTROLS = ("capsule_wrong_object", "capsule_wrong_target", "append_meaningless")


@pytest.fixture(scope="module")
def control_traces(town: Callable[..., TownInterface], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The 60 LIBERO instructions routed by each control method (paper profile)."""
    folder = tmp_path_factory.mktemp("controls")
    return {m: route_into(town(method=m, profile="paper", run_id=m), folder / f"{m}.mcap", libero_instructions())
            for m in CONTROLS}  # fmt: skip


@pytest.mark.parametrize("method", CONTROLS)
def test_honest_control_traces_verify(control_traces: dict[str, Path], method: str) -> None:
    report = check_file(control_traces[method])
    assert report.error is None
    violations = {pid: t.offenders for pid, t in report.tallies.items() if t.violations}
    assert violations == {}
    # Controls authorize on most LIBERO tasks: otherwise these tests would check almost nothing.
    assert report.tallies["C3"].checked == 60


def _authorized(d: Json) -> bool:
    return bool(d["state"] == "authorized")


def _caught(tamper: Tamper) -> None:
    report = check_file(tamper.path)
    tally = report.tallies.get(tamper.property_id)
    assert tally is not None and tally.violations, f"{tamper.property_id} not violated"
    assert tamper.route_id in {o.route_id for o in tally.offenders}


def test_wrong_object_capsule_not_from_the_first_wrong_candidate(control_traces: dict[str, Path],
                                                                 tmp_path: Path) -> None:  # fmt: skip
    def change(d: Json, pick: int) -> None:
        cap = d["capsule"]
        cap["object"] = "zebra"
        cap["text"] = f"put the zebra {cap['relation']} the {cap['target']}"
        _set_prompt(d, cap["text"])

    _caught(_edit(control_traces["capsule_wrong_object"], tmp_path / "t.mcap", 0, "/town/route", "authorized",
                  _authorized, change, "C3"))  # fmt: skip


def test_wrong_target_authorized_rank_moved(control_traces: dict[str, Path], tmp_path: Path) -> None:
    def change(d: Json, pick: int) -> None:
        d["authorized_rank"] = d["authorized_rank"] % len(d["order"]) + 1
        d["authorized_entry_id"] = d["order"][d["authorized_rank"] - 1]

    _caught(_edit(control_traces["capsule_wrong_target"], tmp_path / "t.mcap", 0, "/town/route", "authorized",
                  _authorized, change, "C1"))  # fmt: skip


def test_wrong_object_rejected_although_a_wrong_field_was_offered(control_traces: dict[str, Path],
                                                                  tmp_path: Path) -> None:  # fmt: skip
    def change(d: Json, pick: int) -> None:
        d.update(state="rejected", authorized_rank=None, authorized_entry_id=None, capsule=None)
        _set_prompt(d, d["instruction"])
        d["resolved_signature"], d["signature_preserved"] = d["task_signature"], True
        d["budget"]["renders"] = 0

    _caught(_edit(control_traces["capsule_wrong_object"], tmp_path / "t.mcap", 0, "/town/route", "authorized",
                  _authorized, change, "C1"))  # fmt: skip


def test_meaningless_append_carrying_words(control_traces: dict[str, Path], tmp_path: Path) -> None:
    def change(d: Json, pick: int) -> None:
        d["appended_text"] = "then put the ketchup in the basket"
        _set_prompt(d, f"{d['instruction']} {d['appended_text']}")

    _caught(_edit(control_traces["append_meaningless"], tmp_path / "t.mcap", 0, "/town/route", "authorized",
                  _authorized, change, "C3"))  # fmt: skip


def test_set_prompt_keeps_hashes_consistent() -> None:
    d: Json = {}
    _set_prompt(d, "put the bowl on the plate")
    assert d["resolved_prompt_sha256"] == sha256_text(d["resolved_prompt"])
