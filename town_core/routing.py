"""Routing a list of inputs into one trace file, with progress and per-state counts."""

from __future__ import annotations

import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from schema.errors import InputRecordError
from town_core.admission import LabelError
from town_core.inputs import RouteInput
from town_core.interface import TownInterface

# Texts per prefetch call: large enough that equal-length groups fill the encoder's batches.
PREFETCH_SLICE = 256


def check_labels(interface: TownInterface, inputs: Sequence[RouteInput], source: str) -> None:
    """Raise InputRecordError for the first input whose label the admission gate cannot route."""
    for item in inputs:
        try:
            interface.admission.admit(item.label)
        except LabelError as err:
            raise InputRecordError(source, item.line, "label", str(err)) from err


def route_all(interface: TownInterface, inputs: Sequence[RouteInput], out: Path, *, source: str,
              force: bool = False) -> Counter[str]:  # fmt: skip
    """Resolve every input in order and write each route to `out` as soon as it is decided.

    Inputs are checked before the file is opened. The distinct instructions of admitted inputs are
    then encoded in batches (`TownInterface.prefetch`), which changes no route: the encoder gives a
    text the same vector in a batch as alone. The writer flushes after every route, so a run
    killed mid-way leaves every completed route readable. `out` must not exist unless `force`
    (then it is replaced once the new trace is complete), nor be `source`; an odd `out` is a
    `schema.outputs.OutputError`. Returns routes per state.
    """
    check_labels(interface, inputs, source)
    counts: Counter[str] = Counter()
    writer = interface.open_trace(out, force=force, inputs=(source,))
    with writer:
        prefetch_admitted(interface, inputs, desc=f"encode {out.name}")
        for item in tqdm(inputs, desc=f"route {out.name}", unit="route", file=sys.stderr, disable=None, leave=False):
            resolution = interface.resolve(item.instruction, label=item.label, input_id=item.input_id)
            writer.write(resolution.route)
            counts[resolution.state] += 1
    return counts


def prefetch_admitted(interface: TownInterface, inputs: Sequence[RouteInput], *, desc: str = "encode") -> int:
    """Batch-encode the distinct instructions the interface will encode (admitted inputs); returns how many.

    In slices of `PREFETCH_SLICE` texts, for the progress bar; the encoder batches within a slice.
    """
    if interface.config.method == "base":
        return 0
    texts = list(dict.fromkeys(item.instruction for item in inputs if interface.admission.admit(item.label)))
    encoded = 0
    with tqdm(total=len(texts), desc=desc, unit="text", file=sys.stderr, disable=None, leave=False) as progress:
        for start in range(0, len(texts), PREFETCH_SLICE):
            chunk = texts[start : start + PREFETCH_SLICE]
            encoded += interface.prefetch(chunk)
            progress.update(len(chunk))
    return encoded
