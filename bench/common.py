"""Helpers shared by the benchmark scripts (run as `python bench/<script>.py`)."""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def sources_digest(folders: Iterable[str]) -> str:
    """SHA-256 over the project sources (.py, .json, .jsonl) of `folders`, so caches notice code changes."""
    digest = hashlib.sha256()
    for folder in folders:
        for file in sorted((ROOT / folder).rglob("*")):
            if file.is_file() and file.suffix in (".py", ".json", ".jsonl") and "__pycache__" not in file.parts:
                digest.update(file.relative_to(ROOT).as_posix().encode("utf-8") + b"\0" + file.read_bytes())
    return digest.hexdigest()
