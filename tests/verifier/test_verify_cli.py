"""`town verify` / `town-verify`: paths and folders, reports, parallel jobs, usage errors, --recompute."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from schema.io import read_trace
from tests.verifier.conftest import Traces
from tests.verifier.tamper import MUTATIONS, Tamper
from town_cli import main as town_cli
from town_core.encoders import CachedEncoder
from verifier import cli as verify_cli

ROOT = Path(__file__).resolve().parents[2]
Main = Callable[[list[str]], int]
# Both entry points: `town verify ...` and `town-verify ...`.
MAINS: dict[str, Main] = {
    "town verify": lambda argv: town_cli.main(["verify", *argv]),
    "town-verify": verify_cli.main,
}
BOTH = pytest.mark.parametrize("main", list(MAINS.values()), ids=list(MAINS))


def run_json(main: Main, argv: list[str], tmp_path: Path, expect: int) -> dict[str, Any]:
    """Run with `--json`, check the exit code, return the report."""
    report = tmp_path / f"report-{len(list(tmp_path.glob('report-*')))}.json"
    assert main([*argv, "--json", str(report)]) == expect
    loaded: dict[str, Any] = json.loads(report.read_text(encoding="utf-8"))
    return loaded


@pytest.fixture
def tampered(traces: Traces, tmp_path: Path) -> Tamper:
    """The strict trace with one rejected route's prompt changed and rehashed (only I1 fires)."""
    return MUTATIONS["rejected_prompt_byte_rehashed"](traces.strict, tmp_path / "tampered.mcap", 2)


@pytest.fixture
def tree(traces: Traces, tmp_path: Path) -> Path:
    """A folder of traces at several depths, with a file that is not a trace."""
    root = tmp_path / "tree"
    (root / "b" / "c").mkdir(parents=True)
    shutil.copy(traces.strict, root / "strict.mcap")
    shutil.copy(traces.paper, root / "b" / "paper.mcap")
    shutil.copy(traces.episode, root / "b" / "c" / "episodes.mcap")
    (root / "b" / "notes.txt").write_text("not a trace\n", encoding="utf-8")
    return root


