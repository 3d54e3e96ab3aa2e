"""The search: hypothesis generates inputs for one interface, the oracle judges them, failures shrink.

One `TownInterface` built by a factory (real encoder, the configured or embedded memory) is fed
generated inputs: an instruction from `town_fuzz.strategies.mixed_instructions` over its memory
(half arbitrary text, half instructions naming one of its entries, so that the authorized branch
is reached) and a label its admission gate accepts. Each is checked by `town_fuzz.oracle`
(the verifier's per-route properties, determinism, no-leak, crash).

A failure is shrunk by hypothesis (each property separately), then written by
`town_fuzz.reproducer` as a trace of the shrunk routes and a pytest file that asserts the failing
properties on the shrunk inputs. Nothing is written to a hypothesis database or its home folder.
"""

from __future__ import annotations

import functools
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from hypothesis import HealthCheck, Phase, Verbosity, given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st
from hypothesis.configuration import set_hypothesis_home_dir, storage_directory

from schema.cli_support import EXIT_OK, EXIT_VIOLATION
from schema.errors import UsageError
from town_core.interface import TownInterface
from town_fuzz.oracle import DEFAULT_EXAMPLES, PROPERTY_ORDER, Counterexample, FuzzInput, Oracle, check_example
from town_fuzz.reproducer import DEFAULT_OUT, check_outputs, write_counterexamples
from town_fuzz.strategies import labels_for, mixed_instructions
from verifier.properties import w1_is_violation, w1_reasons

InterfaceFactory = Callable[[], TownInterface]


@dataclass(frozen=True)
class FuzzResult:
    """What a fuzz run found; exit code 1 when it found a counterexample."""

    examples: int
    seconds: float
    counterexamples: tuple[Counterexample, ...] = ()
    trace: Path | None = None
    reproducer: Path | None = None
    # Routes (of the `examples`) with a W1 finding where W1 is a warning, not a violation (every
    # profile and method but strict `town`): no counterexample by the contract, but said.
    w1_warnings: int = 0

    @property
    def exit_code(self) -> int:
        """1 (a property is violated) or 0."""
        return EXIT_VIOLATION if self.counterexamples else EXIT_OK

    @property
    def counterexample(self) -> Counterexample | None:
        """The first counterexample, if any."""
        return self.counterexamples[0] if self.counterexamples else None

    @property
    def examples_per_second(self) -> float:
        """Examples tried (shrinking included) per second of wall time."""
        return self.examples / self.seconds if self.seconds > 0 else 0.0


class PropertyViolation(Exception):
    """Raised inside the hypothesis test; one subclass per property, so that each shrinks on its own."""

    def __init__(self, counterexample: Counterexample) -> None:
        self.counterexample = counterexample
        super().__init__(f"{counterexample.property_id}: {counterexample.example!r}")


@functools.cache
def _violation_type(property_id: str) -> type[PropertyViolation]:
    # Hypothesis tells failures apart by exception type (and raising line): one type per property.
    return type(f"{property_id.replace('-', '_')}_Violation", (PropertyViolation,), {})


def fuzz_inputs(interface: TownInterface) -> st.SearchStrategy[FuzzInput]:
    """Inputs for `interface`: instructions over its memory, labels its admission gate accepts."""
    return st.builds(FuzzInput, mixed_instructions(interface.memory), labels_for(interface.admission))


def _leaves(group: BaseExceptionGroup[PropertyViolation]) -> list[PropertyViolation]:
    found: list[PropertyViolation] = []
    for err in group.exceptions:
        found += _leaves(err) if isinstance(err, BaseExceptionGroup) else [err]
    return found


def _run_search(search: Callable[[], None]) -> list[PropertyViolation]:
    """Run the hypothesis test; the violations it raised after shrinking (one per property)."""
    # With database=None hypothesis still caches the constants of local source files under its
    # home (default ./.hypothesis): point it at a scratch folder for the run, then back.
    previous = storage_directory(intent_to_write=False).home_directory
    with tempfile.TemporaryDirectory(prefix="town-fuzz-") as scratch:
        set_hypothesis_home_dir(scratch)
        try:
            search()
        except PropertyViolation as err:
            return [err]
        except BaseExceptionGroup as group:
            matched, rest = group.split(PropertyViolation)
            if matched is None or rest is not None:
                raise
            return _leaves(matched)
        finally:
            set_hypothesis_home_dir(previous)
    return []


def fuzz(
    interface_factory: InterfaceFactory,
    *,
    examples: int = DEFAULT_EXAMPLES,
    seed: int | None = None,
    out: str | Path = DEFAULT_OUT,
    force: bool = False,
) -> FuzzResult:
    """Fuzz the interface `interface_factory` builds with `examples` generated inputs.

    The factory is called twice (the interface and its determinism twin). `seed` makes the run
    reproducible. On a counterexample, `out` is created and receives the trace and the reproducer;
    otherwise nothing is written. `out` is checked before the search (`check_outputs`): files of
    an earlier counterexample there are replaced only with `force`.
    """
    if examples < 1:
        raise UsageError(f"--examples must be at least 1, got {examples}")
    check_outputs(out, force=force)
    interface = interface_factory()
    oracle = Oracle.of(interface, interface_factory())
    calls = w1_warnings = 0
    w1_counted = not w1_is_violation(interface.header)  # strict town: W1 is a violation, a counterexample

    @settings(max_examples=examples, database=None, deadline=None, derandomize=False, print_blob=False,
              report_multiple_bugs=True, verbosity=Verbosity.quiet, phases=(Phase.generate, Phase.shrink),
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(example=fuzz_inputs(interface))
    def search(example: FuzzInput) -> None:
        nonlocal calls, w1_warnings
        calls += 1
        route, findings = check_example(oracle, example)
        if route is not None and w1_counted and w1_reasons(route, interface.header):
            w1_warnings += 1
        if findings:
            raise _violation_type(findings[0].property_id)(Counterexample(example, findings, route))

    start = time.perf_counter()
    found = _run_search(hypothesis_seed(seed)(search) if seed is not None else search)
    seconds = time.perf_counter() - start
    if not found:
        return FuzzResult(examples=calls, seconds=seconds, w1_warnings=w1_warnings)
    counterexamples = sorted((e.counterexample for e in found), key=lambda c: PROPERTY_ORDER.index(c.property_id))
    trace, reproducer = write_counterexamples(out, interface, counterexamples, force=force)
    return FuzzResult(calls, seconds, tuple(counterexamples), trace, reproducer, w1_warnings)
