"""Format facts of the `town` trace, in one place."""

from __future__ import annotations

from typing import Final

# Bump the major number on any change a reader of the previous version would misread.
SCHEMA_VERSION = "1.5"
# Readers accept traces whose schema version has this major number.
SCHEMA_MAJOR = 1

MCAP_PROFILE = "town"
# The distribution on the package index (the commands stay `town` and `town-verify`).
DISTRIBUTION = "town-vla"
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"

TOPIC_RUN = "/town/run"
TOPIC_ROUTE = "/town/route"
TOPIC_STEP = "/town/step"
TOPIC_EPISODE = "/town/episode"
# Closing record with per-kind counts, so that a reader notices removed or added records.
TOPIC_END = "/town/end"

TRACE_GLOB = "*.mcap"

# Stable names of the record kinds, as they appear in each message's `kind` field.
KIND_RUN: Final = "run_header"
KIND_ROUTE: Final = "route"
KIND_STEP: Final = "step"
KIND_EPISODE: Final = "episode"
KIND_END: Final = "trace_end"

TOPIC_BY_KIND = {
    KIND_RUN: TOPIC_RUN,
    KIND_ROUTE: TOPIC_ROUTE,
    KIND_STEP: TOPIC_STEP,
    KIND_EPISODE: TOPIC_EPISODE,
    KIND_END: TOPIC_END,
}
KIND_BY_TOPIC = {topic: kind for kind, topic in TOPIC_BY_KIND.items()}

# Optional channels beside the records, with Foxglove's well-known schema names (`schema.foxglove`):
# not town records (no `seq`, not counted in the trace_end), so that Foxglove shows images, 3D and logs.
TOPIC_FOXGLOVE_CAMERA = "/foxglove/camera"
TOPIC_FOXGLOVE_TF = "/foxglove/tf"
TOPIC_FOXGLOVE_EE_PATH = "/foxglove/ee_path"
TOPIC_FOXGLOVE_ROUTE_LOG = "/foxglove/route_log"
FOXGLOVE_SCHEMAS = {
    TOPIC_FOXGLOVE_CAMERA: "foxglove.CompressedImage",
    TOPIC_FOXGLOVE_TF: "foxglove.FrameTransforms",
    TOPIC_FOXGLOVE_EE_PATH: "foxglove.PosesInFrame",
    TOPIC_FOXGLOVE_ROUTE_LOG: "foxglove.Log",
}
