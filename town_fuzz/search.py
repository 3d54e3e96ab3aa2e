"""`town fuzz`: property-based fuzzing of one interface, exactly as configured, with hypothesis.

    town fuzz [--profile P] [--memory PATH] [--renderer R] [--method M] [--admission G]
              [--examples N] [--seed S] [--out DIR]

One `TownInterface` is built from the options (real encoder, the configured or embedded memory)
and fed generated inputs: an instruction from `town_fuzz.strategies.mixed_instructions` over the
configured memory (half arbitrary text, half instructions naming one of its entries, so that the
authorized branch is reached) and a label the admission gate accepts. Each route is checked for

- every per-route property of the verifier's catalogue (`verifier.properties.CATALOGUE`); W1 only
  where the contract makes it a violation (`w1_is_violation`: strict `town`);
- `determinism`: the same input resolved again, on the same interface and on a twin built by the
  same factory, gives the same route (all but its id, sequence number and timings);
- `no-leak` (strict `town` only): no word of any memory entry's text reaches the resolved prompt
  unless the instruction, the capsule template or the renderer already has it;
- `crash`: resolve raises no error on a valid input.

A failure is shrunk by hypothesis (each property separately), then written as a trace of the
shrunk routes (`DIR/counterexample.mcap`) and a pytest file that rebuilds the configuration and
asserts the failing properties on the shrunk inputs (`DIR/test_counterexample.py`); the command
then exits 1. A clean run exits 0. Nothing is written to a hypothesis database.
"""

from __future__ import annotations

import functools
import json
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
from schema.errors import TownError, UsageError
from schema.records import Route
from town_core.interface import TownInterface
from town_core.memory import Memory, load_memory
from town_core.render import prompt_renderer
from town_fuzz.strategies import labels_for, mixed_instructions
from verifier.properties import CATALOGUE, w1_is_violation
from verifier.spec import CAPSULE_WORDS, word_set

DETERMINISM = "determinism"
NO_LEAK = "no-leak"
CRASH = "crash"
FUZZ_TITLES = {
    DETERMINISM: "resolving the same input again gives the same route",
    NO_LEAK: "strict: no memory text reaches the prompt unless the instruction already has it",
    CRASH: "resolve returns a route for every valid input",
}
# Report order: the verifier's catalogue, then the fuzz engine's own properties.
PROPERTY_ORDER = (*(p.id for p in CATALOGUE), DETERMINISM, NO_LEAK, CRASH)
DEFAULT_EXAMPLES = 500
DEFAULT_OUT = "fuzz-out"
TRACE_NAME = "counterexample.mcap"
REPRODUCER_NAME = "test_counterexample.py"
MEMORY_COPY_NAME = "counterexample_memory.json"
# Route fields that legitimately differ between two resolutions of one input.
VOLATILE_ROUTE_FIELDS = frozenset({"route_id", "seq", "timings"})
# What a buggy resolve may raise on a valid input: the project's own errors and Python's usual
# failures; KeyboardInterrupt, MemoryError and the like still stop the run.
CRASHES: tuple[type[Exception], ...] = (
    TownError, ArithmeticError, AssertionError, AttributeError, LookupError, RuntimeError, TypeError, ValueError,
)  # fmt: skip

InterfaceFactory = Callable[[], TownInterface]


@dataclass(frozen=True)
class FuzzInput:
    """One generated input: an instruction and the benchmark label the admission gate reads."""

    instruction: str
    label: str | None = None


@dataclass(frozen=True)
class Finding:
    """One property that fails on one input, with its reasons."""

    property_id: str
    reasons: tuple[str, ...]


@dataclass(frozen=True)
class Counterexample:
    """A shrunk input, every property it breaks (the one hypothesis shrank for first), its route."""

    example: FuzzInput
    findings: tuple[Finding, ...]
    # None when resolve raised (property `crash`).
    route: Route | None

    @property
    def property_id(self) -> str:
        """The property hypothesis shrank this input for."""
        return self.findings[0].property_id

    @property
    def properties(self) -> tuple[str, ...]:
        """Every property the input breaks, in check order."""
        return tuple(f.property_id for f in self.findings)


@dataclass(frozen=True)
class FuzzResult:
    """What a fuzz run found; exit code 1 when it found a counterexample."""

    examples: int
    seconds: float
    counterexamples: tuple[Counterexample, ...] = ()
    trace: Path | None = None
    reproducer: Path | None = None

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


