"""Routing a list of inputs into one trace file, with progress and per-state counts."""

from __future__ import annotations

import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from schema.errors import InputRecordError, UsageError
from town_core.admission import LabelError
from town_core.inputs import RouteInput
from town_core.interface import TownInterface


def check_labels(interface: TownInterface, inputs: Sequence[RouteInput], source: str) -> None:
    """Raise InputRecordError for the first input whose label the admission gate cannot route."""
    for item in inputs:
        try:
            interface.admission.admit(item.label)
        except LabelError as err:
            raise InputRecordError(source, item.line, "label", str(err)) from err


def route_all(interface: TownInterface, inputs: Sequence[RouteInput], out: Path, *, source: str) -> Counter[str]:
    """Resolve every input in order and write each route to `out` as soon as it is decided.

    Inputs are checked before the file is opened; the writer flushes after every route, so a
    run killed mid-way leaves every completed route readable. Returns routes per state.
    """
    check_labels(interface, inputs, source)
    counts: Counter[str] = Counter()
    if out.is_dir():
        raise UsageError(f"{out} is a folder; --out names the trace file to write")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        writer = interface.open_trace(out)
    except OSError as err:
        raise UsageError(f"cannot write {out}: {err.strerror or err}") from err
    with writer:
        for item in tqdm(inputs, desc=f"route {out.name}", unit="route", file=sys.stderr, disable=None, leave=False):
            resolution = interface.resolve(item.instruction, label=item.label, input_id=item.input_id)
            writer.write(resolution.route)
            counts[resolution.state] += 1
    return counts
