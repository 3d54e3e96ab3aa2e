"""`town report` on traces with executed episodes: its tables against counts computed by hand."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from schema.hashing import sha256_text
from schema.io import TraceWriter
from schema.records import Episode, PolicyInfo, Step
from town_core.interface import TownInterface
from verifier import stats
from verifier.audit_report import write_report

POLICY = PolicyInfo(policy_id="test-policy", parameter_sha256="ab" * 32)
# (suite, axis) cells, four initial states each; outcomes of base and town on each state.
CELLS = {("spatial", "camera"): ([1, 0, 0, 1], [1, 1, 0, 1]), ("object", "language"): ([0, 0, 1, 0], [1, 1, 1, 0])}


def _episodes(town: TownInterface, path: Path, outcomes: int) -> Path:
    header = town.header.model_copy(update={"policy": POLICY})
    with TraceWriter(path, header) as writer:
        for (suite, axis), results in CELLS.items():
            for i, success in enumerate(results[outcomes]):
                route = writer.write(town.resolve("put the black bowl on the plate", input_id=f"{suite}-{i}").route)
                episode_id = f"{suite}-{axis}-{i}"
                for t in range(2):
                    writer.write(Step(episode_id=episode_id, route_id=route.route_id, t=t,
                                      prompt_sha256=route.resolved_prompt_sha256, action=(0.0, 1.0),
                                      state_sha256=sha256_text(f"{episode_id}-{t}"), generator=POLICY.policy_id,
                                      generator_sha256=POLICY.parameter_sha256))  # fmt: skip
                writer.write(Episode(episode_id=episode_id, route_id=route.route_id, backend="test", suite=suite,
                                     axis=axis, cell=f"{suite}/{axis}", seed=i, steps=2, success=bool(success),
                                     initial_state_sha256=sha256_text(f"{suite}/{axis}/{i}")))  # fmt: skip
    return path


@pytest.fixture(scope="module")
def out_dir(make_town, tmp_path_factory: pytest.TempPathFactory) -> Path:  # type: ignore[no-untyped-def]
    folder = tmp_path_factory.mktemp("report")
    _episodes(make_town(method="base", run_id="base-run"), folder / "base.mcap", 0)
    _episodes(make_town(method="town", run_id="town-run"), folder / "town.mcap", 1)
    written = write_report([str(folder / "base.mcap"), str(folder / "town.mcap")], folder / "out")
    names = {p.name for p in written}
    assert {"report.md", "report.html", "route_states.png", "sr_by_axis.png", "sr_by_suite.png",
            "paired_differences.png"} <= names  # fmt: skip
    assert all((folder / "out" / n).stat().st_size > 1000 for n in names if n.endswith(".png"))
    return folder / "out"


@pytest.fixture(scope="module")
def report(out_dir: Path) -> str:
    return (out_dir / "report.md").read_text(encoding="utf-8")


def _row(markdown: str, first: str) -> list[str]:
    line = next(line for line in markdown.splitlines() if line.startswith(f"| {first} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_success_by_axis_matches_hand_counts(report: str) -> None:
    section = report[report.index("Success by perturbation axis"):]
    base, town = _row(section, "base/strict"), _row(section, "town/strict")
    # Columns: method, camera, language (paper's order), weighted mean.
    assert base[1:] == ["50.0 (2/4)", "25.0 (1/4)", "37.5 (3/8)"]
    assert town[1:] == ["75.0 (3/4)", "75.0 (3/4)", "75.0 (6/8)"]


def test_success_by_suite_uses_the_paper_order(report: str) -> None:
    section = report[report.index("Success by suite"):]
    header = next(line for line in section.splitlines() if line.startswith("| method"))
    assert header.split("|")[2].strip() == "spatial" and header.split("|")[3].strip() == "object"


def test_paired_comparison_statistics(report: str) -> None:
    row = _row(report[report.index("Paired comparisons"):], "base/strict")
    a_only, b_only = 0, 3  # by hand from CELLS: town wins 3 states base loses, never the reverse
    assert row[2] == "8" and row[8] == f"{a_only}/{b_only}"
    assert row[9] == f"{stats.mcnemar_exact(a_only, b_only).p_value:.3g}"
    assert row[10] == f"{stats.fisher_exact(6, 8, 3, 8).p_value:.3g}"
    assert row[5] == "+37.50"  # (6 - 3) / 8
    low, high = (float(x) for x in re.findall(r"[-+]\d+\.\d+", row[6]))
    assert low <= 37.5 <= high


def test_html_has_the_same_tables_and_figures(out_dir: Path, report: str) -> None:
    page = (out_dir / "report.html").read_text(encoding="utf-8")
    separators = [line for line in report.splitlines() if line.startswith("|---")]
    assert page.count("<table>") == len(separators) >= 5
    assert "<td>75.0 (6/8)</td>" in page
    assert all(f'src="{name}"' in page for name in ("route_states.png", "sr_by_axis.png", "paired_differences.png"))