@dataclass(frozen=True)
class Oracle:
    """Everything the checks need that does not change from one input to the next."""

    interface: TownInterface
    # Built by the same factory: resolves each input once more, from its own state.
    twin: TownInterface | None
    # Words of every entry's description, context, raw plan and hint.
    memory_words: frozenset[str]
    # Words a prompt may have from the renderer's own template ("what action should the robot ...").
    template_words: frozenset[str]

    @classmethod
    def of(cls, interface: TownInterface, twin: TownInterface | None = None) -> Oracle:
        """The oracle of `interface` (and its twin)."""
        return cls(interface, twin, memory_words(interface.memory),
                   frozenset(word_set(prompt_renderer(interface.config.renderer)(""))))  # fmt: skip

    @property
    def checks_leaks(self) -> bool:
        """no-leak is the strict `town` contract only (paper renders from the retrieved context)."""
        return self.interface.config.method == "town" and self.interface.config.profile == "strict"


def memory_words(memory: Memory) -> frozenset[str]:
    """Lower-cased words of every memory entry's text (description, context fields, raw plan, hint)."""
    words: set[str] = set()
    for e in memory.entries:
        c = e.context
        words |= word_set(" ".join((e.description, c.object, c.relation, c.target, e.raw_plan, e.hint)))
    return frozenset(words)


def _stable(route: Route) -> dict[str, object]:
    return route.model_dump(mode="json", exclude=set(VOLATILE_ROUTE_FIELDS))


def _differences(first: Route, again: Route) -> list[str]:
    a, b = _stable(first), _stable(again)
    return sorted(key for key in a if a[key] != b.get(key))


def leak_reasons(oracle: Oracle, route: Route) -> list[str]:
    """Memory words in the resolved prompt that neither the instruction, the capsule nor P supplies."""
    allowed = word_set(route.instruction) | CAPSULE_WORDS | oracle.template_words
    leaked = sorted((word_set(route.resolved_prompt) & oracle.memory_words) - allowed)
    if not leaked:
        return []
    return [f"resolved prompt carries memory words not in the instruction: {', '.join(leaked[:8])}"]


def check_example(oracle: Oracle, example: FuzzInput) -> tuple[Route | None, tuple[Finding, ...]]:
    """Resolve `example` once and check every fuzz property; findings in check order (none: all hold)."""
    interface, label = oracle.interface, example.label
    try:
        route = interface.resolve(example.instruction, label=label, input_id="fuzz").route
    except CRASHES as err:
        return None, (Finding(CRASH, (f"{type(err).__name__}: {err}",)),)
    header = interface.header
    findings = []
    for prop in CATALOGUE:
        if prop.check is None or (prop.id == "W1" and not w1_is_violation(header)):
            continue
        reasons = prop.check(route, header)
        if reasons:
            findings.append(Finding(prop.id, tuple(reasons)))
    again = [("again", interface)] + ([("on a twin interface", oracle.twin)] if oracle.twin is not None else [])
    drift = []
    for where, other in again:
        try:
            differs = _differences(route, other.resolve(example.instruction, label=label, input_id="fuzz").route)
        except CRASHES as err:
            drift.append(f"resolving {where} raised {type(err).__name__}: {err}")
            continue
        if differs:
            drift.append(f"resolving {where} changes {', '.join(differs)}")
    if drift:
        findings.append(Finding(DETERMINISM, tuple(drift)))
    if oracle.checks_leaks and (leaks := leak_reasons(oracle, route)):
        findings.append(Finding(NO_LEAK, tuple(leaks)))
    return route, tuple(findings)


