"""Bad input across the commands (the sweep of docs/cli.md): one line naming the file and field, a
documented exit code, nothing that existed damaged, nothing left behind by a failed run.

Each test is a defect the sweep found, run through the real `town` entry point (`town_cli.main.main`)
on real files: a route trace written by `town route`, the committed LeRobot v3.0 fixture, a v2.1
dataset written by lerobot 0.3.2 itself, a loopback openpi server. No network.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from schema.cli_support import EXIT_DATA, EXIT_USAGE
from schema.hashing import sha256_bytes
from town_cli.main import main

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

REPO = Path(__file__).resolve().parents[2]
V3_FIXTURE = REPO / "tests" / "data" / "lerobot" / "v3_piper"
POLICY = ["--policy", "pi05-test", "--policy-sha256", "0" * 64]
# More digits than Python converts to an int (sys.get_int_max_str_digits(), 4300): json.loads raises
# ValueError, which is not a JSONDecodeError.
HUGE_INT = "9" * 5000


def town(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """Exit code and stderr of `town ARGV` (argparse's own errors exit through SystemExit)."""
    try:
        code = main(argv)
    except SystemExit as exited:
        code = int(exited.code or 0)
    return code, capsys.readouterr().err


def one_line(err: str, prog: str) -> str:
    """The error, asserting it is exactly one line, from `prog`, with no traceback."""
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"{prog}: "), err
    return lines[0]


def argparse_error(err: str, prog: str) -> str:
    """argparse's usage error: usage lines, then one `prog: error: ...` line; no traceback."""
    assert "Traceback" not in err
    line = err.strip().splitlines()[-1]
    assert line.startswith(f"{prog}: error: "), err
    return line


