"""Per-decision latency of the TOWN interface, stage by stage, with trace-write cost and trace size.

    python bench/latency.py [--rounds 3] [--decisions 300] [--warmup 50] [--out bench/out/latency.json]

Protocol (the TOWN-VLA paper's): per variant, `--warmup` decisions, then `--rounds` rounds of
`--decisions` decisions, instructions cycled from the 130 embedded LIBERO tasks. Rounds are
interleaved across variants (round 1 of every variant, then round 2, ...) so that drift in machine
load hits every variant alike. Variants: town/strict and town/paper with a primed `CachedEncoder`
(every encode a dict hit), town/strict with a bare `MiniLMEncoder` (every encode runs the model;
`--uncached-decisions` per round, default 100, as one call costs milliseconds), and method=base. Each
decision's route is written with `TraceWriter.write` to a real MCAP file (flush after every route);
the same routes are then rewritten with `flush_every=100` to compare size and write cost.
Prints a table (microseconds) and writes the figures (nanoseconds) as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import routing_speed
from common import machine_facts
from tqdm import tqdm

from schema.hashing import sha256_text
from schema.io import TraceWriter
from schema.records import Route, RunHeader
from town_core.config import TownConfig
from town_core.encoders import CachedEncoder, MiniLMEncoder, TextEncoder
from town_core.interface import TownInterface
from town_core.libero import libero_tasks
from town_core.render import prompt_renderer

# The stages `Route.timings` records, in pipeline order.
STAGES = ("parse", "encode", "retrieve", "score", "check", "render")
# Rows reported per decision: the stages, the unattributed rest of resolve, the trace write, totals.
ROWS = (*STAGES, "other", "trace_write", "resolve", "resolve+write")
# Flush interval of the comparison rewrite (the writer's default is 1: crash-safe per route).
COMPARISON_FLUSH_EVERY = 100
NOTES = (
    "Stages come from Route.timings: parse (ParseTask and admission), encode, retrieve, score (and rerank),"
    " check (strict: including its one render of the task's own capsule), render (the capsule, both prompts and"
    " their SHA-256 hashes); 'other' is resolve minus the stages: building the Route record.",
    "resolve is perf_counter_ns around TownInterface.resolve; trace_write around TraceWriter.write(route).",
    "The cached and uncached variants share one MiniLM model; uncached passes it bare (no memo).",
)

Samples = dict[str, list[int]]


@dataclass(frozen=True)
class Variant:
    """One measured configuration."""

    # Label in the table and the JSON.
    name: str
    # The interface configuration.
    config: TownConfig
    # "cached", "uncached" or "none" (method=base loads no encoder).
    encoder_mode: str
    # Measured decisions per round.
    decisions: int


@dataclass
class _State:
    """A variant's interface and everything measured on it so far."""

    variant: Variant
    interface: TownInterface
    # Position in the instruction cycle: every variant sees the same sequence.
    cursor: int = 0
    rounds: list[Samples] = field(default_factory=list)
    traces: list[dict[str, Any]] = field(default_factory=list)
    # 1-minute load average after each round: other processes on the machine skew the figures.
    loadavg: list[float] = field(default_factory=list)
    states: Counter[str] = field(default_factory=Counter)


def percentiles(values: Sequence[int]) -> dict[str, float | int]:
    """p50 and p99 (linear interpolation) and mean of `values` in nanoseconds, and the sample count."""
    array = np.asarray(values, dtype=np.float64)
    p50, p99 = np.percentile(array, [50, 99])
    # The mean carries what rare events cost in total (e.g. one chunk flush per 100 writes).
    mean = float(array.mean())
    return {"p50_ns": round(float(p50), 1), "p99_ns": round(float(p99), 1), "mean_ns": round(mean, 1), "n": len(values)}


def run_decisions(
    state: _State, instructions: Sequence[str], count: int, trace: Path, progress: tqdm[Any]
) -> tuple[Samples, list[Route]]:
    """`count` timed decisions, each route written to `trace` (flush per route); returns samples and routes."""
    samples: Samples = {row: [] for row in ROWS}
    routes: list[Route] = []
    with TraceWriter(trace, state.interface.header) as writer:
        for _ in range(count):
            instruction = instructions[state.cursor % len(instructions)]
            state.cursor += 1
            start = time.perf_counter_ns()
            route = state.interface.resolve(instruction).route
            resolved = time.perf_counter_ns()
            writer.write(route)
            written = time.perf_counter_ns()
            timings = route.timings
            stages = (
                timings.parse_ns, timings.encode_ns, timings.retrieve_ns, timings.score_ns, timings.check_ns,
                timings.render_ns,
            )  # fmt: skip
            for name, value in zip(STAGES, stages, strict=True):
                samples[name].append(value)
            samples["other"].append(resolved - start - sum(stages))
            samples["trace_write"].append(written - resolved)
            samples["resolve"].append(resolved - start)
            samples["resolve+write"].append(written - start)
            routes.append(route)
            progress.update()
    return samples, routes


