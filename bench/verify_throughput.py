"""Verifier throughput and peak memory on a 100,000-route trace set, against a plain jsonschema baseline.

    python bench/verify_throughput.py [--routes 100000] [--shards 4] [--paper-routes 20000] [--repeat 3]
        [--baseline-repeat 1] [--before DIR]
        [--out bench/out/verify_throughput.json] [--cache-dir bench/out/verify_throughput] [--regenerate]

Trace set: the 130 embedded LIBERO instructions are resolved once with a real `TownInterface`
(profile strict, and once more with profile paper), and the resolved Route records are written
again and again, with unique route and input ids, by the real `TraceWriter` (`flush_every=100`).
A file has one run header, so strict and paper routes never share a file: every strict
measurement uses the same `--routes` strict routes (strict alone authorizes 37 of the 130 and
rejects 93), and one extra file of `--paper-routes` paper routes shows the cost of the paper
profile, whose W1 findings are warnings. One more file holds `--routes` strict routes that are all
distinct (each copy's `label` is its own, which the always_on gate ignores): the verifier memoises
a route's findings by the bytes its checks read, and on this file the memo never hits. The files
are generated in a subprocess, cached under `--cache-dir` and reused while the parameters, the
package version and the sources of `schema/` and `town_core/` (code and embedded data) are unchanged.

Measurements, each in a fresh subprocess that reports its `ru_maxrss` (and, with worker
processes, `RUSAGE_CHILDREN`): (a) `verifier.scan.check_file` on one file holding every route;
(b) `verifier.cli.check_paths` (what `town-verify` runs) over the shards, `--jobs 1` and 2;
(c) a baseline: the same routes as JSON lines, each `json.loads`-ed and validated with
`jsonschema.Draft202012Validator(record_json_schema("route"))`; and `check_file` on files of
10k, 50k and all routes, to show that peak memory does not grow with the routes. With `--before DIR`
(a tree of the code before a change, e.g. `git archive HEAD | tar -x -C DIR`), (a) and the distinct
file are also measured with that code, interleaved with the rest, and the ratios to it reported.
Prints a table and writes the figures as JSON; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Sequence
from importlib.metadata import version
from pathlib import Path
from typing import Any

from common import DISTRIBUTION, cpu_seconds, machine_facts, sources_digest

# No project imports at module level: the measuring parent must stay small (a child's ru_maxrss
# starts at its parent's peak RSS when it is forked, exec or not), and `--jobs 2` spawns pool
# workers that re-import this module as __mp_main__. Workers import what they measure.
ROOT = Path(__file__).resolve().parent.parent
# Sources whose change can change the generated files (schema, interface, embedded data).
SOURCES = ("schema", "town_core")
# Chunk flush interval of every generated file (the writer's default, 1, is crash-safe per route).
FLUSH_EVERY = 100
# Extra files for the memory-versus-routes series (the full --routes file is the last point).
MEMORY_SIZES = (10_000, 50_000)
# Bump when the generated files change for a reason the cache key cannot see.
GENERATOR_VERSION = 2
PROGRESS_EVERY = 20_000
MIB = 1024  # ru_maxrss is in KiB on Linux
NOTES = (
    "Each measurement runs in a fresh `python bench/verify_throughput.py --worker` subprocess; seconds are"
    " perf_counter around the measured call only (interpreter start and imports excluded; for --jobs 2 the"
    " pool's spawn of its workers, which import the verifier, is included).",
    "peak_rss_kib is ru_maxrss of the measuring process (RUSAGE_SELF); children_peak_rss_kib is RUSAGE_CHILDREN,"
    " the largest terminated and waited-for child: a pool worker for --jobs 2. rss_before_kib is ru_maxrss just"
    " before the measured call, after imports. vm_hwm_kib is /proc/self/status VmHWM, the peak of the process's"
    " own address space.",
    "On Linux a child's ru_maxrss starts at its parent's RSS when forked, even across exec; the parent here imports"
    " nothing of the project (parent_peak_rss_kib) and generates the traces in a subprocess, so RUSAGE_SELF and"
    " VmHWM agree. Pool workers are spawned by the measuring process after it imported the verifier, so their"
    " ru_maxrss is at least that process's RSS at the time.",
    "cpu_seconds is user+sys CPU time over the measured call, of the measuring process and of its waited-for"
    " children (the --jobs 2 pool workers): with other processes on the cores, wall time can exceed it.",
    "The routes repeat 130 resolved decisions with fresh ids, so zstd compresses the MCAP files far better than"
    " real traces with varied instructions; per-route decoding, validation and checks cost the same.",
    "The baseline checks only what the JSON Schema states (types, required fields, patterns), i.e. part of S1;"
    " the verifier also checks H1, I1, I3, C1, C2, C3, W1, seq continuity and the trace_end counts.",
)


# ---------------------------------------------------------------------------------------------
# Machine facts and the subprocess protocol
# ---------------------------------------------------------------------------------------------


def vm_hwm() -> int | None:
    """This process's own peak RSS in KiB (/proc VmHWM: its address space only, nothing inherited)."""
    try:
        with open("/proc/self/status", encoding="ascii") as handle:
            for line in handle:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return None