def digest(folder: Path) -> dict[str, str]:
    """SHA-256 of every file under `folder`, by relative path."""
    return {str(p.relative_to(folder)): sha256_bytes(p.read_bytes()) for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def route_trace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A complete route trace written by `town route`."""
    folder = tmp_path_factory.mktemp("routes")
    (folder / "in.txt").write_text("put the black bowl on the plate\n", encoding="utf-8")
    out = folder / "run.mcap"
    assert main(["route", str(folder / "in.txt"), "--out", str(out)]) == 0
    return out


# ---------------------------------------------------------------------------------------------
# JSON with a number of more than 4300 digits: a ValueError that is not a JSONDecodeError
# ---------------------------------------------------------------------------------------------


def test_route_input_with_a_huge_number_is_bad_data(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = tmp_path / "in.jsonl"
    source.write_text(f'{{"instruction": "put the bowl on the plate"}}\n{{"instruction": "x", "id": {HUGE_INT}}}\n')
    out = tmp_path / "o.mcap"
    code, err = town(["route", str(source), "--out", str(out)], capsys)
    assert code == EXIT_DATA
    assert one_line(err, "town route").startswith(f"town route: error: {source}:2: field '<json>': ")
    assert "4300 digits" in err
    assert not out.exists()


def test_memory_with_a_huge_number_is_bad_data(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source, memory = tmp_path / "in.txt", tmp_path / "memory.json"
    source.write_text("put the bowl on the plate\n")
    memory.write_text(f'{{"format": "town-memory", "version": {HUGE_INT}, "entries": []}}')
    out = tmp_path / "o.mcap"
    code, err = town(["route", str(source), "--out", str(out), "--memory", str(memory)], capsys)
    assert code == EXIT_DATA
    assert one_line(err, "town route").startswith(f"town route: error: {memory}: field '<json>': ")
    assert not out.exists()


def test_lerobot_info_json_with_a_huge_number_is_bad_data(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    dataset = tmp_path / "dataset"
    shutil.copytree(V3_FIXTURE, dataset)
    info = dataset / "meta" / "info.json"
    text = info.read_text(encoding="utf-8")
    assert '"fps": 30' in text
    info.write_text(text.replace('"fps": 30', f'"fps": {HUGE_INT}'), encoding="utf-8")
    out = tmp_path / "o.mcap"
    code, err = town(["import", "lerobot", str(dataset), "--out", str(out), *POLICY], capsys)
    assert code == EXIT_DATA
    assert one_line(err, "town import").startswith(f"town import: error: {info}: field '<json>': ")
    assert not out.exists()


def test_lerobot_v21_jsonl_with_a_huge_number_is_bad_data(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from replay.lerobot import synthetic
    from replay.lerobot.format import V21_EPISODES_PATH

    dataset = tmp_path / "dataset"
    synthetic.write_v21(dataset, synthetic.episodes(1, 12, seed=5))  # lerobot 0.3.2's own writer
    capsys.readouterr()  # the writer's progress bars
    episodes = dataset / V21_EPISODES_PATH
    entry = json.loads(episodes.read_text(encoding="utf-8").splitlines()[0])
    episodes.write_text(json.dumps(entry)[:-1] + f', "huge": {HUGE_INT}}}\n', encoding="utf-8")
    out = tmp_path / "o.mcap"
    code, err = town(["import", "lerobot", str(dataset), "--out", str(out), *POLICY], capsys)
    assert code == EXIT_DATA
    assert one_line(err, "town import").startswith(f"town import: error: {episodes}:1: field '<json>': ")
    assert not out.exists()


# ---------------------------------------------------------------------------------------------
# Option values
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["route", "serve"])
def test_absurd_thread_counts_are_usage_errors(command: str, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    # --threads 100000 used to reach the tokenizer, whose thread pool then aborted the process (SIGSEGV, a Rust panic).
    source = tmp_path / "in.txt"
    source.write_text("put the bowl on the plate\n")
    argv = {"route": ["route", str(source), "--out", str(tmp_path / "o.mcap")],
            "serve": ["serve", "--upstream", "ws://127.0.0.1:9", "--out", str(tmp_path / "srv")]}[command]  # fmt: skip
    code, err = town([*argv, "--threads", "100000"], capsys)
    assert code == EXIT_USAGE
    assert "argument --threads: expected an integer >= 1 and at most 256, got 100000" in argparse_error(
        err, f"town {command}"
    )
    assert not (tmp_path / "o.mcap").exists() and not (tmp_path / "srv").exists()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--address", "garbage"], "--address needs --engine ray"),
        (["--workers", "0"], "--workers needs --engine ray"),
        (["--engine", "ray", "--address", "garbage"], "--address 'garbage': expected auto, HOST:PORT or ray://HOST:PORT"),
        (["--engine", "ray", "--address", "127.0.0.1:99999"], "expected auto, HOST:PORT or ray://HOST:PORT"),
        (["--engine", "ray", "--workers", "-1"], "--workers must be between 1 and 4096, got -1"),
    ],
)
def test_eval_ray_options_are_checked_before_the_run(options: list[str], message: str, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    # Before: --address/--workers were silently ignored without --engine ray, and with it Ray's own
    # ValueError ("Invalid address format", "Resource quantities must be nonnegative") came out as a traceback.
    out = tmp_path / "eval"
    argv = ["eval", "--out", str(out), "--suites", "spatial", "--axes", "none", "--methods", "base", *options]
    code, err = town(argv, capsys)
    assert code == EXIT_USAGE
    assert message in one_line(err, "town eval")
    assert not out.exists()


def test_eval_bad_memory_is_one_line_before_the_plan(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    memory = tmp_path / "memory.json"
    memory.write_text('{"format": ')
    out = tmp_path / "eval"
    argv = ["eval", "--out", str(out), "--suites", "spatial", "--axes", "none", "--methods", "base",
            "--memory", str(memory)]  # fmt: skip
    code, err = town(argv, capsys)
    assert code == EXIT_DATA
    assert one_line(err, "town eval").startswith(f"town eval: error: {memory}: field '<json>': not valid JSON")
    assert not out.exists()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--jobs", "0"], "--jobs must be between 1 and 64, got 0"),
        (["--jobs", "-1"], "--jobs must be between 1 and 64, got -1"),
        (["--policies", ","], "--policies names no policy"),
        (["--policies", "nope"], "unknown policy 'nope'"),
        (["--episodes-per-cell", "0"], "--episodes-per-cell must be between 1 and 10000, got 0"),
    ],
)
def test_demo_options_are_checked_before_stage_one(options: list[str], message: str, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    # Before: --jobs 0 and --policies , ran the whole demo on defaults, --jobs -1 too; the others failed only
    # after the routing audit had written its four traces.
    out = tmp_path / "demo"
    code, err = town(["demo", "--out-dir", str(out), *options], capsys)
    assert code == EXIT_USAGE
    assert message in one_line(err, "town demo")
    assert not out.exists()


@pytest.mark.parametrize("url", ["http://127.0.0.1:99999/v1/traces", "http://127.0.0.1:0/v1/traces", "http://:4318/v1"])
def test_otel_endpoint_with_an_impossible_port_is_a_usage_error(
    url: str, route_trace: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Before: exit 4 ("the endpoint cannot be reached") with requests' InvalidURL, for a URL no endpoint can have.
    code, err = town(["export", "otel", str(route_trace), "--endpoint", url], capsys)
    assert code == EXIT_USAGE
    assert "--endpoint: expected http://HOST[:PORT]/PATH with a port from 1 to 65535" in one_line(err, "town export")


# ---------------------------------------------------------------------------------------------
# town serve
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("url", ["ws://127.0.0.1:99999", "ws://127.0.0.1:0", "ws://:8000"])
def test_serve_upstream_with_an_impossible_port_is_a_usage_error(
    url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Before: ws://127.0.0.1:99999 reached websockets, whose ValueError("Port out of range") was a traceback.
    code, err = town(["serve", "--upstream", url, "--out", str(tmp_path / "srv")], capsys)
    assert code == EXIT_USAGE
    assert f"--upstream '{url}': expected ws://HOST:PORT" in one_line(err, "town serve")
    assert not (tmp_path / "srv").exists()


# ---------------------------------------------------------------------------------------------
# town import lerobot: an output inside the dataset, --capsule
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["meta/info.json", "new.mcap"])
def test_import_never_writes_inside_the_dataset(name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Before: `--out DATASET/meta/info.json --force` replaced the dataset's info.json with the trace (exit 0).
    dataset = tmp_path / "dataset"
    shutil.copytree(V3_FIXTURE, dataset)
    before = digest(dataset)
    out = dataset / name
    code, err = town(["import", "lerobot", str(dataset), "--out", str(out), "--force", *POLICY], capsys)
    assert code == EXIT_USAGE
    assert f"lies inside the dataset folder {dataset}" in one_line(err, "town import")
    assert digest(dataset) == before


def test_import_honours_capsule(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Before: --capsule was accepted and ignored (the re-resolving configuration never received it).
    out = tmp_path / "o.mcap"
    code, err = town(["import", "lerobot", str(V3_FIXTURE), "--out", str(out), "--capsule", "nope", *POLICY], capsys)
    assert code == EXIT_USAGE
    assert "unknown capsule form 'nope'" in one_line(err, "town import")
    assert not out.exists()


def test_import_records_the_capsule_form(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from schema.reader import iter_trace
    from schema.records import RunHeader

    out = tmp_path / "o.mcap"
    code, _ = town(["import", "lerobot", str(V3_FIXTURE), "--out", str(out), "--capsule", "canonical", *POLICY], capsys)
    assert code == 0
    header = next(r for r in iter_trace(out) if isinstance(r, RunHeader))
    assert header.capsule_form == "canonical"


# ---------------------------------------------------------------------------------------------
# town trace recover
# ---------------------------------------------------------------------------------------------


def test_recover_a_folder_says_it_is_a_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, err = town(["trace", "recover", str(tmp_path)], capsys)
    assert code == EXIT_USAGE
    assert one_line(err, "town trace") == f"town trace: usage error: {tmp_path}: is a folder, expected a trace file"


# ---------------------------------------------------------------------------------------------
# Every command: an error stays one line whatever the file name holds
# ---------------------------------------------------------------------------------------------


def test_a_newline_in_a_file_name_keeps_the_error_on_one_line(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    source = tmp_path / "two\nlines\x1b[31m.jsonl"
    source.write_text('{"instruction": ""}\n', encoding="utf-8")
    code, err = town(["route", str(source), "--out", str(tmp_path / "o.mcap")], capsys)
    assert code == EXIT_DATA
    line = one_line(err, "town route")
    assert line.endswith("two\\nlines\\x1b[31m.jsonl:1: field 'instruction': is empty")
    assert not (tmp_path / "o.mcap").exists()


# ---------------------------------------------------------------------------------------------
# The sweep's three defects in files it could not edit, fixed after it
# ---------------------------------------------------------------------------------------------


def test_an_admission_manifest_with_a_huge_number_is_bad_data(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    source, manifest = tmp_path / "in.txt", tmp_path / "manifest.json"
    source.write_text("put the bowl on the plate\n")
    manifest.write_text(f'{{"format": "town-task-prior", "version": {HUGE_INT}}}')
    out = tmp_path / "o.mcap"
    code, err = town(["route", str(source), "--out", str(out), "--admission", "task_prior", "--manifest",
                      str(manifest)], capsys)  # fmt: skip
    assert code == EXIT_DATA
    assert str(manifest) in one_line(err, "town route") and "field '<json>'" in err
    assert not out.exists()


@pytest.mark.parametrize("query", ["", ";", "-- nothing"])
def test_sql_without_a_statement_is_a_usage_error(query: str, route_trace: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    code, err = town(["sql", str(route_trace), query], capsys)
    assert code == EXIT_USAGE
    assert "no SQL statement to run" in one_line(err, "town sql")


def test_eval_on_a_ray_address_nothing_answers_at_is_refused(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    pytest.importorskip("ray")
    import socket

    with socket.socket() as sock:  # a loopback port nothing listens on: bound, never listening
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
        code, err = town(["eval", "--out", str(tmp_path / "ev"), "--engine", "ray", "--address",
                          f"127.0.0.1:{port}", "--episodes-per-cell", "1", "--suites", "spatial"], capsys)  # fmt: skip
    assert code == EXIT_USAGE
    assert "nothing answers there" in one_line(err, "town eval")
    assert not (tmp_path / "ev").exists() or not any((tmp_path / "ev").iterdir())


def test_db_export_of_a_missing_database_is_a_usage_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, err = town(["db", "export", str(tmp_path / "nope.duckdb"), "--parquet", str(tmp_path / "pq")], capsys)
    assert code == EXIT_USAGE
    assert "no such file" in one_line(err, "town db")
    assert not (tmp_path / "pq").exists()


def test_sql_on_a_fifo_returns_without_opening_it(tmp_path: Path) -> None:
    """`town sql` looks for a DuckDB file among its inputs first: a FIFO must not be opened to ask."""
    import subprocess
    import sys

    os.mkfifo(tmp_path / "fifo.duckdb")
    code = "import sys; from town_cli.main import main; sys.exit(main(sys.argv[1:]))"
    done = subprocess.run([sys.executable, "-c", code, "sql", str(tmp_path / "fifo.duckdb"), "SELECT 1"],
                          capture_output=True, text=True, timeout=120, cwd=REPO)  # fmt: skip
    assert done.returncode == EXIT_USAGE, done.stderr
    assert "not a regular file" in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