def rewrite(routes: Sequence[Route], header: RunHeader, path: Path, flush_every: int) -> tuple[list[int], int]:
    """Write `routes` to a fresh trace with `flush_every`; per-write nanoseconds and the closed file's size."""
    times: list[int] = []
    with TraceWriter(path, header, flush_every=flush_every) as writer:
        for route in routes:
            start = time.perf_counter_ns()
            writer.write(route)
            times.append(time.perf_counter_ns() - start)
    return times, path.stat().st_size


def empty_trace_bytes(header: RunHeader, path: Path) -> int:
    """Size of a trace with no routes: the fixed cost (MCAP framing, schemas, header, TraceEnd)."""
    TraceWriter(path, header, force=True).close()  # the same scratch name every round
    return path.stat().st_size


def run_round(state: _State, instructions: Sequence[str], workdir: Path, index: int, progress: tqdm[Any]) -> None:
    """One measured round of `state`'s variant, with its trace-size comparison."""
    slug = state.variant.name.replace("/", "_")
    trace = workdir / f"{slug}_round{index}.mcap"
    samples, routes = run_decisions(state, instructions, state.variant.decisions, trace, progress)
    state.rounds.append(samples)
    state.states.update(route.state for route in routes)
    empty = empty_trace_bytes(state.interface.header, workdir / f"{slug}_empty.mcap")
    size = trace.stat().st_size
    batched_times, batched_size = rewrite(
        routes, state.interface.header, workdir / f"{slug}_round{index}_batched.mcap", COMPARISON_FLUSH_EVERY
    )
    state.loadavg.append(round(os.getloadavg()[0], 2))
    state.traces.append(
        {
            "routes": len(routes),
            "empty_trace_bytes": empty,
            "flush_every_1": _sizes(size, empty, len(routes)),
            f"flush_every_{COMPARISON_FLUSH_EVERY}": {
                **_sizes(batched_size, empty, len(routes)),
                "write": percentiles(batched_times),
            },
        }
    )


def _sizes(size: int, empty: int, routes: int) -> dict[str, float | int]:
    # Marginal bytes leave out the ~30 kB of schemas every trace carries, which dominate short traces.
    return {"bytes": size, "bytes_per_route": size / routes, "marginal_bytes_per_route": (size - empty) / routes}


def time_render_hash(
    renderer: str, instructions: Sequence[str], warmup: int, rounds: int, count: int
) -> tuple[list[dict[str, float | int]], dict[str, float | int]]:
    """Rendering the Base prompt and hashing it, nothing else: per-round percentiles and pooled."""
    render = prompt_renderer(renderer)
    cursor = 0
    per_round: list[list[int]] = []
    for index in range(-1, rounds):
        times: list[int] = []
        for _ in range(warmup if index < 0 else count):
            instruction = instructions[cursor % len(instructions)]
            cursor += 1
            start = time.perf_counter_ns()
            sha256_text(render(instruction))
            times.append(time.perf_counter_ns() - start)
        if index >= 0:
            per_round.append(times)
    return [percentiles(times) for times in per_round], percentiles([t for times in per_round for t in times])


def build_variants(args: argparse.Namespace) -> list[tuple[Variant, TextEncoder | None]]:
    """The measured variants and the encoder each one gets (None: method=base loads none)."""
    model = MiniLMEncoder()
    cached = CachedEncoder(model)
    # The first pass: after it every instruction of the cycle is a memo hit.
    cached.encode([task.instruction for task in libero_tasks()])
    return [
        (Variant("town/strict", TownConfig(profile="strict"), "cached", args.decisions), cached),
        (Variant("town/paper", TownConfig(profile="paper"), "cached", args.decisions), cached),
        (Variant("town/strict uncached", TownConfig(profile="strict"), "uncached", args.uncached_decisions), model),
        (Variant("base", TownConfig(method="base"), "none", args.decisions), None),
    ]


def summarize(state: _State, cache: CachedEncoder | None, misses_before: int) -> dict[str, Any]:
    """A variant's JSON entry: configuration, route states, per-row percentiles, trace sizes."""
    variant = state.variant
    pooled = {row: [value for samples in state.rounds for value in samples[row]] for row in ROWS}
    entry: dict[str, Any] = {
        "name": variant.name,
        "method": variant.config.method,
        "profile": variant.config.profile,
        "renderer": variant.config.renderer,
        "encoder_mode": variant.encoder_mode,
        "decisions_per_round": variant.decisions,
        "states": dict(state.states),
        "rows": {
            row: {"rounds": [percentiles(samples[row]) for samples in state.rounds], "pooled": percentiles(pooled[row])}
            for row in ROWS
        },
        "traces": state.traces,
        "loadavg_after_round": state.loadavg,
    }
    if cache is not None:
        entry["encoder_cache"] = {"entries": len(cache), "misses_during_run": cache.misses - misses_before}
    return entry