def _maxrss() -> tuple[int, int]:
    return (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)


def worker(spec: dict[str, Any]) -> dict[str, Any]:
    """One measurement in this (fresh) process; returns its figures, printed as JSON on stdout."""
    kind = spec["kind"]
    if kind == "generate":
        return generate(Path(spec["cache"]), spec["key"], spec["names"], spec["routes"], spec["shards"],
                        spec["paper_routes"])  # fmt: skip
    if kind == "jsonschema":
        return _worker_jsonschema(spec["path"])
    from verifier.cli import check_paths
    from verifier.results import overall_exit
    from verifier.scan import check_file

    before, cpu = _maxrss(), cpu_seconds()
    start = time.perf_counter()
    if kind == "check_file":
        reports = [check_file(spec["paths"][0])]
    else:
        reports = list(check_paths([Path(p) for p in spec["paths"]], spec["jobs"]))
    seconds = time.perf_counter() - start
    after, cpu = _maxrss(), cpu_seconds() - cpu
    violations = sum(t.violations for r in reports for t in r.tallies.values())
    warnings = sum(t.warnings for r in reports for t in r.tallies.values())
    return {
        "seconds": seconds,
        "cpu_seconds": cpu,
        "routes": sum(r.routes for r in reports),
        "files": len(reports),
        "exit_code": overall_exit(reports),
        "violations": violations,
        "warnings": warnings,
        "rss_before_kib": before[0],
        "peak_rss_kib": after[0],
        "vm_hwm_kib": vm_hwm(),
        "children_peak_rss_kib": after[1],
    }


def _worker_jsonschema(path: str) -> dict[str, Any]:
    import jsonschema
    from jsonschema.validators import validator_for

    from schema.export import record_json_schema

    schema = record_json_schema("route")
    cls = validator_for(schema)
    if cls is not jsonschema.Draft202012Validator:
        raise SystemExit(f"route schema declares {schema.get('$schema')}, not draft 2020-12")
    cls.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    before, cpu = _maxrss(), cpu_seconds()
    start = time.perf_counter()
    routes = invalid = 0
    with open(path, encoding="utf-8") as handle:
        for line in handle:
            try:
                validator.validate(json.loads(line))
            except jsonschema.ValidationError:
                invalid += 1
            routes += 1
            if routes % PROGRESS_EVERY == 0:
                print(f"  baseline: {routes:,} lines validated", file=sys.stderr, flush=True)
    seconds = time.perf_counter() - start
    after, cpu = _maxrss(), cpu_seconds() - cpu
    return {
        "seconds": seconds,
        "cpu_seconds": cpu,
        "routes": routes,
        "invalid": invalid,
        "schema_dialect": schema["$schema"],
        "validator": cls.__name__,
        "rss_before_kib": before[0],
        "peak_rss_kib": after[0],
        "vm_hwm_kib": vm_hwm(),
        "children_peak_rss_kib": after[1],
    }


