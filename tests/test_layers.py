"""The package layers, enforced: import-linter's contracts (pyproject.toml) and no import cycles.

`lint-imports` runs the contracts (layers: town_cli > town_fuzz > replay | verifier > town_core >
schema; the verifier touches town_core only in R1; the gate loads no simulator, database, fuzzer
or plotting library). A planted `import verifier` inside town_core must break them. Cycles are
found on the same import graph (function-level imports included), as strongly connected
components of more than one module.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("schema", "town_core", "verifier", "replay", "town_fuzz", "town_cli")
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _lint(root: Path) -> subprocess.CompletedProcess[str]:
    # PYTHONPATH first: the copy's packages shadow the editable install's.
    # COLUMNS: one line per contract in the summary (it wraps at the terminal's width).
    env = {"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin", "COLUMNS": "300"}
    return subprocess.run([str(LINT_IMPORTS), "--no-cache"], cwd=root, env=env, capture_output=True, text=True,
                          timeout=300)  # fmt: skip


def _copy_tree(dest: Path) -> Path:
    for package in PACKAGES:
        shutil.copytree(ROOT / package, dest / package, ignore=shutil.ignore_patterns("__pycache__", "data", "json"))
    shutil.copy(ROOT / "pyproject.toml", dest / "pyproject.toml")
    return dest


def test_the_import_contracts_hold() -> None:
    run = _lint(ROOT)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert "broken" not in run.stdout.split("Contracts:")[-1].replace("0 broken", "")


@pytest.mark.parametrize(
    ("module", "planted", "contract"),
    [
        ("town_core/score.py", "import verifier.spec", "Layers"),
        ("town_core/render.py", "def _late() -> None:\n    import replay.runner", "Layers"),
        ("verifier/stats.py", "import town_core.parser", "The verifier imports town_core only inside R1"),
        ("town_core/text.py", "import duckdb", "The gate and the trace format load no"),
        ("schema/hashing.py", "import town_core", "Layers"),
    ],
    ids=["town_core-imports-verifier", "lazy-replay-import-in-town_core", "verifier-imports-town_core",
         "gate-imports-duckdb", "schema-imports-town_core"],  # fmt: skip
)
def test_a_planted_import_breaks_a_contract(tmp_path: Path, module: str, planted: str, contract: str) -> None:
    root = _copy_tree(tmp_path)
    target = root / module
    target.write_text(target.read_text(encoding="utf-8") + f"\n\n{planted}\n", encoding="utf-8")
    run = _lint(root)
    assert run.returncode == 1, run.stdout[-3000:] + run.stderr[-2000:]
    broken = [line for line in run.stdout.splitlines() if " BROKEN" in line]
    assert any(line.startswith(contract) for line in broken), run.stdout[-3000:]


def _cycles(graph: grimp.ImportGraph) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iteratively)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for start in sorted(graph.modules):
        if start in index:
            continue
        work = [(start, iter(sorted(graph.find_modules_directly_imported_by(start))))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in graph.modules:
                    continue
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.find_modules_directly_imported_by(child)))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def _internal_graph() -> grimp.ImportGraph:
    graph = grimp.build_graph(*PACKAGES, cache_dir=None)
    # A package's __init__ re-exporting its modules is not a dependency of those modules on it.
    for package in PACKAGES:
        for module in graph.find_children(package) | {package}:
            for imported in graph.find_modules_directly_imported_by(module):
                if module == package and imported.startswith(package + "."):
                    graph.remove_import(importer=module, imported=imported)
    return graph


def test_there_are_no_import_cycles() -> None:
    assert _cycles(_internal_graph()) == []


def test_the_cycle_finder_sees_a_cycle() -> None:
    graph = grimp.ImportGraph()
    for name in ("p.a", "p.b", "p.c"):
        graph.add_module(name)
    graph.add_import(importer="p.a", imported="p.b")
    graph.add_import(importer="p.b", imported="p.c")
    graph.add_import(importer="p.c", imported="p.a")
    assert _cycles(graph) == [["p.a", "p.b", "p.c"]]


HEAVY = ("mujoco", "duckdb", "hypothesis", "matplotlib", "lerobot")


@pytest.mark.parametrize("argv", [["route", "--help"], ["--help"], ["verify", "--help"]], ids=" ".join)
def test_parsing_a_command_imports_no_heavy_library(argv: list[str]) -> None:
    code = ("import sys\nfrom town_cli.main import main\ntry:\n    main(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
            f"print(sorted(m for m in {HEAVY + ('torch',)!r} if m in sys.modules))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip().splitlines()[-1] == "[]"


@pytest.mark.slow
def test_town_route_loads_no_simulator_database_fuzzer_or_plots(tmp_path: Path) -> None:
    source = tmp_path / "in.txt"
    source.write_text("put the black bowl on the plate\n", encoding="utf-8")
    code = ("import sys\nfrom town_cli.main import main\ncode = main(sys.argv[1:])\n"
            f"print(code, sorted(m for m in {HEAVY!r} if m in sys.modules))")  # fmt: skip
    argv = ["route", str(source), "--out", str(tmp_path / "out.mcap")]
    out = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, check=True, cwd=ROOT,
                         timeout=300)  # fmt: skip
    assert out.stdout.strip().splitlines()[-1] == "0 []"
