"""Recovering a truncated trace: every complete record, rewritten into a complete file.

A writer killed mid-run (or a file cut in transit) leaves a trace without its `trace_end` and MCAP
footer, possibly ending inside a record. `recover_trace` streams the readable prefix and writes it
to a new file with a fresh `trace_end` whose counts are what survived; the damaged input is never
modified. Records keep their `seq`, since the prefix is consecutive from the header.

Only a file cut at its end is recovered: damage inside the file (a CRC that fails, a corrupted
chunk, a summary that disagrees with the data) may hide or change records after it, so it is
refused (`RecoveryRefusedError`, exit 2) unless the caller asks to `salvage` the prefix before
the damage. Either way the new `trace_end` says so (`recovery`: "recovered" or "salvaged", and
the damaged file's SHA-256), and `town verify` reports it: a rewritten trace never passes for one
its writer closed.

The writer stamps `seq` afresh, so a record whose `seq` is not its position (records removed,
duplicated or reordered before it: S1's only evidence in a file without its `trace_end`) is damage
inside the file too: refused without `salvage`, and with it the prefix before that record is kept
and the result marked "salvaged". `seq` is never restamped over a gap.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from schema.container import ContainerMessage
from schema.errors import TraceError, TraceTruncatedError, UsageError
from schema.foxglove import MODEL_BY_TOPIC as FOXGLOVE_MODEL_BY_TOPIC
from schema.hashing import sha256_file
from schema.outputs import check_file_output
from schema.reader import iter_trace
from schema.records import Episode, Route, RunHeader, Step, TraceEnd
from schema.writer import Record, StrPath, TraceWriter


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
    # "recovered" (cut at its end) or "salvaged" (damaged inside, the prefix kept); None when complete.
    mode: str | None = None
    # True when the damage is a record out of place (a `seq` gap): it and every record after it were dropped.
    seq_gap: bool = False


class RecoveryRefusedError(TraceError):
    """The trace is damaged inside, not only cut at its end: recovering it needs `--salvage`."""


def recover_trace(src: StrPath, dst: StrPath, *, force: bool = False, salvage: bool = False) -> Recovery:
    """Rewrite the readable prefix of `src` into `dst`; `src` is only read.

    Raises TraceError when not even the run header is readable, RecoveryRefusedError when the
    damage is inside the file and `salvage` is False, UsageError when `dst` exists (without
    `force`) or is `src`.
    """
    if os.path.abspath(src) == os.path.abspath(dst):
        raise UsageError(f"{dst}: the recovered trace must go to another file than the damaged one")
    # The same file by another name (a link), an odd path, an existing one without force: OutputError.
    check_file_output(dst, force=force, inputs=(src,))
    header: RunHeader | None = None
    body: list[Route | Step | Episode] = []
    # Every readable message in file order, with its record (None: an optional Foxglove channel's), so
    # that the rewrite keeps the Foxglove messages and every log time (the episode's own clock).
    messages: list[tuple[ContainerMessage, Record | None]] = []
    damage: str | None = None
    mode, seq_gap = "recovered", False
    try:
        for record in iter_trace(src, on_message=lambda message, record: messages.append((message, record))):
            if isinstance(record, RunHeader):
                header = record
            elif not isinstance(record, TraceEnd):
                body.append(record)
    except TraceError as err:
        if header is None:
            raise
        if not isinstance(err, TraceTruncatedError) and not salvage:
            raise RecoveryRefusedError(err.path, err.where, f"{err.problem}; the damage is inside the file, not "
                                       "at its end: pass --salvage to keep the records before it") from err  # fmt: skip
        damage = str(err)
        mode = "recovered" if isinstance(err, TraceTruncatedError) else "salvaged"
    assert header is not None  # iter_trace raises unless the first record is the header
    if damage is not None:
        gap = _out_of_place(os.fspath(src), messages)
        if gap is not None:  # before the cut: the seq evidence would be restamped away
            index, out_of_place = gap
            if not salvage:
                problem = f"{out_of_place.problem}; pass --salvage to keep the records before it"
                raise RecoveryRefusedError(out_of_place.path, out_of_place.where, problem)
            del messages[index:]
            body = [r for _, r in messages if isinstance(r, Route | Step | Episode)]
            damage, mode, seq_gap = str(out_of_place), "salvaged", True
    counts = (sum(isinstance(r, Route) for r in body), sum(isinstance(r, Step) for r in body),
              sum(isinstance(r, Episode) for r in body))  # fmt: skip
    if damage is None:
        return Recovery(None, *counts, damage=None)
    digest = sha256_file(os.fspath(src))
    with TraceWriter(dst, header, flush_every=1000, force=force, inputs=(src,)) as writer:
        for message, kept in messages:
            if kept is None:
                model = FOXGLOVE_MODEL_BY_TOPIC[message.topic]
                writer.write_foxglove(message.topic, model.model_validate_json(message.data), message.log_time)
            elif isinstance(kept, Route | Step | Episode):
                writer.write(kept, log_time_ns=message.log_time)
        writer.close(recovery=mode, recovered_from_sha256=digest)
    return Recovery(os.fspath(dst), *counts, damage=damage, mode=mode, seq_gap=seq_gap)


def _out_of_place(src: str, messages: list[tuple[ContainerMessage, Record | None]]) -> tuple[int, TraceError] | None:
    """The index (in `messages`) of the first record whose `seq` (or MCAP sequence) is not its position
    among the records (header 0; Foxglove messages take none), with the reason; None when every one is."""
    position = 0
    for index, (message, record) in enumerate(messages):
        if record is None:
            continue
        if record.seq != position or message.sequence != position:
            where = f"record {message.position} ({message.topic}, seq {record.seq})"
            problem = (f"seq {record.seq} where record {position} belongs: records removed, duplicated or "
                       f"reordered before it (recovering would restamp seq over the gap)")  # fmt: skip
            if position == 0:
                raise RecoveryRefusedError(src, where, f"{problem}; the run header is out of place, nothing to keep")
            return index, TraceError(src, where, problem)
        position += 1
    return None
