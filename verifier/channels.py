"""S1 on the channels a trace declares, whether or not they carry messages.

`verifier.scan` checks a channel's schema with its first message; a channel without messages (an
unused `/town/step` declared with another record's schema, a channel whose schema smuggles other
routes) would never be looked at. After the scan, `channel_problems` goes through every channel the
container read: a known topic, the `json` / `jsonschema` encodings, the schema its topic ships, and
no channel metadata (the writer writes none); and every declared schema must be some channel's.
"""

from __future__ import annotations

from schema.constants import FOXGLOVE_SCHEMAS, KIND_BY_TOPIC, MESSAGE_ENCODING, SCHEMA_ENCODING
from schema.container import Container
from schema.embedded import embedded_schema_problem
from schema.foxglove import foxglove_schema_problem


def channel_problems(container: Container, checked: set[tuple[str, str, bytes]], version: str | None) -> list[str]:
    """One line per problem of the declared channels and schemas; `checked` holds the (topic, schema name,
    schema bytes) already compared with a message (and is extended with those compared here)."""
    problems = []
    for channel in container.channels.values():
        where = f"channel {channel.id} ({channel.topic})"
        schema = container.schemas.get(channel.schema_id)
        if channel.metadata:
            keys = ", ".join(k for k, _ in channel.metadata)[:80]
            problems.append(f"{where}: carries metadata ({keys}); the writer writes none")
        kind = KIND_BY_TOPIC.get(channel.topic)
        if kind is None and channel.topic not in FOXGLOVE_SCHEMAS:
            problems.append(f"{where}: unknown topic, declared without a record of the catalogue")
            continue
        if channel.message_encoding != MESSAGE_ENCODING or schema is None or schema.encoding != SCHEMA_ENCODING:
            problems.append(f"{where}: message encoding {channel.message_encoding!r} or schema encoding is not "
                            f"{MESSAGE_ENCODING!r} / {SCHEMA_ENCODING!r}")  # fmt: skip
            continue
        embedded = (channel.topic, schema.name, schema.data)
        if embedded in checked:
            continue  # a channel with messages: checked (and reported) with its first message
        checked.add(embedded)
        problem = (foxglove_schema_problem(channel.topic, schema.name, schema.data) if kind is None
                   else embedded_schema_problem(kind, schema.name, schema.data, version))  # fmt: skip
        if problem is not None:
            problems.append(f"{where}: {problem}")
    used = {c.schema_id for c in container.channels.values()}
    for schema_id in sorted(set(container.schemas) - used):
        problems.append(f"schema {schema_id} ({container.schemas[schema_id].name}) is declared but no channel uses it")
    return problems
