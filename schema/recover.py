"""Recovering a truncated trace: every complete record, rewritten into a complete file.

A writer killed mid-run (or a file cut in transit) leaves a trace without its `trace_end` and MCAP
footer, possibly ending inside a record. `recover_trace` streams the readable prefix and writes it
to a new file with a fresh `trace_end` whose counts are what survived; the damaged input is never
modified. Records keep their `seq`, since the prefix is consecutive from the header.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from schema.errors import TraceError, UsageError
from schema.reader import iter_trace
from schema.records import Episode, Route, RunHeader, Step, TraceEnd
from schema.writer import StrPath, TraceWriter


@dataclass(frozen=True)
class Recovery:
    """What `recover_trace` kept and why the rest was dropped."""

    # The rewritten file (None when the input was already complete and nothing was written).
    out: str | None
    routes: int
    steps: int
    episodes: int
    # The reader's one-line reason the input ends early (None when it was complete).
    damage: str | None


def recover_trace(src: StrPath, dst: StrPath, *, force: bool = False) -> Recovery:
    """Rewrite the readable prefix of `src` into `dst`; `src` is only read.

    Raises TraceError when not even the run header is readable, UsageError when `dst` exists
    (without `force`) or is `src`.
    """
    if os.path.abspath(src) == os.path.abspath(dst):
        raise UsageError(f"{dst}: the recovered trace must go to another file than the damaged one")
    if os.path.exists(dst) and not force:
        raise UsageError(f"{dst} exists; pass --force to overwrite it")
    header: RunHeader | None = None
    body: list[Route | Step | Episode] = []
    damage: str | None = None
    try:
        for record in iter_trace(src):
            if isinstance(record, RunHeader):
                header = record
            elif not isinstance(record, TraceEnd):
                body.append(record)
    except TraceError as err:
        if header is None:
            raise
        damage = str(err)
    assert header is not None  # iter_trace raises unless the first record is the header
    counts = (sum(isinstance(r, Route) for r in body), sum(isinstance(r, Step) for r in body),
              sum(isinstance(r, Episode) for r in body))  # fmt: skip
    if damage is None:
        return Recovery(None, *counts, damage=None)
    with TraceWriter(dst, header, flush_every=1000) as writer:
        for record in body:
            writer.write(record)
    return Recovery(os.fspath(dst), *counts, damage=damage)
