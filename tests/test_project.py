"""Project-level promises: the README's commands, the import direction, the embedded data."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    return re.findall(r"```bash\n(.+?)\n```", text)


def test_readme_first_screen_gives_exactly_two_setup_commands() -> None:
    first_screen = "\n".join((ROOT / "README.md").read_text(encoding="utf-8").splitlines()[:24])
    commands = re.findall(r"```bash\n(.+?)\n```", first_screen)
    assert len(commands) == 2
    assert all(c.startswith("python3.11 -m venv .venv && .venv/bin/pip install -e ") for c in commands)
    assert commands[0].endswith(".venv/bin/town demo")


def test_ci_runs_the_readme_test_command() -> None:
    ci_lines = [line for line in (ROOT / ".ci/run").read_text().splitlines() if line and not line.startswith("#")]
    assert _readme_commands()[1] in ci_lines


def test_schema_imports_nothing_of_the_interface() -> None:
    code = "import schema, schema.io, schema.export, sys; print([m for m in sys.modules if m.split('.')[0] in " \
        "{'town_core', 'torch', 'faiss', 'open_clip', 'verifier', 'replay'}])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"


def test_importing_town_core_stays_light() -> None:
    code = "import town_core, sys; print(sorted(m for m in ('torch', 'faiss', 'open_clip') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"


def test_packages_name_their_api() -> None:
    import replay
    import verifier

    assert verifier.__doc__ and replay.__doc__ and "replay_file" in replay.__doc__


def test_replaying_needs_no_text_encoder() -> None:
    code = "import replay.replayer, replay.policy.reference, sys; print(sorted(m for m in ('torch', 'faiss') " \
        "if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"


def test_embedded_data_says_where_it_comes_from() -> None:
    memory = json.loads((ROOT / "town_core/data/default_memory.json").read_text(encoding="utf-8"))
    assert "LIBERO" in memory["license"] and "MIT" in memory["license"]
    tasks = (ROOT / "town_core/data/libero_tasks.jsonl").read_text(encoding="utf-8").splitlines()
    assert len(tasks) == 130
    # Only LIBERO originals are embedded: LIBERO-Plus rewrites carry no licence.
    assert all(set(json.loads(t)) == {"suite", "task", "instruction", "goal"} for t in tasks)


@pytest.mark.skipif("TOWN_LIBERO_DIR" not in os.environ, reason="set TOWN_LIBERO_DIR to the LIBERO task folder")
def test_default_memory_rebuilds_byte_for_byte(tmp_path: Path) -> None:
    before = {p: (ROOT / "town_core/data" / p).read_bytes() for p in ("default_memory.json", "libero_tasks.jsonl")}
    subprocess.run(
        [sys.executable, str(ROOT / "scripts/build_default_memory.py"), os.environ["TOWN_LIBERO_DIR"]],
        check=True, capture_output=True,
    )  # fmt: skip
    after = {p: (ROOT / "town_core/data" / p).read_bytes() for p in before}
    assert after == before