@BOTH
def test_a_folder_is_searched_recursively(main: Main, tree: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    report = run_json(main, [str(tree)], tmp_path, 0)
    paths = [Path(f["path"]) for f in report["files"]]
    assert sorted(paths) == sorted(tree.rglob("*.mcap")) and len(paths) == 3
    assert sum(f["routes"] for f in report["files"]) == 60 + 60 + 4
    assert sum(f["episodes"] for f in report["files"]) == 4
    assert "3 file(s), 124 routes, 4 episodes" in capsys.readouterr().out


@BOTH
def test_several_paths_files_and_folders(main: Main, tree: Path, traces: Traces, tampered: Tamper,
                                         tmp_path: Path) -> None:  # fmt: skip
    report = run_json(main, [str(traces.task_prior), str(tree / "b"), str(tampered.path)], tmp_path, 1)
    assert [Path(f["path"]).name for f in report["files"]] == ["task_prior.mcap", "episodes.mcap", "paper.mcap",
                                                               "tampered.mcap"]  # fmt: skip
    assert [f["exit_code"] for f in report["files"]] == [0, 0, 0, 1]
    assert report["exit_code"] == 1


def test_json_report_per_file_and_property(traces: Traces, tampered: Tamper, tmp_path: Path) -> None:
    report = run_json(verify_cli.main, [str(traces.paper), str(tampered.path)], tmp_path, 1)
    paper, bad = report["files"]
    assert paper["path"] == str(traces.paper) and paper["profile"] == "paper" and paper["method"] == "town"
    assert (paper["routes"], paper["steps"], paper["episodes"], paper["error"]) == (60, 0, 0, None)
    for pid in ("H1", "I1", "I3", "C1", "C2", "C3", "W1"):
        entry = paper["properties"][pid]
        assert set(entry) == {"checked", "violations", "warnings", "offenders"}
        assert entry["checked"] == 60 and entry["violations"] == 0
    w1 = paper["properties"]["W1"]
    assert w1["warnings"] > 0 and all(o["warning"] and o["route_id"] and o["reason"] for o in w1["offenders"])
    i1 = bad["properties"]["I1"]
    assert bad["exit_code"] == 1 and i1["violations"] == 1
    (offender,) = i1["offenders"]
    assert offender["route_id"] == tampered.route_id and not offender["warning"]
    assert "resolved_prompt differs from P(instruction)" in offender["reason"]
    assert {pid for pid, e in bad["properties"].items() if e["violations"]} == {"I1"}


def test_json_to_stdout(traces: Traces, capsys: pytest.CaptureFixture[str]) -> None:
    assert verify_cli.main([str(traces.task_prior), "--json", "-"]) == 0
    out = capsys.readouterr().out
    report = json.loads(out[out.index("\n{") :])
    assert report["files"][0]["routes"] == 10


@BOTH
def test_junit_has_a_failure_for_the_violated_property(main: Main, traces: Traces, tampered: Tamper,
                                                       tmp_path: Path) -> None:  # fmt: skip
    junit = tmp_path / "junit.xml"
    assert main([str(traces.strict), str(tampered.path), "--junit", str(junit)]) == 1
    suites = ET.parse(junit).getroot()
    assert suites.tag == "testsuites"
    by_name = {s.get("name"): s for s in suites.iter("testsuite")}
    assert set(by_name) == {str(traces.strict), str(tampered.path)}
    honest, bad = by_name[str(traces.strict)], by_name[str(tampered.path)]
    assert honest.get("failures") == "0" and not list(honest.iter("failure"))
    failed = {
        case.get("name"): case.find("failure") for case in bad.iter("testcase") if case.find("failure") is not None
    }
    # Checked beside the file it was edited from (the same routes, other bytes), it is an S1 finding too.
    assert set(failed) == {"S1", "I1"} and bad.get("failures") == "2"
    assert "with other bytes: an edited copy" in (failed["S1"].text or "")  # type: ignore[union-attr]
    failure = failed["I1"]
    assert failure is not None and tampered.route_id is not None and tampered.route_id in (failure.text or "")
    assert int(bad.get("tests", "0")) >= 7


def test_junit_marks_an_unreadable_file_as_an_error(traces: Traces, tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(traces.task_prior.read_bytes()[: traces.task_prior.stat().st_size // 2])
    junit = tmp_path / "junit.xml"
    assert verify_cli.main([str(cut), "--junit", str(junit)]) == 2
    (suite,) = ET.parse(junit).getroot().iter("testsuite")
    assert suite.get("errors") == "1" and suite.find("testcase/error") is not None


def test_two_jobs_give_the_same_report_as_one(tree: Path, traces: Traces, tampered: Tamper, tmp_path: Path) -> None:
    argv = [str(tree), str(tampered.path), str(traces.task_prior)]
    one = run_json(verify_cli.main, [*argv, "--jobs", "1"], tmp_path, 1)
    two = run_json(verify_cli.main, [*argv, "--jobs", "2"], tmp_path, 1)
    assert two == one


@pytest.mark.parametrize(
    "argv",
    [
        pytest.param(lambda t: [str(t / "no-such.mcap")], id="missing path"),
        pytest.param(lambda t: [str(t / "empty-folder")], id="empty folder"),
        pytest.param(lambda t: [str(t / "empty-folder"), "--jobs", "0"], id="jobs 0"),
        pytest.param(lambda t: [str(t / "ok.mcap"), "--jobs", "0"], id="jobs 0 on a trace"),
        pytest.param(lambda t: [str(t / "ok.mcap"), "--memory", str(t / "ok.mcap")], id="memory without recompute"),
        pytest.param(lambda t: [str(t / "ok.mcap"), "--manifest", "five-suite"], id="manifest without recompute"),
    ],
)  # fmt: skip
@BOTH
def test_usage_errors_exit_3(main: Main, argv: Callable[[Path], list[str]], traces: Traces, tmp_path: Path,
                             capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    (tmp_path / "empty-folder").mkdir()
    shutil.copy(traces.task_prior, tmp_path / "ok.mcap")
    assert main(argv(tmp_path)) == 3
    out, err = capsys.readouterr()
    assert len(err.strip().splitlines()) == 1 and "usage error" in err
    assert out == ""


@BOTH
def test_no_path_is_a_usage_error(main: Main, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main([])
    assert exit_info.value.code == 3
    assert "paths" in capsys.readouterr().err


@pytest.fixture
def shared_encoder(monkeypatch: pytest.MonkeyPatch, warm_encoder: CachedEncoder) -> CachedEncoder:
    """--recompute rebuilds the MiniLM encoder; hand it the session's (same weights, same hash) to save a load.

    Patched in town_core.interface too: the recomputer passes an empty (falsy) CachedEncoder, which
    TownInterface ignores and replaces with its own build_encoder(...).
    """
    import town_core.encoders as encoders
    import town_core.interface as interface

    real = encoders.build_encoder

    def build(spec: str = encoders.MINILM_SPEC, checkpoint: str | Path | None = None) -> encoders.TextEncoder:
        if spec in (encoders.MINILM_SPEC, encoders.MINILM_ID) and checkpoint is None:
            return warm_encoder
        return real(spec, checkpoint)

    monkeypatch.setattr(encoders, "build_encoder", build)
    monkeypatch.setattr(interface, "build_encoder", build)
    return warm_encoder


def test_recompute_reproduces_an_honest_trace(traces: Traces, tmp_path: Path) -> None:
    """End to end, with the encoder rebuilt from its bundled weights as a reviewer's machine would."""
    report = run_json(lambda a: town_cli.main(["verify", *a]), [str(traces.task_prior), "--recompute"], tmp_path, 0)
    (entry,) = report["files"]
    assert entry["properties"]["R1"]["checked"] == entry["routes"] == 10
    assert entry["properties"]["R1"]["violations"] == 0


@pytest.mark.slow
@BOTH
def test_recompute_row_in_the_table(main: Main, traces: Traces, shared_encoder: CachedEncoder,
                                    capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    assert main([str(traces.strict), "--recompute"]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines() if line.startswith("R1 ")]
    assert rows == [["R1", "60", "0", "0"]]


def test_recompute_refuses_another_memory(traces: Traces, tmp_path: Path, shared_encoder: CachedEncoder,
                                          capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    memory = json.loads((ROOT / "town_core/data/default_memory.json").read_text(encoding="utf-8"))
    memory["entries"][0]["description"] += " (edited)"
    other = tmp_path / "other_memory.json"
    other.write_text(json.dumps(memory), encoding="utf-8")
    from town_core.memory import load_memory

    theirs, ours = load_memory(str(other)).sha256, read_trace(traces.strict).header.memory
    assert ours is not None and theirs != ours.sha256
    assert verify_cli.main([str(traces.strict), "--recompute", "--memory", str(other)]) == 3
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1
    assert theirs[:12] in err and ours.sha256[:12] in err and str(other) in err


@pytest.mark.parametrize(
    ("kind", "source", "also"),
    [("rejected_prompt_byte_rehashed", "strict", "I1"), ("admission_flip", "task_prior", "I3"),
     ("relabel", "task_prior", "I3"), ("score", "paper", "C2")],
)  # fmt: skip
def test_recompute_reports_a_consistently_tampered_route(traces: Traces, tmp_path: Path, kind: str, source: str,
                                                         also: str | None,
                                                         shared_encoder: CachedEncoder) -> None:  # fmt: skip
    """R1 names the one tampered route, including tampering the route properties alone do not see."""
    tamper = MUTATIONS[kind](traces.by_name(source), tmp_path / "tampered.mcap", 1)
    report = run_json(verify_cli.main, [str(tamper.path), "--recompute"], tmp_path, 1)
    (entry,) = report["files"]
    r1 = entry["properties"]["R1"]
    assert r1["checked"] == entry["routes"]
    assert {o["route_id"] for o in r1["offenders"]} == {tamper.route_id}
    violated = {pid for pid, e in entry["properties"].items() if e["violations"]}
    assert violated == {"R1"} | ({also} if also else set())


def test_the_verifier_imports_no_interface_without_recompute(traces: Traces) -> None:
    heavy = ("town_core", "torch", "faiss", "open_clip")
    code = (
        "import sys, verifier.cli, verifier.scan, verifier.results, verifier.properties, verifier.spec\n"
        f"code = verifier.cli.main([{str(traces.episode)!r}, {str(traces.strict)!r}])\n"
        f"print(code, sorted({{m.split('.')[0] for m in sys.modules}} & set({heavy!r})))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip().splitlines()[-1] == "0 []"
