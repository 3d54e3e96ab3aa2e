"""Helpers shared by the benchmark scripts (run as `python bench/<script>.py`).

This module imports nothing of the project: `verify_throughput.py` and `db_load.py` measure the
peak memory of subprocesses, whose `ru_maxrss` starts at their parent's RSS.
"""

from __future__ import annotations

import hashlib
import os
import platform
import resource
from collections.abc import Iterable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
# The project's distribution name (`schema.constants.DISTRIBUTION`, not imported: see the docstring).
DISTRIBUTION = "town-vla"


def sources_digest(folders: Iterable[str]) -> str:
    """SHA-256 over the project sources (.py, .json, .jsonl) of `folders`, so caches notice code changes."""
    digest = hashlib.sha256()
    for folder in folders:
        for file in sorted((ROOT / folder).rglob("*")):
            if file.is_file() and file.suffix in (".py", ".json", ".jsonl") and "__pycache__" not in file.parts:
                digest.update(file.relative_to(ROOT).as_posix().encode("utf-8") + b"\0" + file.read_bytes())
    return digest.hexdigest()


def _version(name: str) -> str | None:
    try:
        return version(name)
    except PackageNotFoundError:
        return None


def _memory_total_kib() -> int | None:
    try:
        with open("/proc/meminfo", encoding="ascii") as handle:
            return int(handle.readline().split()[1])
    except (OSError, ValueError, IndexError):
        return None


def machine_facts(libraries: Iterable[str] = ()) -> dict[str, Any]:
    """What the figures depend on: cores, memory, platform, interpreter, versions, load average now.

    `versions` maps the project's distribution and each of `libraries` (distribution names) to its
    installed version, None for one that is not installed.
    """
    return {
        "cpu_count": os.cpu_count(),
        "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "memory_total_kib": _memory_total_kib(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "python": platform.python_version(),
        "versions": {name: _version(name) for name in (DISTRIBUTION, *libraries)},
        "loadavg_at_start": list(os.getloadavg()),
    }


def cpu_seconds() -> float:
    """User and system CPU seconds of this process and its waited-for children so far."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime
