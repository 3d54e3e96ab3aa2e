"""Which trace files a list of command-line paths names (shared by every command that reads traces)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from schema.constants import TRACE_GLOB
from schema.errors import UsageError
from schema.outputs import is_partial


def trace_files(paths: Sequence[str]) -> list[Path]:
    """Every trace named: files as given, folders searched recursively, in sorted order.

    A folder search skips temporary outputs (`*.partial`, see `schema.outputs`): a run still
    writing or killed while replacing an older output; name one explicitly to read it.
    """
    found: list[Path] = []
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            found += sorted(p for p in path.rglob(TRACE_GLOB) if p.is_file() and not is_partial(p.relative_to(path)))
        elif path.is_file():
            found.append(path)
        elif path.exists():
            raise UsageError(f"{raw}: not a regular file (a FIFO, socket or device); a trace is a file")
        else:
            raise UsageError(f"{raw}: no such file or folder")
    if not found:
        raise UsageError(f"no {TRACE_GLOB} files under {', '.join(paths)}")
    return found