def property_reasons(
    interface: TownInterface, property_id: str, instruction: str, label: str | None = None
) -> list[str]:
    """Why `property_id` fails on this input for `interface` (empty: it holds). Reproducers call this."""
    _, findings = check_example(Oracle.of(interface), FuzzInput(instruction, label))
    return [reason for f in findings if f.property_id == property_id for reason in f.reasons]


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
) -> FuzzResult:
    """Fuzz the interface `interface_factory` builds with `examples` generated inputs.

    The factory is called twice (the interface and its determinism twin). `seed` makes the run
    reproducible. On a counterexample, `out` is created and receives the trace and the reproducer;
    otherwise nothing is written.
    """
    if examples < 1:
        raise UsageError(f"--examples must be at least 1, got {examples}")
    interface = interface_factory()
    oracle = Oracle.of(interface, interface_factory())
    calls = 0

    @settings(max_examples=examples, database=None, deadline=None, derandomize=False, print_blob=False,
              report_multiple_bugs=True, verbosity=Verbosity.quiet, phases=(Phase.generate, Phase.shrink),
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(example=fuzz_inputs(interface))
    def search(example: FuzzInput) -> None:
        nonlocal calls
        calls += 1
        route, findings = check_example(oracle, example)
        if findings:
            raise _violation_type(findings[0].property_id)(Counterexample(example, findings, route))

    start = time.perf_counter()
    found = _run_search(hypothesis_seed(seed)(search) if seed is not None else search)
    seconds = time.perf_counter() - start
    if not found:
        return FuzzResult(examples=calls, seconds=seconds)
    counterexamples = sorted((e.counterexample for e in found), key=lambda c: PROPERTY_ORDER.index(c.property_id))
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    trace = folder / TRACE_NAME
    with interface.open_trace(trace) as writer:
        for c in counterexamples:
            if c.route is not None:
                writer.write(c.route)
    reproducer = folder / REPRODUCER_NAME
    write_reproducer(reproducer, interface, counterexamples)
    return FuzzResult(calls, seconds, tuple(counterexamples), trace, reproducer)


# ---------------------------------------------------------------------------------------------
# The reproducer
# ---------------------------------------------------------------------------------------------

_REPRODUCER = """\
\"\"\"Counterexamples found by `town fuzz` ({properties}); each test fails while the bug exists.

    python -m pytest {name}

Run it where `town_core`{extra_import} imports (the project's root). Each case rebuilds the
fuzzed configuration and asserts one property on the shrunk input.{fallback}
\"\"\"

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import pytest

from schema.records import Coefficients
from town_core.config import TownConfig
from town_fuzz.search import property_reasons
from {module} import {cls} as Interface

CONFIG = TownConfig(
{config}
)
# (property, instruction, label): the shrunk inputs.
CASES = [
{cases}
]


@pytest.fixture(scope="module")
def interface() -> Interface:
    return Interface(CONFIG, run_id="counterexample")


@pytest.mark.parametrize(("property_id", "instruction", "label"), CASES)
def test_counterexample(interface: Interface, property_id: str, instruction: str, label: str | None) -> None:
    reasons = property_reasons(interface, property_id, instruction, label)
    assert not reasons, f"{{property_id}} fails on {{instruction!r}} (label {{label!r}}): " + "; ".join(reasons)
"""


def _importable(cls: type) -> tuple[str, str] | None:
    """(module, name) that re-imports `cls` in another process, or None (defined in __main__ or locally)."""
    if cls.__module__ == "__main__" or "." in cls.__qualname__ or "<" in cls.__qualname__:
        return None
    return cls.__module__, cls.__qualname__


def _memory_path(interface: TownInterface, folder: Path) -> str | None:
    """The memory file the reproducer loads: the configured file, none (default), or a copy in `folder`."""
    if interface.config.memory is not None:
        return str(Path(interface.config.memory).resolve())
    if interface.memory.sha256 == load_memory().sha256:
        return None
    copy = folder / MEMORY_COPY_NAME
    entries = [e.model_dump(mode="json") for e in interface.memory.entries]
    text = json.dumps({"format": "town-memory", "version": 1, "entries": entries}, ensure_ascii=False, indent=1)
    copy.write_text(text + "\n", encoding="utf-8")
    return str(copy.resolve())


def write_reproducer(path: Path, interface: TownInterface, counterexamples: list[Counterexample]) -> None:
    """A pytest file that rebuilds `interface`'s configuration and asserts each failing property."""
    config = interface.config
    fields = {
        "method": config.method, "profile": config.profile, "renderer": config.renderer,
        "admission": config.admission, "manifest": config.manifest, "memory": _memory_path(interface, path.parent),
        "encoder": config.encoder, "encoder_checkpoint": config.encoder_checkpoint, "top_k": config.top_k,
        "max_checks": config.max_checks,
    }  # fmt: skip
    lines = [f"    {key}={value!r}," for key, value in fields.items()]
    lines.append(f"    coefficients=Coefficients.model_validate_json({config.coefficients.model_dump_json()!r}),")
    cases = [f"    ({pid!r}, {c.example.instruction!r}, {c.example.label!r}),"
             for c in counterexamples for pid in c.properties]  # fmt: skip
    where = _importable(type(interface))
    fallback = ""
    if where is None:
        fallback = (f"\n\nThe fuzzed build, {type(interface).__qualname__}, cannot be imported by name; this file "
                    "rebuilds TownInterface instead.")  # fmt: skip
        where = ("town_core.interface", "TownInterface")
    module, cls = where
    path.write_text(
        _REPRODUCER.format(
            properties=", ".join(dict.fromkeys(p for c in counterexamples for p in c.properties)),
            name=path.name,
            extra_import="" if module.startswith("town_core.") else f" and `{module}`",
            fallback=fallback,
            module=module,
            cls=cls,
            config="\n".join(lines),
            cases="\n".join(cases),
        ),
        encoding="utf-8",
    )
