"""Writing and reading `town` trace files (the writer and reader modules, under one name).

`TraceWriter` writes a trace; `iter_trace` streams one back, `read_trace` loads a small one.
See `schema.writer` and `schema.reader` for the crash-safety and error-message contracts.
"""

from schema.reader import MCAP_MAGIC, NonJsonConstant, RawMessage, TraceContents, iter_trace, read_trace
from schema.writer import BodyRecord, Record, StrPath, TraceWriter

__all__ = [
    "MCAP_MAGIC",
    "BodyRecord",
    "NonJsonConstant",
    "RawMessage",
    "Record",
    "StrPath",
    "TraceContents",
    "TraceWriter",
    "iter_trace",
    "read_trace",
]
