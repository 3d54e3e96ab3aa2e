"""Errors raised in worker processes reach the parent with their own class and fields.

`town verify --jobs 2` and `town db build --jobs 2` check or stage files in spawned workers; a
worker's `TownError` pickles, so the parent re-raises the very error (not a generic `DataError` or
`UsageError` rebuilt from its message), and the CLI maps it to the same exit code as with one job.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest

from schema.errors import DataError, MemoryFileError, TraceError, UsageError
from tests.verifier.conftest import Traces
from tests.verifier.tamper import truncate
from verifier import cli as verify_cli
from verifier import db
from verifier.recompute import RecomputeError

ROOT = Path(__file__).resolve().parents[2]


def _other_memory(tmp_path: Path) -> Path:
    """The default memory with one description edited: another SHA-256 than the traces record."""
    memory = json.loads((ROOT / "town_core/data/default_memory.json").read_text(encoding="utf-8"))
    memory["entries"][0]["description"] += " (edited)"
    path = tmp_path / "other_memory.json"
    path.write_text(json.dumps(memory), encoding="utf-8")
    return path


def _broken_memory(tmp_path: Path) -> Path:
    path = tmp_path / "broken_memory.json"
    path.write_text("{not json", encoding="utf-8")
    return path


@pytest.mark.slow
@pytest.mark.parametrize(
    ("memory", "error", "exit_code"),
    [(_other_memory, RecomputeError, 3), (_broken_memory, MemoryFileError, 2)],
    ids=["usage: recompute memory mismatch", "data: malformed memory file"],
)  # fmt: skip
def test_a_worker_error_keeps_its_class_under_two_jobs(traces: Traces, tmp_path: Path, memory: Callable[[Path], Path],
                                                       error: type[Exception], exit_code: int,
                                                       capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    path = str(memory(tmp_path))
    files = [traces.task_prior, traces.strict]
    with pytest.raises(error) as one:
        list(verify_cli.check_paths(files, 1, recompute=True, memory=path))
    with pytest.raises(error) as two:
        list(verify_cli.check_paths(files, 2, recompute=True, memory=path))
    assert type(two.value) is type(one.value) and str(two.value) == str(one.value)
    assert vars(two.value).keys() - {"__notes__"} == vars(one.value).keys() - {"__notes__"}
    if isinstance(one.value, MemoryFileError):
        assert isinstance(two.value, MemoryFileError)
        assert (two.value.path, two.value.field) == (one.value.path, one.value.field)
    capsys.readouterr()
    assert verify_cli.main([*map(str, files), "--jobs", "2", "--recompute", "--memory", path]) == exit_code
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(one.value) in err
    assert ("usage error" in err) == issubclass(error, UsageError) != issubclass(error, DataError)


def test_a_staging_worker_error_keeps_its_class(traces: Traces, tmp_path: Path) -> None:
    """The parallel build's LoadError comes from the worker's own TraceError, as the direct build's does."""
    cut = truncate(traces.paper, tmp_path / "cut.mcap").path
    causes: list[BaseException | None] = []
    for jobs in (1, 2):
        with pytest.raises(db.LoadError) as caught:
            db.build([traces.strict, cut], tmp_path / f"audit-{jobs}.duckdb", progress=False, jobs=jobs)
        assert [Path(f.path) for f in caught.value.committed] == [traces.strict]
        causes.append(caught.value.__cause__)
    direct, parallel = causes
    assert isinstance(direct, TraceError) and type(parallel) is type(direct) and str(parallel) == str(direct)
