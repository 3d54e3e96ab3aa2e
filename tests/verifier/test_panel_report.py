"""`town report` over a panel of policies: every count within one policy, checked against hand counts.

Both policies run the same initial states, which is exactly where counting across policies would
go wrong: the audit views pair any two methods on one initial state, so base of one policy would
pair with town of the other. The panel tables must not.
"""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

import duckdb
import pytest

from schema.io import TraceWriter
from schema.records import PolicyInfo
from tests.verifier.conftest import write_one_step_episode
from town_core.interface import TownInterface
from verifier import db, stats
from verifier.audit_report import write_report

POLICIES = {"p-one": PolicyInfo(policy_id="p-one", parameter_sha256="aa" * 32),
            "p-two": PolicyInfo(policy_id="p-two", parameter_sha256="bb" * 32)}  # fmt: skip
# (policy, method) -> outcomes on the states of each (suite, axis) cell, four states each, shared by every arm.
CELLS = (("spatial", "camera"), ("object", "language"))
OUTCOMES = {
    ("p-one", "base"): ([1, 0, 0, 1], [0, 0, 1, 0]),
    ("p-one", "town"): ([1, 1, 0, 1], [1, 1, 1, 0]),
    ("p-two", "base"): ([1, 1, 1, 1], [1, 1, 1, 0]),
    ("p-two", "town"): ([1, 0, 1, 1], [0, 0, 1, 0]),
}


def _trace(town: TownInterface, path: Path, policy: str, method: str) -> Path:
    info = POLICIES[policy]
    header = town.header.model_copy(update={"policy": info})
    with TraceWriter(path, header) as writer:
        for (suite, axis), results in zip(CELLS, OUTCOMES[(policy, method)], strict=True):
            for i, success in enumerate(results):
                write_one_step_episode(writer, town, info, f"{suite}-{i}", f"{suite}/{axis}/{i}", bool(success),
                                       f"{suite}/{axis}/{i}", suite=suite, axis=axis, cell=f"{suite}/{axis}", seed=i)
    return path


@pytest.fixture(scope="module")
def panel(make_town, tmp_path_factory: pytest.TempPathFactory) -> Path:  # type: ignore[no-untyped-def]
    folder = tmp_path_factory.mktemp("panel")
    for policy, method in OUTCOMES:
        town = make_town(method=method, run_id=f"{policy}-{method}")
        _trace(town, folder / f"eval-{policy}-{method}-s0.mcap", policy, method)
    return folder


@pytest.fixture(scope="module")
def report(panel: Path) -> tuple[str, set[str]]:
    folder = panel
    written = write_report([str(folder)], folder / "out")
    return (folder / "out" / "report.md").read_text(encoding="utf-8"), {p.name for p in written}


def _row(markdown: str, *first: str) -> list[str]:
    prefix = "| " + " | ".join(first) + " |"
    line = next(line for line in markdown.splitlines() if line.startswith(prefix))
    return [c.strip() for c in line.strip("|").split("|")]


def _count(values: list[int]) -> int:
    return sum(values)


def test_the_panel_table_counts_each_policy_apart(report: tuple[str, set[str]]) -> None:
    text = report[0][report[0].index("Success by policy, method and axis"):]
    for (policy, method), (camera, language) in OUTCOMES.items():
        row = _row(text, policy, f"{method}/strict")
        k, n = _count(camera) + _count(language), 8
        ci = stats.wilson(k, n)
        # Columns: policy, method, camera, language (the paper's order), weighted mean [Wilson].
        assert row[2] == f"{100 * _count(camera) / 4:.1f} ({_count(camera)}/4)"
        assert row[3] == f"{100 * _count(language) / 4:.1f} ({_count(language)}/4)"
        assert row[4] == f"{100 * k / n:.1f} ({k}/{n}) [{100 * ci.low:.1f}, {100 * ci.high:.1f}]"


@pytest.mark.parametrize("policy", list(POLICIES))
def test_each_method_is_paired_with_base_of_its_own_policy(report: tuple[str, set[str]], policy: str) -> None:
    text = report[0][report[0].index("Each method against Base, within each policy"):]
    row = _row(text, policy, "base/strict", "town/strict")
    base = [x for cell in OUTCOMES[(policy, "base")] for x in cell]
    town = [x for cell in OUTCOMES[(policy, "town")] for x in cell]
    only_base = sum(b and not t for b, t in zip(base, town, strict=True))
    only_town = sum(t and not b for b, t in zip(base, town, strict=True))
    assert row[3] == "8"  # 8 states, not the 32 pairs across both policies' episodes
    assert row[8] == f"{only_base}/{only_town}"
    assert row[9] == f"{stats.mcnemar_exact(only_base, only_town).p_value:.3g}"
    assert row[6] == f"{100 * (sum(town) - sum(base)) / 8:+.2f}"
    low, high = (float(x) for x in re.findall(r"[-+]\d+\.\d+", row[7]))
    assert low <= 100 * (sum(town) - sum(base)) / 8 <= high


def test_each_policy_has_its_own_sections_and_plots(report: tuple[str, set[str]]) -> None:
    text, names = report
    for policy in POLICIES:
        assert f"## Policy {policy}" in text
        assert {f"sr_by_axis-{policy}.png", f"sr_by_suite-{policy}.png", f"paired_differences-{policy}.png"} <= names
        section = text[text.index(f"## Policy {policy}"):]
        base = _row(section[section.index("Success by perturbation axis"):], "base/strict")
        k = sum(_count(c) for c in OUTCOMES[(policy, "base")])
        assert base[-1] == f"{100 * k / 8:.1f} ({k}/8)"
    assert "panel_differences.png" in names and "sr_by_axis.png" not in names


def test_the_audit_views_count_and_pair_within_each_policy(panel: Path, tmp_path: Path) -> None:
    """`sr_by_cell` has a row per policy and arm; `paired_outcomes` pairs only one policy's arms."""
    out = tmp_path / "audit.duckdb"
    db.build(sorted(panel.glob("*.mcap")), out, progress=False)
    with duckdb.connect(str(out), read_only=True) as con:
        cells = con.execute("SELECT policy_id, method, axis, successes, judged FROM sr_by_cell").fetchall()
        pairs = con.execute("SELECT policy_id, method_a, method_b, success_a, success_b"
                            " FROM paired_outcomes").fetchall()
    expected_cells = {(policy, method, axis, _count(results), 4)
                      for (policy, method), outcomes in OUTCOMES.items()
                      for (_, axis), results in zip(CELLS, outcomes, strict=True)}  # fmt: skip
    assert set(cells) == expected_cells and len(cells) == len(expected_cells)
    expected_pairs: Counter[tuple[str, str, str, bool, bool]] = Counter()
    for policy in POLICIES:
        for base, town in zip(OUTCOMES[(policy, "base")], OUTCOMES[(policy, "town")], strict=True):
            for a, b in zip(base, town, strict=True):
                expected_pairs[(policy, "base", "town", bool(a), bool(b))] += 1
    # 2 policies x 8 shared states: 16 pairs; pairing across policies would give 32.
    assert Counter(pairs) == expected_pairs and len(pairs) == 16
