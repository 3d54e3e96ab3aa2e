"""`town route INPUT --out TRACE`: resolve every instruction of a file into one trace."""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

from schema.cli_support import EXIT_OK
from schema.errors import UsageError
from town_core.options import add_profile_arguments, add_routing_arguments, config_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `town route`."""
    p.add_argument("input", help="JSONL (instruction, optional id and label) or text, one instruction a line")
    p.add_argument("--out", required=True, help="trace file to write (.mcap)")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    add_profile_arguments(p)
    add_routing_arguments(p)


def run(args: argparse.Namespace) -> int:
    """Route the file; prints the routes per state."""
    from town_core.inputs import read_inputs
    from town_core.interface import TownInterface
    from town_core.routing import route_all

    out = Path(args.out)
    if out.exists() and not args.force:
        raise UsageError(f"{out} exists; pass --force to overwrite it")
    config = config_from_args(args)
    inputs = read_inputs(args.input)
    interface = TownInterface(config)
    counts = route_all(interface, inputs, out, source=args.input)
    print_counts(f"{len(inputs)} routes -> {out}", counts)
    return EXIT_OK


def print_counts(title: str, counts: Counter[str]) -> None:
    """The title, then one line per runtime state."""
    print(title)
    for state in ("bypass", "rejected", "authorized"):
        print(f"  {state:<10} {counts.get(state, 0):>7}")
