"""What a counterexample leaves on disk: its routes as a trace and a pytest file that reproduces it.

    DIR/counterexample.mcap         the shrunk routes (`town verify` flags them too)
    DIR/test_counterexample.py      rebuilds the configuration, asserts each failing property
    DIR/counterexample_memory.json  the fuzzed memory, when it is neither a file nor the embedded one

The reproducer imports `town_core` and `town_fuzz.oracle` (not hypothesis): run it with
`python -m pytest DIR/test_counterexample.py` from the project's root.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

from schema.outputs import PARTIAL_SUFFIX, OutputError, check_file_output, check_folder_output, publish
from schema.writer import TraceWriter
from town_core.interface import TownInterface
from town_core.memory import load_memory
from town_fuzz.oracle import Counterexample

DEFAULT_OUT = "fuzz-out"
TRACE_NAME = "counterexample.mcap"
REPRODUCER_NAME = "test_counterexample.py"
MEMORY_COPY_NAME = "counterexample_memory.json"

_REPRODUCER = """\
\"\"\"Counterexamples found by `town fuzz` ({properties}); each test fails while the bug exists.

    python -m pytest {name}

Run it where {imports} import (the project's root). Each case rebuilds the
fuzzed configuration and asserts one property on the shrunk input.{fallback}
\"\"\"

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import pytest

from schema.records import Coefficients
from town_core.config import TownConfig
from town_fuzz.oracle import property_reasons
from {module} import {cls} as Interface

CONFIG = TownConfig(
{config}
)
# (property, instruction, label): the shrunk inputs.
CASES = [
{cases}
]


@pytest.fixture(scope="module")
def interface() -> Interface:
    return Interface(CONFIG, run_id="counterexample")


@pytest.mark.parametrize(("property_id", "instruction", "label"), CASES)
def test_counterexample(interface: Interface, property_id: str, instruction: str, label: str | None) -> None:
    reasons = property_reasons(interface, property_id, instruction, label)
    assert not reasons, f"{{property_id}} fails on {{instruction!r}} (label {{label!r}}): " + "; ".join(reasons)
"""


def check_outputs(folder: str | Path, *, force: bool = False, inputs: Sequence[str | Path | None] = ()) -> Path:
    """Raise a usage error now (before a search) if `folder` cannot receive a counterexample: an odd
    path, an input, or (without `force`) one of the files it would write already there."""
    folder = check_folder_output(folder, force=True, inputs=inputs)
    if folder.is_dir():
        for name in (TRACE_NAME, REPRODUCER_NAME, MEMORY_COPY_NAME):
            check_file_output(folder / name, force=force)
    return folder


def write_counterexamples(
    folder: str | Path, interface: TownInterface, counterexamples: Sequence[Counterexample], *, force: bool = False
) -> tuple[Path, Path]:
    """Create `folder` (its parent must exist) and write the trace of the counterexamples' routes and
    their reproducer; both paths.

    The files are written in a temporary folder inside `folder`, then moved into place (the
    reproducer last): an existing one is replaced only with `force` (`schema.outputs`).
    """
    folder = check_outputs(folder, force=force)
    try:
        folder.mkdir(exist_ok=True)
    except OSError as err:
        raise OutputError(folder, f"cannot create: {err.strerror or err}") from err
    stage = Path(tempfile.mkdtemp(dir=folder, prefix=".counterexample.", suffix=PARTIAL_SUFFIX))
    try:
        # The shrunk routes were decided at arbitrary points of the search: they are numbered again,
        # 1, 2, ..., so that the trace's route ids are consecutive as every trace's are (S1).
        routes = [c.route for c in counterexamples if c.route is not None]
        header = interface.header.model_copy(update={"first_route": 1})
        with TraceWriter(stage / TRACE_NAME, header) as writer:
            for n, route in enumerate(routes, start=1):
                writer.write(route.model_copy(update={"route_id": f"{interface.route_prefix}-{n:06d}"}))
        write_reproducer(stage / REPRODUCER_NAME, interface, counterexamples, folder=folder)
        for name in (MEMORY_COPY_NAME, TRACE_NAME, REPRODUCER_NAME):
            if (stage / name).exists():
                publish(stage / name, folder / name, force=force)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return folder / TRACE_NAME, folder / REPRODUCER_NAME


def _importable(cls: type) -> tuple[str, str] | None:
    """(module, name) that re-imports `cls` in another process, or None (defined in __main__ or locally)."""
    if cls.__module__ == "__main__" or "." in cls.__qualname__ or "<" in cls.__qualname__:
        return None
    return cls.__module__, cls.__qualname__


def _memory_path(interface: TownInterface, folder: Path, final: Path) -> str | None:
    """The memory file the reproducer loads: the configured file, none (default), or a copy written
    to `folder` that will be read from `final` (where `folder`'s files are moved)."""
    if interface.config.memory is not None:
        return str(Path(interface.config.memory).resolve())
    if interface.memory.sha256 == load_memory().sha256:
        return None
    copy = folder / MEMORY_COPY_NAME
    entries = [e.model_dump(mode="json") for e in interface.memory.entries]
    text = json.dumps({"format": "town-memory", "version": 1, "entries": entries}, ensure_ascii=False, indent=1)
    copy.write_text(text + "\n", encoding="utf-8")
    return str((final / MEMORY_COPY_NAME).resolve())


def write_reproducer(path: Path, interface: TownInterface, counterexamples: Sequence[Counterexample], *,
                     folder: Path | None = None) -> None:  # fmt: skip
    """A pytest file that rebuilds `interface`'s configuration and asserts each failing property.

    A memory copy is written beside `path`; the reproducer reads it from `folder` (default: beside `path`)."""
    config = interface.config
    fields = {
        "method": config.method, "profile": config.profile, "renderer": config.renderer,
        "admission": config.admission, "manifest": config.manifest,
        "memory": _memory_path(interface, path.parent, folder or path.parent),
        "encoder": config.encoder, "encoder_checkpoint": config.encoder_checkpoint, "top_k": config.top_k,
        "max_checks": config.max_checks,
    }  # fmt: skip
    lines = [f"    {key}={value!r}," for key, value in fields.items()]
    lines.append(f"    coefficients=Coefficients.model_validate_json({config.coefficients.model_dump_json()!r}),")
    cases = [f"    ({pid!r}, {c.example.instruction!r}, {c.example.label!r}),"
             for c in counterexamples for pid in c.properties]  # fmt: skip
    where = _importable(type(interface))
    fallback = ""
    if where is None:
        fallback = (f"\n\nThe fuzzed build, {type(interface).__qualname__}, cannot be imported by name; this file "
                    "rebuilds TownInterface instead.")  # fmt: skip
        where = ("town_core.interface", "TownInterface")
    module, cls = where
    imports = ["`town_core`", "`town_fuzz`"]
    if module.partition(".")[0] not in ("town_core", "town_fuzz"):
        imports.append(f"`{module}`")
    path.write_text(
        _REPRODUCER.format(
            properties=", ".join(dict.fromkeys(p for c in counterexamples for p in c.properties)),
            name=path.name,
            imports=", ".join(imports[:-1]) + " and " + imports[-1],
            fallback=fallback,
            module=module,
            cls=cls,
            config="\n".join(lines),
            cases="\n".join(cases),
        ),
        encoding="utf-8",
    )
