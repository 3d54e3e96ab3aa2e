"""`town fuzz`: the command around `town_fuzz.search.fuzz` (`town_fuzz.oracle` says what is checked).

    town fuzz [--profile P] [--memory PATH] [--renderer R] [--method M] [--admission G]
              [--examples N] [--seed S] [--out DIR]

Exit codes: 0 clean, 1 a counterexample was found (trace and reproducer written), 2 bad data
(a memory file), 3 bad usage (hypothesis not installed included).

hypothesis is an optional extra (`fuzz`): this module imports the search only when the command
runs, so that without it `town fuzz` is a one-line usage error, not a traceback.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from schema.errors import UsageError
from town_core.encoders import CachedEncoder, build_encoder
from town_core.interface import TownInterface
from town_core.memory import load_memory
from town_core.options import add_profile_arguments, add_routing_arguments, config_from_args
from town_fuzz.oracle import DEFAULT_EXAMPLES, FUZZ_TITLES
from town_fuzz.reproducer import DEFAULT_OUT, check_outputs
from verifier.properties import BY_ID

if TYPE_CHECKING:
    from town_fuzz.search import FuzzResult

INSTALL_HINT = "pip install 'town-vla[fuzz]'"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the `town fuzz` options to `parser`."""
    add_profile_arguments(parser)
    add_routing_arguments(parser)
    parser.add_argument("--examples", type=int, default=DEFAULT_EXAMPLES,
                        help=f"inputs to generate (default: {DEFAULT_EXAMPLES})")  # fmt: skip
    parser.add_argument("--seed", type=int, default=None, help="seed for a reproducible run (default: random)")
    parser.add_argument("--out", default=DEFAULT_OUT,
                        help=f"folder for a counterexample's trace and test (default: {DEFAULT_OUT}/)")  # fmt: skip
    parser.add_argument("--force", action="store_true", help="replace an earlier counterexample's files in --out")


def run(args: argparse.Namespace) -> int:
    """`town fuzz`: 0 clean, 1 counterexample found, 2 bad data (memory file), 3 bad usage."""
    if args.examples < 1:
        raise UsageError(f"--examples must be at least 1, got {args.examples}")
    try:
        from town_fuzz.search import fuzz
    except ModuleNotFoundError as err:
        # A missing hypothesis (or part of it: too old an install) is the user's setup; any other
        # missing module is a bug and keeps its traceback.
        if (err.name or "").partition(".")[0] != "hypothesis":
            raise
        raise UsageError(f"needs hypothesis, which is not installed; install it with: {INSTALL_HINT}") from err
    config = config_from_args(args)
    # Before the search: a counterexample found after minutes must have somewhere to go.
    check_outputs(args.out, force=args.force, inputs=(config.memory, config.manifest, config.encoder_checkpoint))
    # Read the memory before loading the encoder: a bad file fails in milliseconds, not seconds.
    memory = load_memory(config.memory)
    encoder = None
    if config.method != "base":
        encoder = CachedEncoder(build_encoder(config.encoder, config.encoder_checkpoint))

    def factory() -> TownInterface:
        return TownInterface(config, memory=memory, encoder=encoder)

    result = fuzz(factory, examples=args.examples, seed=args.seed, out=args.out, force=args.force)
    setup = (f"method {config.method}, profile {config.profile}, renderer {config.renderer}, admission "
             f"{config.admission}, memory {memory.source} ({len(memory.entries)} entries)")  # fmt: skip
    print(describe(result, setup, w1_note(result, config.profile, config.method)))
    return result.exit_code


def w1_note(result: FuzzResult, profile: str, method: str) -> str | None:
    """The line saying how many routes carry a W1 warning (None: none do). W1 is a counterexample only
    under strict `town`; elsewhere the contract makes it a warning, which the summary still counts."""
    if not result.w1_warnings:
        return None
    why = (
        f"a warning under profile {profile}, where the contract allows it: strict town refuses such routes"
        if profile != "strict"
        else f"a warning for method {method}: a violation only for town under strict"
    )
    return (
        f"  W1 warnings: {result.w1_warnings} of {result.examples} routes authorized a prompt that changes the"
        f" task signature or carries memory text ({why}; town verify reports them as W1 warnings)"
    )


def describe(result: FuzzResult, setup: str, note: str | None = None) -> str:
    """What `town fuzz` prints: examples and rate; per counterexample its property, input and reasons; the paths.
    `note` (`w1_note`) follows the setup line."""
    rate = f"{result.seconds:.1f} s, {result.examples_per_second:.1f} examples/s"
    extra = [note] if note else []
    if not result.counterexamples:
        return "\n".join([f"town fuzz: {result.examples} examples, no counterexample ({rate})", f"  {setup}", *extra])
    lines = [f"town fuzz: {len(result.counterexamples)} counterexample(s) after {result.examples} examples ({rate})",
             f"  {setup}", *extra]  # fmt: skip
    for c in result.counterexamples:
        title = BY_ID[c.property_id].title if c.property_id in BY_ID else FUZZ_TITLES[c.property_id]
        lines.append(f"  property:   {c.property_id} ({title})")
        lines.append(f"  input:      {c.example.instruction!r} (label {c.example.label!r})")
        lines += [f"  reason:     {reason}" for reason in c.findings[0].reasons[:3]]
        if len(c.properties) > 1:
            lines.append(f"  also fails: {', '.join(c.properties[1:])}")
    lines.append(f"  trace:      {result.trace}")
    lines.append(f"  reproducer: {result.reproducer}  (python -m pytest {result.reproducer})")
    return "\n".join(lines)