def _us(ns: float) -> str:
    value = ns / 1000
    return f"{value:.2f}" if value < 10 else f"{value:.1f}" if value < 1000 else f"{value:,.0f}"


def print_table(report: dict[str, Any]) -> None:
    """The report as fixed-width text: one block per variant, then trace sizes and ratios."""
    rounds = report["protocol"]["rounds"]
    heads = [f"r{i + 1} {q}" for i in range(rounds) for q in ("p50", "p99")] + ["all p50", "all p99"]
    machine = report["machine"]
    print(
        f"TOWN latency, microseconds | {machine['cpu_count']} CPUs, torch {machine['versions']['torch']} "
        f"({machine['torch_threads']} threads), python {machine['python']}, load {machine['loadavg_at_start'][0]:.2f}"
    )
    for entry in report["variants"]:
        states = ", ".join(f"{k} {v}" for k, v in sorted(entry["states"].items()))
        print(
            f"\n{entry['name']} [{entry['renderer']}, encoder {entry['encoder_mode']}] "
            f"{rounds}x{entry['decisions_per_round']} decisions: {states}; "
            f"load after rounds {'/'.join(f'{x:.1f}' for x in entry['loadavg_after_round'])}"
        )
        print(f"  {'stage':<14}" + "".join(f"{h:>10}" for h in heads))
        for row, stats in entry["rows"].items():
            cells = [stats_[q] for stats_ in [*stats["rounds"], stats["pooled"]] for q in ("p50_ns", "p99_ns")]
            print(f"  {row:<14}" + "".join(f"{_us(c):>10}" for c in cells))
    print("\n(parse: ParseTask and admission; render: both prompts and their hashes; other: building the Route record)")
    direct_rounds, direct_pooled = report["baseline_render_hash"]["rounds"], report["baseline_render_hash"]["pooled"]
    cells = [s[q] for s in [*direct_rounds, direct_pooled] for q in ("p50_ns", "p99_ns")]
    print("\nrender Base prompt + sha256 only (no Route record)")
    print(f"  {'render+hash':<14}" + "".join(f"{_us(c):>10}" for c in cells))
    batched = f"flush_every_{COMPARISON_FLUSH_EVERY}"
    print(
        f"\ntrace bytes per route, mean of rounds (an empty trace is {_empty(report)} bytes; marginal excludes it);"
        " write time in microseconds, pooled (flush 1) or median of rounds (flush 100)"
    )
    print(
        f"  {'variant':<22}{'flush 1':>9}{'marginal':>10}{'write mean':>11}"
        f"{'flush 100':>11}{'marginal':>10}{'write p50':>10}{'write p99':>10}{'write mean':>11}"
    )
    for entry in report["variants"]:
        traces = entry["traces"]
        sizes = [
            np.mean([t[key][size] for t in traces])
            for key in ("flush_every_1", batched)
            for size in ("bytes_per_route", "marginal_bytes_per_route")
        ]
        write1 = entry["rows"]["trace_write"]["pooled"]["mean_ns"]
        write100 = [np.median([t[batched]["write"][q] for t in traces]) for q in ("p50_ns", "p99_ns", "mean_ns")]
        print(
            f"  {entry['name']:<22}{sizes[0]:>9.0f}{sizes[1]:>10.0f}{_us(write1):>11}{sizes[2]:>11.0f}{sizes[3]:>10.0f}"
            f"{_us(write100[0]):>10}{_us(write100[1]):>10}{_us(write100[2]):>11}"
        )
    print("\nratios of pooled end-to-end resolve p50")
    for name, value in report["ratios"].items():
        print(f"  {name:<52}{value:>10.2f}x")


def _empty(report: dict[str, Any]) -> int:
    return int(report["variants"][0]["traces"][0]["empty_trace_bytes"])


