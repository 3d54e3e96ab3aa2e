"""Optional Foxglove channels: well-known Foxglove message types, so that Foxglove shows an episode.

A trace may carry, beside the town records, messages on four optional topics (`FOXGLOVE_SCHEMAS`)
whose MCAP schema names are Foxglove's well-known types: Foxglove picks its image, 3D and log
panels by that name. The models below follow the fields of Foxglove's JSON schemas for those
types (timestamps as `{sec, nsec}`, bytes as base64); the embedded JSON Schemas are generated
from these models, never copied. These messages are not town records: they carry no `seq`, are
not counted in the `TraceEnd`, are not loaded into the audit database, and no property but S1
looks at them. S1 checks them structurally: their channel's schema is the one this version
generates (by digest, as for the records), and each message validates against its model.
"""

from __future__ import annotations

import base64
import binascii
import functools
import json
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from schema.constants import FOXGLOVE_SCHEMAS
from schema.hashing import sha256_json
from schema.records import Route

__all__ = [
    "CompressedImage",
    "FoxgloveMessage",
    "FrameTransform",
    "FrameTransforms",
    "Log",
    "MODEL_BY_TOPIC",
    "Pose",
    "PosesInFrame",
    "Quaternion",
    "Time",
    "Vector3",
    "foxglove_json_schema",
    "foxglove_message_problem",
    "foxglove_schema_problem",
    "route_log",
    "time_of_ns",
]

# The image formats a camera frame may carry, and the bytes each starts with (WebP: "RIFF", a size, "WEBP").
IMAGE_MAGIC = {"png": b"\x89PNG\r\n\x1a\n", "jpeg": b"\xff\xd8\xff", "webp": b"RIFF"}
# foxglove.Log levels.
LOG_INFO, LOG_WARNING = 2, 3
_CONFIG = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True, allow_inf_nan=False)
_NSEC_PER_SEC = 1_000_000_000


class Time(BaseModel):
    """A point in time: whole seconds and nanoseconds (Foxglove's `time`)."""

    model_config = _CONFIG
    sec: int = Field(ge=0)
    """Whole seconds."""
    nsec: int = Field(ge=0, le=_NSEC_PER_SEC - 1)
    """Nanoseconds past `sec`."""


class Vector3(BaseModel):
    """A vector in 3D space (metres for a translation or position)."""

    model_config = _CONFIG
    x: float
    y: float
    z: float


class Quaternion(BaseModel):
    """A rotation as a quaternion (x, y, z, w)."""

    model_config = _CONFIG
    x: float
    y: float
    z: float
    w: float


