"""The committed golden traces are what `scripts/make_golden_traces.py` writes today, byte for byte."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import GOLDEN_DIR, ROOT


@pytest.mark.slow
def test_the_golden_traces_regenerate_byte_for_byte(tmp_path: Path) -> None:
    # A fresh process, as a maintainer runs the script: the real MiniLM encoder (torch), no test fixtures.
    subprocess.run([sys.executable, str(ROOT / "scripts/make_golden_traces.py"), "--out", str(tmp_path)],
                   check=True, capture_output=True, cwd=ROOT)  # fmt: skip
    committed = {p.name: p.read_bytes() for p in sorted(GOLDEN_DIR.glob("*.mcap"))}
    regenerated = {p.name: p.read_bytes() for p in sorted(tmp_path.glob("*.mcap"))}
    assert sorted(regenerated) == sorted(committed)
    changed = [name for name in committed if regenerated[name] != committed[name]]
    assert not changed, (
        f"{changed} differ from what scripts/make_golden_traces.py writes now: if the change to the trace "
        "format or the interface is intended, regenerate them and commit the result"
    )