def ratios(entries: dict[str, dict[str, Any]], direct_p50: float) -> dict[str, float]:
    """Uncached/cached and town/base ratios of pooled resolve p50."""

    def p50(name: str, row: str = "resolve") -> float:
        return float(entries[name]["rows"][row]["pooled"]["p50_ns"])

    base = p50("base")
    return {
        "encoder: uncached / cached (town/strict)": p50("town/strict uncached") / p50("town/strict"),
        "encoder stage: uncached / cached (town/strict)": p50("town/strict uncached", "encode")
        / p50("town/strict", "encode"),
        "town/strict (cached) / base": p50("town/strict") / base,
        "town/paper (cached) / base": p50("town/paper") / base,
        "town/strict uncached / base": p50("town/strict uncached") / base,
        "town/strict (cached) / render+hash only": p50("town/strict") / direct_p50,
        "base / render+hash only": base / direct_p50,
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print the table, write the JSON report; returns the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--decisions", type=int, default=300, help="decisions per round (cached variants, base)")
    # Each uncached decision is a model forward: ~12 ms on 2 idle cores, up to 30x that when other
    # processes compete for the cores, so the full 300 could overrun the 3-minute budget.
    parser.add_argument("--uncached-decisions", type=int, default=100, help="decisions per round, uncached encoder")
    parser.add_argument("--warmup", type=int, default=50)
    parser.add_argument("--torch-threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--routing-instructions", type=int, default=300, help="distinct instructions, routing section")
    parser.add_argument("--routing-decisions", type=int, default=40, help="uncached decisions per round and variant")
    parser.add_argument("--burners", type=int, default=2, help="busy processes for the loaded measurement (0: skip)")
    parser.add_argument("--startup-repeat", type=int, default=3)
    parser.add_argument("--routing-only", action="store_true", help="only the routing section (issue 13)")
    parser.add_argument("--out", type=Path, default=Path("bench/out/latency.json"))
    args = parser.parse_args(argv)
    if min(args.rounds, args.decisions, args.uncached_decisions) < 1 or args.warmup < 0:
        parser.error("--rounds and the decision counts must be >= 1, --warmup >= 0")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    if args.torch_threads is not None:
        import torch

        torch.set_num_threads(args.torch_threads)
    started = time.perf_counter()
    import torch

    machine = {**machine_facts(("torch", "numpy")), "torch_threads": torch.get_num_threads()}
    print("latency: routing section (uncached, busy, route_all, start-up)", file=sys.stderr)
    routing = routing_speed.measure(args)
    if args.routing_only:
        routing_speed.print_report(routing)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"machine": machine, "routing": routing}, indent=1) + "\n", encoding="utf-8")
        print(f"\nreport: {args.out}")
        return 0
    if args.torch_threads is None:
        torch.set_num_threads(os.cpu_count() or 1)  # the protocol below keeps torch's own default
    instructions = [task.instruction for task in libero_tasks()]
    print("latency: loading MiniLM and building the interfaces", file=sys.stderr)
    built = build_variants(args)
    cache = next(encoder for _, encoder in built if isinstance(encoder, CachedEncoder))
    states = [_State(variant, TownInterface(variant.config, encoder=encoder)) for variant, encoder in built]
    misses_before = cache.misses
    total = sum(args.warmup + args.rounds * s.variant.decisions for s in states)
    with (
        tempfile.TemporaryDirectory(prefix="town-latency-") as tmp,
        tqdm(total=total, desc="decisions", file=sys.stderr, disable=None, mininterval=1.0) as progress,
    ):
        workdir = Path(tmp)
        for state in states:
            progress.set_postfix_str(f"warm-up {state.variant.name}")
            slug = state.variant.name.replace("/", "_")
            run_decisions(state, instructions, args.warmup, workdir / f"{slug}_warmup.mcap", progress)
        for index in range(1, args.rounds + 1):
            for state in states:
                progress.set_postfix_str(f"round {index} {state.variant.name}")
                run_round(state, instructions, workdir, index, progress)
    print("latency: render+hash baseline", file=sys.stderr)
    direct_rounds, direct_pooled = time_render_hash(
        states[-1].variant.config.renderer, instructions, args.warmup, args.rounds, args.decisions
    )
    entries = {
        s.variant.name: summarize(s, cache if s.variant.encoder_mode == "cached" else None, misses_before)
        for s in states
    }
    machine["loadavg_at_end"] = list(os.getloadavg())
    report: dict[str, Any] = {
        "protocol": {
            "warmup": args.warmup,
            "rounds": args.rounds,
            "decisions": args.decisions,
            "uncached_decisions": args.uncached_decisions,
            "instructions": len(instructions),
            "distinct_instructions": len(set(instructions)),
            "interleaved_rounds": True,
            "comparison_flush_every": COMPARISON_FLUSH_EVERY,
        },
        "machine": machine,
        "notes": list(NOTES),
        "variants": list(entries.values()),
        "baseline_render_hash": {"rounds": direct_rounds, "pooled": direct_pooled},
        "ratios": ratios(entries, float(direct_pooled["p50_ns"])),
        "routing": routing,
        "wall_seconds": round(time.perf_counter() - started, 1),
    }
    print_table(report)
    routing_speed.print_report(routing)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    print(f"\nreport: {args.out} ({report['wall_seconds']} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