class CompressedImage(BaseModel):
    """A compressed image (`foxglove.CompressedImage`): a camera frame, PNG or JPEG."""

    model_config = ConfigDict(**_CONFIG, title="foxglove.CompressedImage")
    timestamp: Time
    """When the frame was captured (the episode's clock)."""
    frame_id: str
    """Frame of reference of the camera."""
    data: str = Field(json_schema_extra={"contentEncoding": "base64"})
    """The compressed image, base64-encoded."""
    format: str
    """Image format: `png`, `jpeg` or `webp`."""

    @field_validator("data")
    @classmethod
    def _base64(cls, value: str) -> str:
        try:
            base64.b64decode(value, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise ValueError(f"not base64: {exc}") from exc
        return value

    @model_validator(mode="after")
    def _an_image(self) -> CompressedImage:
        # A validator, not an enum: the embedded JSON Schema (and so every older trace's digest) stays as it was.
        magic = IMAGE_MAGIC.get(self.format)
        if magic is None:
            raise ValueError(f"format {self.format!r} is not an image format ({', '.join(IMAGE_MAGIC)})")
        head = base64.b64decode(self.data[:24])
        if not (head.startswith(magic) and (self.format != "webp" or head[8:12] == b"WEBP")):
            raise ValueError(f"data does not start with the {self.format} signature: not a {self.format} image")
        return self


class FrameTransform(BaseModel):
    """The pose of one frame relative to another (Foxglove's `FrameTransform`)."""

    model_config = _CONFIG
    timestamp: Time
    """When the transform holds."""
    parent_frame_id: str
    """The frame the transform is relative to."""
    child_frame_id: str
    """The frame it places."""
    translation: Vector3
    """The child's origin in the parent frame."""
    rotation: Quaternion
    """The child's orientation in the parent frame."""


class FrameTransforms(BaseModel):
    """Frame transforms (`foxglove.FrameTransforms`): the end-effector's pose, for the 3D panel."""

    model_config = ConfigDict(**_CONFIG, title="foxglove.FrameTransforms")
    transforms: tuple[FrameTransform, ...]
    """The transforms."""


class Pose(BaseModel):
    """A position and orientation (Foxglove's `Pose`)."""

    model_config = _CONFIG
    position: Vector3
    orientation: Quaternion


class PosesInFrame(BaseModel):
    """Poses in one frame (`foxglove.PosesInFrame`): the end-effector's path so far."""

    model_config = ConfigDict(**_CONFIG, title="foxglove.PosesInFrame")
    timestamp: Time
    """When the poses hold."""
    frame_id: str
    """The frame the poses are in."""
    poses: tuple[Pose, ...]
    """The poses, oldest first."""


class Log(BaseModel):
    """A log message (`foxglove.Log`): one route decision, for the log panel."""

    model_config = ConfigDict(**_CONFIG, title="foxglove.Log")
    timestamp: Time
    """When the message was logged (the episode's clock)."""
    level: Annotated[int, Field(ge=0, le=5)]
    """0 unknown, 1 debug, 2 info, 3 warning, 4 error, 5 fatal."""
    message: str
    """The message."""
    name: str
    """The process or node that logged it."""
    file: str
    """The file that logged it."""
    line: int = Field(ge=0)
    """The line in `file`."""


FoxgloveMessage = CompressedImage | FrameTransforms | PosesInFrame | Log
_MODELS: tuple[type[FoxgloveMessage], ...] = (CompressedImage, FrameTransforms, PosesInFrame, Log)
_MODEL_BY_NAME: dict[str, type[FoxgloveMessage]] = {str(m.model_config.get("title")): m for m in _MODELS}
# Topic -> the model of its messages.
MODEL_BY_TOPIC: dict[str, type[FoxgloveMessage]] = {
    topic: _MODEL_BY_NAME[name] for topic, name in FOXGLOVE_SCHEMAS.items()
}


def time_of_ns(ns: int) -> Time:
    """A `Time` from nanoseconds."""
    return Time(sec=ns // _NSEC_PER_SEC, nsec=ns % _NSEC_PER_SEC)


def foxglove_json_schema(topic: str) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) a trace embeds for the Foxglove channel `topic`."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$comment": f"town optional Foxglove channel {topic}; generated from schema.foxglove",
        **MODEL_BY_TOPIC[topic].model_json_schema(),
    }


@functools.cache
def _digest(topic: str) -> str:
    return sha256_json(foxglove_json_schema(topic))


def foxglove_schema_problem(topic: str, name: str, data: bytes) -> str | None:
    """What is wrong with the schema the Foxglove channel `topic` embeds (None: the generated one)."""
    expected = FOXGLOVE_SCHEMAS[topic]
    if name != expected:
        return f"channel schema is named {name!r}, expected {expected!r}"
    try:
        digest = sha256_json(json.loads(data))
    except (ValueError, RecursionError):
        return f"the embedded schema {name} is not JSON"
    if digest != _digest(topic):
        return f"the embedded JSON Schema {name} is not the one town generates (edited or replaced)"
    return None


def foxglove_message_problem(topic: str, data: bytes) -> str | None:
    """What is wrong with one message on the Foxglove channel `topic` (None: it validates)."""
    try:
        MODEL_BY_TOPIC[topic].model_validate_json(data, strict=True)
    except ValidationError as exc:
        errors = exc.errors(include_url=False)
        first = errors[0]
        loc = ".".join(str(part) for part in first["loc"])
        more = f" (and {len(errors) - 1} more errors)" if len(errors) > 1 else ""
        where = f"field '{loc}': " if loc else ""
        return f"{FOXGLOVE_SCHEMAS[topic]}: {where}{first['msg']}{more}"
    return None


def route_log(route: Route, log_time_ns: int, *, name: str = "town") -> Log:
    """The `foxglove.Log` of one route decision: its state, capsule or resolved instruction, checks and reasons.

    Info for an authorized or bypassed route, warning for a rejected one (the gate kept the Base prompt).
    """
    parts = [f"route {route.route_id}: {route.state}"]
    if route.capsule is not None:
        parts.append(f"capsule {route.capsule.text!r} (fields from {route.capsule.fields_from})")
    parts.append(f"u* {route.resolved_instruction!r}")
    for check in route.checks:
        verdict = "eligible" if check.eligible else "rejected: " + ", ".join(check.reasons)
        parts.append(f"rank {check.rank} {check.entry_id} {verdict}")
    level = LOG_WARNING if route.state == "rejected" else LOG_INFO
    return Log(timestamp=time_of_ns(log_time_ns), level=level, message="; ".join(parts), name=name, file="", line=0)
