"""Which JSON Schemas a trace may embed: the ones this version writes, or one an older version wrote.

A channel's schema is what Foxglove and every generic MCAP tool validate and display by; a
permissive `{}` (or a schema with a field dropped) would let a file mean one thing to them and
another to the verifier. `schema/known_schemas.json` lists the digest of every schema an earlier
release embedded, per schema version and record kind; the current version's digests are computed
from `schema.records`.
"""

from __future__ import annotations

import functools
import json
from importlib import resources

from schema.constants import SCHEMA_MAJOR, SCHEMA_VERSION
from schema.export import record_json_schema, schema_name
from schema.hashing import sha256_json
from schema.records import MODEL_BY_KIND


@functools.cache
def known_schema_digests() -> dict[str, dict[str, frozenset[str]]]:
    """Schema version -> record kind -> the digests (`sha256_json`) of its accepted JSON Schemas."""
    text = resources.files("schema").joinpath("known_schemas.json").read_text(encoding="utf-8")
    table = {version: {kind: frozenset(digests) for kind, digests in kinds.items()}
             for version, kinds in json.loads(text)["versions"].items()}  # fmt: skip
    current = table.setdefault(SCHEMA_VERSION, {})
    for kind in MODEL_BY_KIND:
        current[kind] = current.get(kind, frozenset()) | {sha256_json(record_json_schema(kind))}
    return table


def embedded_schema_problem(kind: str, name: str, data: bytes, version: str | None) -> str | None:
    """What is wrong with the schema a channel of record `kind` embeds (None: it is a shipped one).

    `version` is the trace's schema version (None before the run header has been read: the
    schema must then be one some version shipped).
    """
    if name != schema_name(kind):
        return f"channel schema is named {name!r}, expected {schema_name(kind)!r}"
    try:
        digest = sha256_json(json.loads(data))
    except (ValueError, RecursionError):
        return f"the embedded schema {name} is not JSON"
    table = known_schema_digests()
    if version in table:
        if digest in table[version].get(kind, frozenset()):
            return None
        return f"the embedded JSON Schema {name} is not the one schema version {version} ships (edited or replaced)"
    if version is not None and version.split(".")[0] != str(SCHEMA_MAJOR):
        return None  # another major: the version check refuses the file, whatever its schemas
    if version is not None:
        return f"schema version {version} is not one this verifier knows the schemas of; upgrade town-vla"
    if any(digest in kinds.get(kind, frozenset()) for kinds in table.values()):
        return None
    return f"the embedded JSON Schema {name} is not one any version of town shipped"
