"""`schema`: the typed records of a `town` trace, their JSON Schemas, MCAP I/O and hashing.

Imports nothing else of the project, so that a trace can be read and checked without the
interface's heavy dependencies.
"""

from schema.constants import SCHEMA_VERSION
from schema.errors import (
    DataError,
    InputRecordError,
    MemoryFileError,
    PromptLockError,
    SchemaVersionError,
    TownError,
    TraceError,
    TraceTruncatedError,
    UnknownNameError,
    UsageError,
)
from schema.hashing import canonical_json, sha256_bytes, sha256_file, sha256_json, sha256_text
from schema.records import (
    ANY_RECORD,
    AdmissionInfo,
    Budget,
    Candidate,
    Capsule,
    Check,
    Coefficients,
    ContextFields,
    EncoderInfo,
    Episode,
    MemoryInfo,
    PolicyInfo,
    Route,
    RunHeader,
    Signature,
    Step,
    TaskParse,
    Timings,
    TraceEnd,
)

__all__ = [
    "ANY_RECORD",
    "SCHEMA_VERSION",
    "AdmissionInfo",
    "Budget",
    "Candidate",
    "Capsule",
    "Check",
    "Coefficients",
    "ContextFields",
    "DataError",
    "EncoderInfo",
    "Episode",
    "InputRecordError",
    "MemoryFileError",
    "MemoryInfo",
    "PolicyInfo",
    "PromptLockError",
    "Route",
    "RunHeader",
    "SchemaVersionError",
    "Signature",
    "Step",
    "TaskParse",
    "Timings",
    "TownError",
    "TraceEnd",
    "TraceError",
    "TraceTruncatedError",
    "UnknownNameError",
    "UsageError",
    "canonical_json",
    "sha256_bytes",
    "sha256_file",
    "sha256_json",
    "sha256_text",
]
