"""`town_fuzz`'s modules: acyclic, hypothesis only where the search needs it, `town fuzz` without it.

hypothesis is the optional `fuzz` extra. Without it `town fuzz` is a one-line usage error, and a
reproducer (which imports `town_fuzz.oracle`) still runs: checked in a fresh process where a
meta-path finder makes hypothesis unimportable, as if it were not installed.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "town_fuzz"
# Modules a reproducer or `town fuzz`'s option parsing imports: they must load without hypothesis.
HYPOTHESIS_FREE = ("oracle", "reproducer", "poison")

# Runs `town fuzz --examples 1` with the named top-level module (and its submodules) unimportable.
BLOCKED_RUN = """
import importlib.abc
import sys

BLOCKED = sys.argv[1]


class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == BLOCKED or name.startswith(BLOCKED + "."):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None


sys.meta_path.insert(0, Blocker())
from town_cli.main import main

sys.exit(main(["fuzz", "--examples", "1"]))
"""


def _imports(path: Path) -> set[str]:
    """The `town_fuzz` modules and top-level packages `path` imports anywhere (functions, TYPE_CHECKING)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module is not None:
            found.add(node.module)
            if node.module == "town_fuzz":
                found |= {f"town_fuzz.{alias.name}" for alias in node.names}
    return found


def _graph() -> dict[str, set[str]]:
    """Module name (within town_fuzz) -> the town_fuzz modules it imports."""
    modules = {p.stem: _imports(p) for p in PACKAGE.glob("*.py") if p.stem != "__init__"}
    return {m: {i.removeprefix("town_fuzz.") for i in imported if i.startswith("town_fuzz.")}
            for m, imported in modules.items()}  # fmt: skip


def _closure(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = {start}, [start]
    while todo:
        for nxt in graph[todo.pop()] - seen:
            seen.add(nxt)
            todo.append(nxt)
    return seen


def test_the_modules_import_each_other_without_a_cycle() -> None:
    graph = _graph()
    assert {"oracle", "search", "reproducer", "cli", "strategies", "poison"} <= set(graph)
    try:
        order = list(TopologicalSorter(graph).static_order())
    except CycleError as err:
        pytest.fail(f"import cycle in town_fuzz: {err.args[1]}")
    assert order.index("oracle") < order.index("reproducer") < order.index("search") < order.index("cli")


@pytest.mark.parametrize("module", HYPOTHESIS_FREE)
def test_the_oracle_side_needs_no_hypothesis(module: str) -> None:
    graph = _graph()
    reached = _closure(graph, module)
    assert not reached & {"search", "strategies", "cli"}, reached
    for name in reached:
        direct = {i.partition(".")[0] for i in _imports(PACKAGE / f"{name}.py")}
        assert "hypothesis" not in direct, f"town_fuzz.{name} imports hypothesis"


def _blocked_run(blocked: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", BLOCKED_RUN, blocked], cwd=cwd, capture_output=True, text=True,
                          timeout=600)  # fmt: skip


def test_fuzz_without_hypothesis_is_a_one_line_usage_error(tmp_path: Path) -> None:
    run = _blocked_run("hypothesis", tmp_path)
    assert run.returncode == 3, run.stderr
    assert run.stdout == ""
    lines = run.stderr.splitlines()
    assert len(lines) == 1 and "Traceback" not in run.stderr, run.stderr
    assert lines[0].startswith("town fuzz: usage error: ") and "hypothesis" in lines[0]
    assert "pip install 'town-vla[fuzz]'" in lines[0]
    assert list(tmp_path.iterdir()) == []


def test_another_missing_module_is_not_mistaken_for_hypothesis(tmp_path: Path) -> None:
    """Only hypothesis is optional: a missing part of the project keeps its traceback."""
    run = _blocked_run("town_fuzz.strategies", tmp_path)
    assert run.returncode == 1
    assert "Traceback" in run.stderr and "ModuleNotFoundError: No module named 'town_fuzz.strategies'" in run.stderr
    assert "town-vla[fuzz]" not in run.stderr