def in_subprocess(spec: dict[str, Any], tree: Path | None = None) -> dict[str, Any]:
    """`worker(spec)` in a fresh interpreter (stderr passes through); what it printed last, as JSON.

    With `tree`, the worker is that tree's own copy of this script, importing that tree's code first.
    """
    script, env = Path(__file__).resolve(), None
    if tree is not None:
        script = tree / "bench" / "verify_throughput.py"
        env = {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run(
        [sys.executable, str(script), "--worker", json.dumps(spec)],
        stdout=subprocess.PIPE,
        text=True,
        check=True,
        env=env,
        cwd=tree,
    )
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def measure(spec: dict[str, Any]) -> dict[str, Any]:
    """One measurement in a fresh interpreter: its figures, the subprocess's wall time, the load before."""
    load = os.getloadavg()[0]
    parent = _maxrss()[0]
    start = time.perf_counter()
    tree = spec.get("tree")
    result = in_subprocess({k: v for k, v in spec.items() if k != "tree"}, Path(tree) if tree else None)
    result["process_seconds"] = time.perf_counter() - start
    result["parent_peak_rss_kib"] = parent
    result["routes_per_second"] = result["routes"] / result["seconds"]
    result["loadavg_before"] = round(load, 2)
    return result


# ---------------------------------------------------------------------------------------------
# The trace set
# ---------------------------------------------------------------------------------------------


def cache_key(args: argparse.Namespace) -> dict[str, Any]:
    """What the cached files depend on; a mismatch regenerates them."""
    return {
        "generator": GENERATOR_VERSION,
        "routes": args.routes,
        "shards": args.shards,
        "paper_routes": args.paper_routes,
        "distinct": True,
        "memory_sizes": memory_sizes(args.routes),
        "flush_every": FLUSH_EVERY,
        "town": version(DISTRIBUTION),
        "sources_sha256": sources_digest(SOURCES),
    }


def memory_sizes(routes: int) -> list[int]:
    """Route counts of the memory series: the extra sizes below --routes, then --routes itself."""
    return [n for n in MEMORY_SIZES if n < routes] + [routes]


def file_names(args: argparse.Namespace) -> dict[str, Any]:
    """Names (relative to the cache folder) of every generated file."""
    return {
        "all": f"strict-all-{args.routes}.mcap",
        "jsonl": f"strict-all-{args.routes}.jsonl",
        "shards": [f"strict-shard-{k}-of-{args.shards}.mcap" for k in range(args.shards)],
        "memory": {str(n): f"strict-{n}.mcap" for n in memory_sizes(args.routes)[:-1]},
        "paper": f"paper-{args.paper_routes}.mcap",
        "distinct": f"strict-distinct-{args.routes}.mcap",
    }


def _all_files(names: dict[str, Any]) -> list[str]:
    return [names["all"], names["jsonl"], *names["shards"], *names["memory"].values(), names["paper"],
            names["distinct"]]  # fmt: skip


def load_cache(cache: Path, key: dict[str, Any], names: dict[str, Any]) -> dict[str, Any] | None:
    """The cache manifest if it matches `key` and every file it lists is there with its size."""
    try:
        manifest: dict[str, Any] = json.loads((cache / "cache.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if manifest.get("key") != key:
        return None
    sizes = manifest.get("bytes", {})
    for name in _all_files(names):
        path = cache / name
        if not path.is_file() or path.stat().st_size != sizes.get(name):
            return None
    return manifest


def generate(cache: Path, key: dict[str, Any], names: dict[str, Any], n_routes: int, n_shards: int,
             n_paper: int) -> dict[str, Any]:  # fmt: skip
    """Resolve the LIBERO instructions, write every file, then the manifest (last: a killed run leaves no cache)."""
    from tqdm import tqdm

    from schema.io import TraceWriter
    from town_core.config import TownConfig
    from town_core.interface import TownInterface
    from town_core.libero import libero_tasks

    cache.mkdir(parents=True, exist_ok=True)
    (cache / "cache.json").unlink(missing_ok=True)
    # The trace writer refuses to overwrite a file: clear the traces an earlier (or killed) run left.
    for name in (names["all"], *names["shards"], *names["memory"].values(), names["paper"], names["distinct"]):
        (cache / name).unlink(missing_ok=True)
    started = time.perf_counter()
    print("verify_throughput: resolving the 130 LIBERO instructions (strict, paper)", file=sys.stderr)
    tasks = libero_tasks()
    strict = TownInterface(TownConfig(profile="strict"))
    paper = TownInterface(TownConfig(profile="paper"), encoder=strict.encoder)
    runs = {}
    for name, interface in (("strict", strict), ("paper", paper)):
        routes = [interface.resolve(t.instruction, input_id=f"{t.suite}/{t.task}").route for t in tasks]
        # The files hold copies of these routes, numbered as the interface numbers its own (`<run id>-<n>`).
        runs[name] = (interface.header, routes)
    resolve_seconds = time.perf_counter() - started
    total = 3 * n_routes + sum(memory_sizes(n_routes)[:-1]) + n_paper

    def copy(routes: Sequence[Any], run_id: str, i: int) -> Any:
        base = routes[i % len(routes)]
        return base.model_copy(update={"route_id": f"{run_id}-{i + 1:06d}", "input_id": f"{base.input_id}#{i:07d}"})

    write_started = time.perf_counter()
    header, routes = runs["strict"]
    with tqdm(total=total, desc="writing routes", unit="route", file=sys.stderr, disable=None, mininterval=1) as bar:
        # The one file holding every route, and the same stamped routes as JSON lines, written once.
        with (
            TraceWriter(cache / names["all"], header, flush_every=FLUSH_EVERY) as writer,
            open(cache / names["jsonl"], "w", encoding="utf-8") as jsonl,
        ):
            for i in range(n_routes):
                jsonl.write(writer.write(copy(routes, header.run_id, i)).model_dump_json() + "\n")
                bar.update()
        bounds = [n_routes * k // n_shards for k in range(n_shards + 1)]
        for k, name in enumerate(names["shards"]):
            shard_header = header.model_copy(update={"shard": k, "first_route": bounds[k] + 1})
            with TraceWriter(cache / name, shard_header, flush_every=FLUSH_EVERY) as writer:
                for i in range(bounds[k], bounds[k + 1]):
                    writer.write(copy(routes, header.run_id, i))
                    bar.update()
        for count, name in names["memory"].items():
            with TraceWriter(cache / name, header, flush_every=FLUSH_EVERY) as writer:
                for i in range(int(count)):
                    writer.write(copy(routes, header.run_id, i))
                    bar.update()
        # Every route distinct in its checked bytes (its own label, which the always_on gate ignores).
        assert header.admission.gate == "always_on"
        with TraceWriter(cache / names["distinct"], header, flush_every=FLUSH_EVERY) as writer:
            for i in range(n_routes):
                writer.write(copy(routes, header.run_id, i).model_copy(update={"label": f"distinct-{i:07d}"}))
                bar.update()
        paper_header, paper_routes = runs["paper"]
        with TraceWriter(cache / names["paper"], paper_header, flush_every=FLUSH_EVERY) as writer:
            for i in range(n_paper):
                writer.write(copy(paper_routes, paper_header.run_id, i))
                bar.update()

    def states(routes: Sequence[Any], count: int) -> dict[str, int]:
        per_cycle = Counter(r.state for r in routes)
        full, rest = divmod(count, len(routes))
        tally = Counter({s: n * full for s, n in per_cycle.items()}) + Counter(r.state for r in routes[:rest])
        return dict(sorted(tally.items()))

    manifest = {
        "key": key,
        "names": names,
        "bytes": {name: (cache / name).stat().st_size for name in _all_files(names)},
        "instructions": len(tasks),
        "distinct_instructions": len({t.instruction for t in tasks}),
        "states": {"strict": states(routes, n_routes), "paper": states(paper_routes, n_paper)},
        "per_cycle_states": {name: dict(Counter(r.state for r in rs[1])) for name, rs in runs.items()},
        "resolve_seconds": round(resolve_seconds, 1),
        "write_seconds": round(time.perf_counter() - write_started, 1),
        "routes_written": total,
    }
    (cache / "cache.json").write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    return manifest


# ---------------------------------------------------------------------------------------------
# Measuring and reporting
# ---------------------------------------------------------------------------------------------


def run_once(label: str, spec: dict[str, Any], step: list[int]) -> dict[str, Any]:
    """One measurement, with its progress lines on stderr."""
    step[0] += 1
    print(f"verify_throughput: [{step[0]}/{step[1]}] {label}", file=sys.stderr, flush=True)
    result = measure(spec)
    print(
        f"verify_throughput:   {result['routes']:,} routes in {result['seconds']:.1f} s,"
        f" {result['routes_per_second']:,.0f} routes/s, peak RSS {result['peak_rss_kib'] / MIB:.1f} MiB",
        file=sys.stderr,
        flush=True,
    )
    return result


def summary(label: str, runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Runs of one measurement: the median run's figures, every run's rate and load, the worst peak RSS."""
    rates = [r["routes_per_second"] for r in runs]
    median = sorted(runs, key=lambda r: r["routes_per_second"])[(len(runs) - 1) // 2]
    worst = {name: max(r[name] or 0 for r in runs) for name in ("peak_rss_kib", "vm_hwm_kib", "children_peak_rss_kib")}
    return {
        "label": label,
        **median,
        **worst,
        "runs": len(runs),
        "routes_per_second_runs": rates,
        "routes_per_second_median": float(statistics.median(rates)),
        "loadavg_before_runs": [r["loadavg_before"] for r in runs],
    }


def _mib(kib: int | None) -> str:
    return f"{kib / MIB:.1f}" if kib else "-"


def print_table(report: dict[str, Any]) -> None:
    """The report as fixed-width text."""
    m, trace, protocol = report["machine"], report["trace_set"], report["protocol"]
    print(
        f"town-verify throughput | {m['cpu_count']} CPUs (affinity {m['cpu_affinity']}), {m['platform']},"
        f" python {m['python']}, load {m['loadavg_at_start'][0]:.2f} -> {m['loadavg_at_end'][0]:.2f}"
    )
    states = ", ".join(f"{k} {v:,}" for k, v in trace["states"]["strict"].items())
    paper = ", ".join(f"{k} {v:,}" for k, v in trace["states"]["paper"].items())
    names = trace["names"]
    mb = {name: size / 1e6 for name, size in trace["bytes"].items()}
    shard_mb = sum(mb[s] for s in names["shards"])
    made = (
        "reused from the cache"
        if protocol["cached_trace_set"]
        else f"generated in {protocol['generation_seconds']:.0f} s"
    )
    print(
        f"trace set: {protocol['routes']:,} strict routes ({states}), the {trace['instructions']} LIBERO"
        f" instructions resolved once and rewritten with fresh ids; flush_every={protocol['flush_every']}"
    )
    print(
        f"  one file {mb[names['all']]:.1f} MB, {len(names['shards'])} shards {shard_mb:.1f} MB, JSON lines"
        f" {mb[names['jsonl']]:.1f} MB; paper file: {protocol['paper_routes']:,} routes ({paper}),"
        f" {mb[names['paper']]:.1f} MB; every route distinct: {mb[names['distinct']]:.1f} MB; {made}"
    )
    print(
        f"\n{'measurement':<42}{'routes':>9}{'runs':>5}{'seconds':>8}{'cpu s':>7}{'routes/s':>9}{'min-max':>14}"
        f"{'maxrss':>7}{'HWM':>6}{'workers':>8}{'load':>5}{'exit':>5}  findings"
    )
    for row in report["measurements"]:
        if "invalid" in row:
            findings = f"{row['invalid']} invalid lines"
        else:
            findings = f"{row['violations']} violations, {row['warnings']:,} warnings"
        rates = row["routes_per_second_runs"]
        spread = f"{min(rates):,.0f}-{max(rates):,.0f}" if len(rates) > 1 else ""
        load = statistics.mean(row["loadavg_before_runs"])
        print(
            f"{row['label']:<42}{row['routes']:>9,}{row['runs']:>5}{row['seconds']:>8.1f}{row['cpu_seconds']:>7.1f}"
            f"{row['routes_per_second_median']:>9,.0f}{spread:>14}{_mib(row['peak_rss_kib']):>7}"
            f"{_mib(row['vm_hwm_kib']):>6}{_mib(row['children_peak_rss_kib']):>8}{load:>5.1f}"
            f"{row.get('exit_code', '-')!s:>5}  {findings}"
        )
    print(
        "(routes/s: median of the runs; seconds (wall) and cpu s (user+sys, pool workers included): of the median\n"
        " run. MiB: maxrss is ru_maxrss RUSAGE_SELF of the measuring process, HWM its /proc VmHWM, workers\n"
        " RUSAGE_CHILDREN: the largest --jobs 2 pool worker; worst of the runs. load: mean 1-minute load average\n"
        " before the runs)"
    )
    print("\npeak memory against routes: check_file, one file, one process")
    print(f"  {'routes':>9}{'maxrss MiB':>12}{'HWM MiB':>9}{'before call':>13}{'routes/s':>10}")
    for row in report["memory_vs_routes"]:
        print(
            f"  {row['routes']:>9,}{_mib(row['peak_rss_kib']):>12}{_mib(row['vm_hwm_kib']):>9}"
            f"{_mib(row['rss_before_kib']):>13}{row['routes_per_second_median']:>10,.0f}"
        )
    print("\nratios of routes/s")
    for name, value in report["ratios"].items():
        print(f"  {name:<46}{value:>8.2f}x")


def main(argv: list[str] | None = None) -> int:
    """Generate (or reuse) the trace set, run every measurement, print the table, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--routes", type=int, default=100_000, help="routes in the strict trace set")
    parser.add_argument("--shards", type=int, default=4, help="shard files the strict routes are split into")
    parser.add_argument("--paper-routes", type=int, default=20_000, help="routes of the separate paper file")
    parser.add_argument("--repeat", type=int, default=3, help="interleaved runs of (a) and (b); the median is shown")
    parser.add_argument("--baseline-repeat", type=int, default=1, help="runs of the baseline (c), ~2.5 min each")
    parser.add_argument("--out", type=Path, default=Path("bench/out/verify_throughput.json"))
    parser.add_argument("--cache-dir", type=Path, default=Path("bench/out/verify_throughput"))
    parser.add_argument("--regenerate", action="store_true", help="rewrite the trace set even if it is cached")
    parser.add_argument("--before", type=Path, help="a tree of the code before a change, measured beside it")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker is not None:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    counts = (args.routes, args.shards, args.paper_routes, args.repeat, args.baseline_repeat)
    if min(counts) < 1 or args.shards > args.routes:
        parser.error("--routes, --shards, --paper-routes and the repeats must be >= 1, and --shards <= --routes")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    started = time.perf_counter()
    machine = machine_facts(("mcap", "pydantic", "zstandard", "jsonschema"))
    cache, key, names = args.cache_dir.resolve(), cache_key(args), file_names(args)
    manifest = None if args.regenerate else load_cache(cache, key, names)
    cached = manifest is not None
    if manifest is None:
        # In a subprocess: the interface (torch, MiniLM) must not inflate the parent's RSS.
        spec = {"kind": "generate", "cache": str(cache), "key": key, "names": names}
        manifest = in_subprocess(
            {**spec, "routes": args.routes, "shards": args.shards, "paper_routes": args.paper_routes}
        )
    else:
        print(f"verify_throughput: reusing the cached trace set in {cache}", file=sys.stderr)
    generation_seconds = time.perf_counter() - started

    shards = [str(cache / s) for s in names["shards"]]
    sizes = memory_sizes(args.routes)
    one_file = {"kind": "check_file", "paths": [str(cache / names["all"])]}
    distinct = {"kind": "check_file", "paths": [str(cache / names["distinct"])]}
    before = str(args.before.resolve()) if args.before else None
    timed = [
        ("(a) check_file, one file, 1 process", one_file),
        ("(a') check_file, every route distinct", distinct),
        (f"(b) check_paths, {args.shards} shards, --jobs 1", {"kind": "check_paths", "paths": shards, "jobs": 1}),
        (f"(b) check_paths, {args.shards} shards, --jobs 2", {"kind": "check_paths", "paths": shards, "jobs": 2}),
        *(
            [
                ("(a) before the change", {**one_file, "tree": before}),
                ("(a') before the change", {**distinct, "tree": before}),
            ]
            if before
            else []
        ),  # fmt: skip
        ("(c) baseline: JSON lines + jsonschema", {"kind": "jsonschema", "path": str(cache / names["jsonl"])}),
    ]
    once = [
        (
            f"paper: check_file, {args.paper_routes:,} routes",
            {"kind": "check_file", "paths": [str(cache / names["paper"])]},
        ),
        *[
            (
                f"memory: check_file, {n:,} routes",
                {"kind": "check_file", "paths": [str(cache / names["memory"][str(n)])]},
            )
            for n in sizes[:-1]
        ],
    ]
    verifier, baseline = timed[:-1], timed[-1]
    step = [0, args.repeat * len(verifier) + args.baseline_repeat + len(once)]
    # Rounds interleave (a), (b) --jobs 1 and --jobs 2, so that a change in machine load hits each alike.
    runs: dict[str, list[dict[str, Any]]] = {label: [] for label, _ in timed}
    for _ in range(args.repeat):
        for label, spec in verifier:
            runs[label].append(run_once(label, spec, step))
    runs[baseline[0]] = [run_once(*baseline, step) for _ in range(args.baseline_repeat)]
    rows = [summary(label, runs[label]) for label, _ in timed]
    paper, *memory_rows = [summary(label, [run_once(label, spec, step)]) for label, spec in once]
    rows.append(paper)
    memory_rows.append({**rows[0], "label": f"memory: check_file, {args.routes:,} routes (= (a))"})
    rate = {row["label"]: row["routes_per_second_median"] for row in rows}
    a, a_distinct = rate["(a) check_file, one file, 1 process"], rate["(a') check_file, every route distinct"]
    b1 = rate[f"(b) check_paths, {args.shards} shards, --jobs 1"]
    b2 = rate[f"(b) check_paths, {args.shards} shards, --jobs 2"]
    c = rate["(c) baseline: JSON lines + jsonschema"]
    before_ratios = (
        {"(a) / (a) before the change": a / rate["(a) before the change"],
         "(a') / (a') before the change": a_distinct / rate["(a') before the change"]}
        if before else {}
    )  # fmt: skip
    machine["loadavg_at_end"] = list(os.getloadavg())
    report: dict[str, Any] = {
        "protocol": {
            "routes": args.routes,
            "shards": args.shards,
            "paper_routes": args.paper_routes,
            "repeat": args.repeat,
            "baseline_repeat": args.baseline_repeat,
            "flush_every": FLUSH_EVERY,
            "cached_trace_set": cached,
            "before_tree": before,
            "generation_seconds": round(generation_seconds, 1),
        },
        "machine": machine,
        "notes": list(NOTES),
        "trace_set": {**manifest, "cache_dir": str(cache)},
        "measurements": rows,
        "memory_vs_routes": memory_rows,
        "ratios": {
            "(a) check_file / (c) baseline": a / c,
            "(a') every route distinct / (c) baseline": a_distinct / c,
            "(b) --jobs 1 / (c) baseline": b1 / c,
            "(b) --jobs 2 / (c) baseline": b2 / c,
            "(b) --jobs 2 / --jobs 1": b2 / b1,
            "paper check_file / strict check_file (a)": paper["routes_per_second_median"] / a,
            **before_ratios,
        },
        "wall_seconds": round(time.perf_counter() - started, 1),
    }
    print_table(report)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    print(f"\nreport: {args.out} ({report['wall_seconds']} s)")
    # The generated set is clean: a finding means the figures timed something else than intended.
    bad = [row["label"] for row in [*rows, *memory_rows] if row.get("exit_code", 0) or row.get("invalid", 0)]
    for label in bad:
        print(f"verify_throughput: {label}: the clean trace set did not pass", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
