"""`town route INPUT --out TRACE [--sign KEYFILE]`: resolve every instruction of a file into one trace
(and, with `--sign`, verify and sign it: `TRACE.sig.json`, see `town_cli.keys`)."""

from __future__ import annotations

import argparse
from collections import Counter

from schema.cli_support import EXIT_OK
from schema.outputs import check_file_output
from town_cli.keys import add_sign_option
from town_core.options import add_profile_arguments, add_routing_arguments, add_threads_argument, config_from_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `town route`."""
    p.add_argument("input", help="JSONL (instruction, optional id and label) or text, one instruction a line")
    p.add_argument("--out", required=True, help="trace file to write (.mcap)")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    add_profile_arguments(p)
    add_routing_arguments(p)
    add_threads_argument(p)
    add_sign_option(p)


def run(args: argparse.Namespace) -> int:
    """Route the file; prints the routes per state."""
    from town_core.inputs import read_inputs
    from town_core.interface import TownInterface
    from town_core.routing import route_all

    config = config_from_args(args)
    sign = getattr(args, "sign", None)
    # Checked first, so that a wrong --out costs no model load; checked again when it is opened.
    out = check_file_output(args.out, force=args.force, inputs=(args.input, config.memory, config.manifest,
                                                                config.encoder_checkpoint, sign))  # fmt: skip
    key = None
    if sign is not None:  # a missing key or an existing signature, before the model load
        from schema.signing import load_signing_key
        from town_cli.keys import check_signature_outputs

        key = load_signing_key(sign)
        check_signature_outputs([out], key, force=args.force)
    inputs = read_inputs(args.input)
    interface = TownInterface(config, threads=args.threads)
    counts = route_all(interface, inputs, out, source=args.input, force=args.force)
    print_counts(f"{len(inputs)} routes -> {out}", counts)
    if key is not None:
        from town_cli.keys import print_signed, sign_traces

        print_signed(sign_traces([out], key, force=args.force))
    return EXIT_OK


def print_counts(title: str, counts: Counter[str]) -> None:
    """The title, then one line per runtime state."""
    print(title)
    for state in ("bypass", "rejected", "authorized"):
        print(f"  {state:<10} {counts.get(state, 0):>7}")
