"""The frozen memory M: entries with a description, a structured context, a raw plan and a hint.

Retrieval indexes the description; parsing and rendering read only the context; the raw plan
and the hint are provenance (the `raw_append` ablation is the one place a raw plan is used).
A memory is read-only once loaded and is identified by a content hash in every trace.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from schema.errors import MemoryFileError
from schema.hashing import sha256_json
from schema.jsonsafe import loads_bounded
from schema.records import ContextFields

MEMORY_FORMAT = "town-memory"
MEMORY_VERSION = 1
DEFAULT_MEMORY = "default_memory.json"


class MemoryEntry(BaseModel):
    """One memory entry h."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    id: str = Field(min_length=1)
    description: str = Field(min_length=1)
    context: ContextFields
    raw_plan: str
    hint: str
    # Provenance, for people: which benchmark task the entry was derived from.
    source: dict[str, str] = Field(default_factory=dict)

    @field_validator("description")
    @classmethod
    def _not_blank(cls, value: str) -> str:
        if not value.strip():
            raise ValueError("must not be blank")
        return value


class MemoryFile(BaseModel):
    """The on-disk memory format."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    format: str
    # strict: "1" or true are not version 1.
    version: int = Field(strict=True)
    license: str = ""
    description: str = ""
    entries: tuple[MemoryEntry, ...] = Field(min_length=1)


@dataclass(frozen=True)
class Memory:
    """A loaded, read-only memory."""

    # Entries in file order; FAISS ids are positions in this tuple.
    entries: tuple[MemoryEntry, ...]
    # SHA-256 of the canonical JSON of the entries (formatting of the file does not matter).
    sha256: str
    # Where it was loaded from, for humans.
    source: str
    _by_id: dict[str, MemoryEntry] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_by_id", {e.id: e for e in self.entries})

    def by_id(self, entry_id: str) -> MemoryEntry:
        """The entry with this id (KeyError if absent)."""
        return self._by_id[entry_id]


def memory_hash(entries: tuple[MemoryEntry, ...]) -> str:
    """Content hash of a memory: SHA-256 of the canonical JSON of its entries."""
    return sha256_json([e.model_dump(mode="json") for e in entries])


def _field_path(error_loc: tuple[int | str, ...]) -> str:
    return ".".join(str(part) for part in error_loc) or "<root>"


def parse_memory(text: str, source: str) -> Memory:
    """Parse memory JSON text; raise MemoryFileError naming the field on any problem."""
    try:
        raw = loads_bounded(text, where=source, error=lambda e: MemoryFileError(source, e.field, e.problem))
    except json.JSONDecodeError as err:
        raise MemoryFileError(source, "<json>", f"not valid JSON at line {err.lineno} column {err.colno}") from err
    except ValueError as err:  # a number of more than 4300 digits: Python refuses to convert it
        raise MemoryFileError(source, "<json>", f"unreadable JSON: {str(err).split(';')[0]}") from err
    try:
        parsed = MemoryFile.model_validate(raw)
    except ValidationError as err:
        first = err.errors()[0]
        raise MemoryFileError(source, _field_path(first["loc"]), first["msg"]) from err
    if parsed.format != MEMORY_FORMAT:
        raise MemoryFileError(source, "format", f"expected '{MEMORY_FORMAT}', found '{parsed.format}'")
    if parsed.version != MEMORY_VERSION:
        raise MemoryFileError(source, "version", f"expected {MEMORY_VERSION}, found {parsed.version}")
    seen: set[str] = set()
    for i, entry in enumerate(parsed.entries):
        if entry.id in seen:
            raise MemoryFileError(source, f"entries.{i}.id", f"duplicate id '{entry.id}'")
        seen.add(entry.id)
    return Memory(entries=parsed.entries, sha256=memory_hash(parsed.entries), source=source)


def load_memory(path: str | Path | None = None) -> Memory:
    """Load a memory file, or the embedded default memory when `path` is None."""
    if path is None:
        text = resources.files("town_core.data").joinpath(DEFAULT_MEMORY).read_text(encoding="utf-8")
        return parse_memory(text, f"<builtin>/{DEFAULT_MEMORY}")
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise MemoryFileError(str(path), "<file>", f"cannot read: {err.__class__.__name__}: {err}") from err
    return parse_memory(text, str(path))
