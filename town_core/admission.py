"""Admission g: whether the slow path (retrieval, scoring, checks) runs for an episode.

`always_on` sets g=1. `task_prior` looks the benchmark label z up in a frozen manifest
(an oracle control: it reads a label the policy never sees). Admission only decides whether
slow-path work runs; the cascade alone decides whether the prompt may change.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from pydantic import BaseModel, ConfigDict, ValidationError

from schema.errors import DataError, ManifestFileError, UnknownNameError
from schema.hashing import sha256_json
from schema.jsonsafe import loads_bounded
from schema.records import AdmissionInfo

GATES = ("always_on", "task_prior")
BUILTIN_MANIFESTS = {"five-suite": "manifest_five_suite.json"}


class LabelError(DataError):
    """A route's label is missing or not in the task_prior manifest."""


class Manifest(BaseModel):
    """A frozen routing manifest: labels that invoke the slow path, labels that bypass it."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    description: str = ""
    allow: tuple[str, ...]
    skip: tuple[str, ...]


def load_manifest(name_or_path: str) -> Manifest:
    """A built-in manifest by name ("five-suite") or a manifest JSON file by path."""
    if name_or_path in BUILTIN_MANIFESTS:
        file = resources.files("town_core.data").joinpath(BUILTIN_MANIFESTS[name_or_path])
        text, source = file.read_text(encoding="utf-8"), f"<builtin>/{BUILTIN_MANIFESTS[name_or_path]}"
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise UnknownNameError("manifest", name_or_path, sorted(BUILTIN_MANIFESTS))
        source = str(path)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as err:
            raise ManifestFileError(source, "<file>", f"cannot read: {err.__class__.__name__}: {err}") from err
    try:
        value = loads_bounded(text, where=source, error=lambda e: ManifestFileError(source, e.field, e.problem))
        manifest = Manifest.model_validate(value)
    except json.JSONDecodeError as err:
        raise ManifestFileError(source, "<json>", f"not valid JSON at line {err.lineno}") from err
    except ValidationError as err:
        first = err.errors()[0]
        raise ManifestFileError(source, ".".join(map(str, first["loc"])) or "<root>", first["msg"]) from err
    overlap = set(manifest.allow) & set(manifest.skip)
    if overlap:
        raise ManifestFileError(source, "allow", f"labels both allowed and skipped: {sorted(overlap)}")
    return manifest


@dataclass(frozen=True)
class Admission:
    """The admission gate of a run."""

    # "always_on" or "task_prior".
    gate: str
    # The task_prior manifest; None for always_on.
    manifest: Manifest | None = None

    def __post_init__(self) -> None:
        if self.gate not in GATES:
            raise UnknownNameError("admission gate", self.gate, list(GATES))
        if self.gate == "task_prior" and self.manifest is None:
            raise ValueError("task_prior admission needs a manifest")

    def admit(self, label: str | None) -> bool:
        """g for an episode with benchmark label `label`."""
        if self.manifest is None:
            return True
        if label is None:
            raise LabelError("task_prior admission needs a label on every input")
        if label in self.manifest.allow:
            return True
        if label in self.manifest.skip:
            return False
        known = ", ".join((*self.manifest.allow, *self.manifest.skip))
        raise LabelError(f"label '{label}' is not in manifest '{self.manifest.name}' (known: {known})")

    def info(self) -> AdmissionInfo:
        """The run header's record of this gate."""
        if self.manifest is None:
            return AdmissionInfo(gate="always_on")
        return AdmissionInfo(
            gate="task_prior",
            manifest_name=self.manifest.name,
            manifest_sha256=sha256_json(self.manifest.model_dump(mode="json")),
            allow=self.manifest.allow,
            skip=self.manifest.skip,
        )


def build_admission(gate: str, manifest: str | None = None) -> Admission:
    """An admission gate by name; task_prior defaults to the paper's five-suite manifest."""
    if gate == "task_prior":
        return Admission(gate, load_manifest(manifest or "five-suite"))
    return Admission(gate)
