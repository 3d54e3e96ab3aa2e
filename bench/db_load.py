"""`town db build` on the same traces in one run: the build before (a baseline source tree) and now.

    python bench/db_load.py [--routes 20000] [--shards 4] [--states-per-cell 30] [--steps 5] [--repeat 3]
        [--writers 2] [--out bench/out/db_load.json] [--cache-dir bench/out/db_load] [--regenerate]
        [--baseline-rev 6dfed4c] [--no-variants]

Trace set: the 130 embedded LIBERO instructions are resolved once with a real `TownInterface` per
configuration (town/strict, town/paper, reranked/paper, base), and the resolved Route records are
written again and again with fresh route and input ids by the real `TraceWriter(flush_every=1000)`:
`--routes` routes in `--shards` files (shard k runs configuration k mod 4 of town/strict,
town/paper, reranked/paper, town/strict), plus one episode trace per method (base, reranked/paper,
town/strict) over 28 cells (4 LIBERO suites x 7 LIBERO-Plus axes) with `--states-per-cell`
initial states shared by the three methods: each episode is a route, `--steps` steps and an
Episode record with a seeded outcome. The files are written by `--writers` processes, cached
under `--cache-dir` and reused while the parameters and the sources of `schema/` and `town_core/`
are unchanged.

`town db build` verifies every file (`verifier.scan.check_file`) and loads it. Each measurement
runs in a fresh subprocess, and the rounds interleave them (`--repeat` rounds, medians shown):

- `verify`: `check_file` on every file, nothing else (verification alone).
- `records`: the load from validated records (`db_load.FROM_MESSAGES = False`, DuckDB's default
  settings, every row built in Python and appended), with the verifier's reports already made
  (`check_file` replaced by a lookup): the load of the first version, for scale.
- `build` before: `verifier.db.build` from `--baseline-rev` (`git archive` of schema/, town_core/
  and verifier/ into the cache, on PYTHONPATH): there, verification is its own pass, then the
  load walks the file again and reads every route message through `read_json`. Empty
  `--baseline-rev`: no baseline rows.
- `build` now: `verifier.db.build` as `town db build` runs it, `--jobs 1` and `--jobs 2`, then the
  incremental rebuild that skips every file; and (unless `--no-variants`) `--jobs 1` with one
  DuckDB setting changed from `db_load.LOAD_SETTINGS` per row (`VARIANTS`).
- `duckdb`: DuckDB alone, the baseline's own SQL: the route shards' messages written as NDJSON
  beforehand (not timed), then `read_json` into a temporary table, `unnest`, one transaction per
  file, the same settings, tables and keys, into a new database (the ceiling of the baseline).
- `walk`: `schema.container.Container(path).messages()` over every file and nothing else: what
  the baseline's second pass cost before its SQL.

Then, once, on the message path's database: `export_parquet` and the latency of `SELECT * FROM
<view>` for each view. Prints Markdown tables and writes the figures as JSON (every measurement
with the 1-minute load average before and after it); progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path
from typing import Any

from common import DISTRIBUTION, cpu_seconds, machine_facts, sources_digest

# No project imports at module level: the parent stays small, and `--jobs 2` builds spawn pool
# workers that re-import this module as __mp_main__.
ROOT = Path(__file__).resolve().parent.parent
SOURCES = ("schema", "town_core")
FLUSH_EVERY = 1000
GENERATOR_VERSION = 1
# (method, profile) of the route shards, by shard index modulo its length.
SHARD_CONFIGS = (("town", "strict"), ("town", "paper"), ("reranked", "paper"), ("town", "strict"))
# Episode arms: (method, profile) and the success probability of an episode before the axis effect.
EPISODE_ARMS = (("base", "strict", 0.55), ("reranked", "paper", 0.58), ("town", "strict", 0.62))
SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
AXES = ("camera", "robot", "language", "light", "background", "noise", "layout")
AXIS_EFFECT = {"camera": -0.2, "robot": -0.15, "language": -0.05, "light": 0.0, "background": -0.02,
               "noise": -0.1, "layout": -0.08}  # fmt: skip
# The records path (the first version's load): the module settings of verifier.db it runs with.
RECORDS = {"FROM_MESSAGES": False, "LOAD_SETTINGS": {}}
# The commit before the one-pass load (issue 13, goal 4): the baseline build.
BASELINE_REV = "6dfed4c"
# One DuckDB setting changed from db_load.LOAD_SETTINGS per variant row of the build now;
# `templates=0`: db_messages.TEMPLATES = 0, every route message read whole (as distinct decisions are).
VARIANTS = {
    "no_templates": {"templates": "0"},
    "threads_2": {"threads": "2"},
    "insertion_order_off": {"preserve_insertion_order": "false"},
    "fsync_none": {"fsync_mode": "none"},
    "checkpoint_each_file": {"checkpoint_threshold": "1KiB", "auto_checkpoint_skip_wal_threshold": "0"},
}
NOTES = (
    "seconds are perf_counter around the measured call only, in a fresh subprocess per measurement; cpu_seconds is"
    " that process's user+sys time over the same span (DuckDB's threads included) plus that of waited-for children"
    " (the --jobs pool workers).",
    "routes_per_cpu_second is what a process with a core of its own would do: on 2 cores shared with other work"
    " (load above 2), wall seconds include waiting for a core.",
    "rows counts every row added to every table (runs, routes, candidates, checks, episodes, steps, loaded_files).",
    "db_bytes is the database file (plus any WAL) after build's closing CHECKPOINT.",
    "The routes repeat 130 resolved decisions per configuration with fresh ids, so DuckDB's dictionary and FSST"
    " compression shrink the string columns far more than on real, varied traces; parsing and inserting a route"
    " cost the same.",
    "View latency: a fresh read-only connection, then `SELECT * FROM <view>` fetched in full; the first of the"
    " runs is included in the median.",
)


def in_subprocess(spec: dict[str, Any], tree: str | None = None) -> dict[str, Any]:
    """`worker(spec)` in a fresh interpreter (stderr passes through), importing the project from
    `tree` if given (else this checkout); the JSON it printed last."""
    load = os.getloadavg()[0]
    env = {**os.environ, "PYTHONPATH": tree} if tree else None
    done = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(spec)],
                          stdout=subprocess.PIPE, text=True, check=True, env=env)  # fmt: skip
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    result["loadavg_before"] = round(load, 2)
    result["loadavg_after"] = round(os.getloadavg()[0], 2)
    return result


def worker(spec: dict[str, Any]) -> dict[str, Any]:
    """One step in this (fresh) process."""
    kind = spec["kind"]
    if kind == "resolve":
        return resolve_templates(Path(spec["templates"]))
    if kind == "write":
        return write_files(Path(spec["templates"]), spec["files"])
    if kind == "verify":
        return measure_verify(spec["paths"])
    if kind == "records":
        return measure_records(spec["paths"], Path(spec["db"]))
    if kind == "duckdb":
        return measure_duckdb(spec["paths"], Path(spec["db"]))
    if kind == "walk":
        return measure_walk(spec["paths"])
    if kind == "build":
        return measure_build(spec["paths"], Path(spec["db"]), spec["jobs"], spec.get("settings", {}))
    if kind == "views":
        return measure_views(Path(spec["db"]), spec["repeat"])
    if kind == "export":
        return measure_export(Path(spec["db"]), Path(spec["dir"]))
    raise SystemExit(f"unknown worker kind {kind!r}")


# ---------------------------------------------------------------------------------------------
# The trace set
# ---------------------------------------------------------------------------------------------


def cache_key(args: argparse.Namespace) -> dict[str, Any]:
    """What the cached files depend on; a mismatch regenerates them."""
    return {"generator": GENERATOR_VERSION, "routes": args.routes, "shards": args.shards,
            "states_per_cell": args.states_per_cell, "steps": args.steps, "flush_every": FLUSH_EVERY,
            "town": version(DISTRIBUTION), "sources_sha256": sources_digest(SOURCES)}  # fmt: skip


def plan(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Every file to write: route shards, then one episode trace per arm."""
    files: list[dict[str, Any]] = []
    bounds = [args.routes * k // args.shards for k in range(args.shards + 1)]
    shard_of: dict[tuple[str, str], int] = {}
    for k in range(args.shards):
        method, profile = SHARD_CONFIGS[k % len(SHARD_CONFIGS)]
        shard = shard_of[(method, profile)] = shard_of.get((method, profile), -1) + 1
        files.append({"name": f"routes-{k}-of-{args.shards}.mcap", "kind": "routes", "method": method,
                      "profile": profile, "shard": shard, "start": bounds[k], "stop": bounds[k + 1]})  # fmt: skip
    for method, profile, p in EPISODE_ARMS:
        files.append({"name": f"episodes-{method}.mcap", "kind": "episodes", "method": method, "profile": profile,
                      "success": p, "states_per_cell": args.states_per_cell, "steps": args.steps})  # fmt: skip
    return files


def resolve_templates(path: Path) -> dict[str, Any]:
    """Resolve the 130 LIBERO instructions with each configuration; save headers and routes as JSON."""
    from town_core.config import TownConfig
    from town_core.interface import TownInterface
    from town_core.libero import libero_tasks

    started = time.perf_counter()
    tasks = libero_tasks()
    configs = sorted(set(SHARD_CONFIGS) | {(m, p) for m, p, _ in EPISODE_ARMS})
    encoder = None
    out: dict[str, Any] = {}
    for method, profile in configs:
        interface = TownInterface(TownConfig(method=method, profile=profile), encoder=encoder,
                                  run_id=f"bench-{method}-{profile}")  # fmt: skip
        if encoder is None:
            encoder = interface.encoder
        routes = [interface.resolve(t.instruction, input_id=f"{t.suite}/{t.task}").route for t in tasks]
        out[f"{method}/{profile}"] = {
            "header": interface.header.model_dump(mode="json"),
            "routes": [r.model_dump(mode="json") for r in routes],
            "states": {s: sum(r.state == s for r in routes) for s in ("bypass", "rejected", "authorized")},
        }
    path.write_text(json.dumps(out), encoding="utf-8")
    return {"seconds": time.perf_counter() - started, "configs": {k: v["states"] for k, v in out.items()}}


def write_files(templates_path: Path, files: list[dict[str, Any]]) -> dict[str, Any]:
    """Write the planned files (each as `<name>.part`, renamed when closed)."""
    from schema.hashing import sha256_text
    from schema.io import TraceWriter
    from schema.records import Episode, PolicyInfo, Route, RunHeader, Step

    templates = json.loads(templates_path.read_text(encoding="utf-8"))
    policy = PolicyInfo(policy_id="bench-policy", parameter_sha256=sha256_text("bench-policy parameters"))
    started = time.perf_counter()
    for spec in files:
        config = templates[f"{spec['method']}/{spec['profile']}"]
        routes = [Route.model_validate(r) for r in config["routes"]]
        # Copies of the 130 resolved routes, numbered as the interface numbers its own (`<run id>-<n>`).
        header = RunHeader.model_validate(config["header"])
        target = Path(spec["path"])
        part = target.with_suffix(".part")
        part.unlink(missing_ok=True)  # a killed run's leftover: the trace writer refuses to overwrite
        if spec["kind"] == "routes":
            header = header.model_copy(update={"shard": spec["shard"], "first_route": spec["start"] + 1})
            with TraceWriter(part, header, flush_every=FLUSH_EVERY) as writer:
                for i in range(spec["start"], spec["stop"]):
                    base = routes[i % len(routes)]
                    writer.write(base.model_copy(update={"route_id": f"{header.run_id}-{i + 1:06d}",
                                                         "input_id": f"{base.input_id}#{i:07d}"}))  # fmt: skip
        else:
            run_id = f"bench-episodes-{spec['method']}"
            header = header.model_copy(update={"run_id": run_id, "route_prefix": run_id, "policy": policy})
            by_suite = {s: [r for r in routes if (r.input_id or "").startswith(s + "/")] for s in SUITES}
            n = 0
            with TraceWriter(part, header, flush_every=FLUSH_EVERY) as writer:
                for suite in SUITES:
                    for axis in AXES:
                        for k in range(spec["states_per_cell"]):
                            # Every arm draws the same task for a cell's k-th initial state.
                            base = by_suite[suite][k % len(by_suite[suite])]
                            stamp = {"route_id": f"{run_id}-{n + 1:06d}", "input_id": f"{base.input_id}#{n:07d}"}
                            route = writer.write(base.model_copy(update=stamp))
                            rng = random.Random(f"{spec['method']}/{suite}/{axis}/{k}")
                            episode_id = f"{run_id}-ep-{n:07d}"
                            for t in range(spec["steps"]):
                                writer.write(Step(episode_id=episode_id, route_id=route.route_id, t=t,
                                                  prompt_sha256=route.resolved_prompt_sha256,
                                                  action=tuple(round(rng.uniform(-1, 1), 4) for _ in range(7)),
                                                  state_sha256=sha256_text(f"{episode_id}/{t}"),
                                                  generator=policy.policy_id,
                                                  generator_sha256=policy.parameter_sha256))  # fmt: skip
                            success = rng.random() < spec["success"] + AXIS_EFFECT[axis]
                            writer.write(Episode(episode_id=episode_id, route_id=route.route_id, backend="bench",
                                                 suite=suite, task=(base.input_id or "").split("/", 1)[1],
                                                 axis=axis, cell=f"{suite}/{axis}", seed=k,
                                                 initial_state_sha256=sha256_text(f"{suite}/{axis}/{k}"),
                                                 steps=spec["steps"], success=success))  # fmt: skip
                            n += 1
        part.rename(target)
        print(f"db_load: wrote {target.name}", file=sys.stderr, flush=True)
    return {"seconds": time.perf_counter() - started}


def ensure_traces(args: argparse.Namespace) -> tuple[list[Path], dict[str, Any]]:
    """The cached trace set, generated (in subprocesses) when missing or stale."""
    cache = Path(args.cache_dir)
    key = cache_key(args)
    files = plan(args)
    for spec in files:
        spec["path"] = str(cache / spec["name"])
    paths = [Path(f["path"]) for f in files]
    manifest_path = cache / "cache.json"
    try:
        manifest: dict[str, Any] = json.loads(manifest_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        manifest = {}
    if (not args.regenerate and manifest.get("key") == key
            and all(p.is_file() and p.stat().st_size == manifest["bytes"].get(p.name) for p in paths)):  # fmt: skip
        manifest["cached"] = True
        return paths, manifest
    cache.mkdir(parents=True, exist_ok=True)
    manifest_path.unlink(missing_ok=True)
    started = time.perf_counter()
    templates = cache / "templates.json"
    print("db_load: resolving the 130 LIBERO instructions per configuration", file=sys.stderr, flush=True)
    resolved = in_subprocess({"kind": "resolve", "templates": str(templates)})
    # Spread the files over the writers, largest first, each to the least loaded writer.
    weight = [f["stop"] - f["start"] if f["kind"] == "routes" else 28 * f["states_per_cell"] * (2 + f["steps"])
              for f in files]  # fmt: skip
    groups: list[list[dict[str, Any]]] = [[] for _ in range(max(1, args.writers))]
    loads = [0] * len(groups)
    for i in sorted(range(len(files)), key=lambda j: -weight[j]):
        g = loads.index(min(loads))
        groups[g].append(files[i])
        loads[g] += weight[i]
    print(f"db_load: writing {len(files)} trace files with {len(groups)} writer process(es)", file=sys.stderr)
    procs = [subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--worker",
                               json.dumps({"kind": "write", "templates": str(templates), "files": g})],
                              stdout=subprocess.DEVNULL) for g in groups if g]  # fmt: skip
    if any(p.wait() != 0 for p in procs):
        raise SystemExit("db_load: a writer process failed")
    manifest = {"key": key, "bytes": {p.name: p.stat().st_size for p in paths}, "resolved": resolved["configs"],
                "generate_seconds": time.perf_counter() - started}  # fmt: skip
    manifest_path.write_text(json.dumps(manifest, indent=1), encoding="utf-8")
    manifest["cached"] = False
    return paths, manifest


def baseline_tree(rev: str, cache: Path) -> str:
    """schema/, town_core/ and verifier/ at git revision `rev`, exported (once) under `cache`: a
    folder to put first on PYTHONPATH, so that a worker imports the project as it was."""
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", f"{rev}^{{commit}}"],
                            stdout=subprocess.PIPE, text=True, check=True).stdout.strip()  # fmt: skip
    tree = cache / f"baseline-{commit[:12]}"
    if not (tree / "verifier" / "db.py").is_file():
        tree.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", commit, "schema", "town_core", "verifier"],
                                 stdout=subprocess.PIPE, check=True).stdout  # fmt: skip
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    return str(tree)


# ---------------------------------------------------------------------------------------------
# Measurements
# ---------------------------------------------------------------------------------------------


def _db_bytes(db: Path) -> int:
    return sum(p.stat().st_size for p in (db, Path(f"{db}.wal")) if p.exists())


def _fresh(db: Path) -> None:
    for p in (db, Path(f"{db}.wal")):
        p.unlink(missing_ok=True)


class _Timer:
    """Wall and CPU seconds (this process and its waited-for children) and the load average, over a span."""

    def __enter__(self) -> _Timer:
        self.load = os.getloadavg()[0]
        self.cpu, self.wall = cpu_seconds(), time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.seconds = time.perf_counter() - self.wall
        self.cpu_seconds = cpu_seconds() - self.cpu
        self.loadavg = [round(self.load, 2), round(os.getloadavg()[0], 2)]

    def figures(self, routes: int) -> dict[str, Any]:
        return {"seconds": self.seconds, "cpu_seconds": self.cpu_seconds, "routes": routes,
                "routes_per_second": routes / self.seconds, "routes_per_cpu_second": routes / self.cpu_seconds,
                "loadavg": self.loadavg}  # fmt: skip


def measure_verify(paths: list[str]) -> dict[str, Any]:
    """Verification alone: `check_file` on every file."""
    from verifier.scan import check_file

    with _Timer() as verify:
        reports = [check_file(p) for p in paths]
    assert all(r.exit_code == 0 for r in reports), "the trace set does not verify"
    return {"verify": verify.figures(sum(r.routes for r in reports))}


def measure_records(paths: list[str], db_path: Path) -> dict[str, Any]:
    """The load from validated records alone, the verifier's reports made beforehand."""
    from verifier import db, db_load
    from verifier.scan import check_file

    for name, value in RECORDS.items():
        # verifier.db imports LOAD_SETTINGS by name; the loader reads FROM_MESSAGES: set both modules.
        for module in (db, db_load):
            setattr(module, name, value)
    reports = {str(Path(p).resolve()): check_file(p) for p in paths}
    routes = sum(r.routes for r in reports.values())
    db_load.check_file = lambda p, *a, **k: reports[str(Path(p).resolve())]  # type: ignore[attr-defined]
    _fresh(db_path)
    with _Timer() as load:
        result = db.build(paths, db_path, progress=False)
    assert result.routes == routes and len(result.loaded) == len(paths)
    return {"load": {**load.figures(routes), "rows": result.rows, "rows_per_second": result.rows / load.seconds,
                     "db_bytes": _db_bytes(db_path)}}  # fmt: skip


def measure_duckdb(paths: list[str], db_path: Path) -> dict[str, Any]:
    """DuckDB alone: the message path's SQL over route messages written as NDJSON beforehand."""
    import duckdb

    from schema.constants import TOPIC_ROUTE
    from schema.container import Container
    from verifier import db, db_load, db_messages
    from verifier.db_schema import ROUTE_JSON

    files = []
    for i, p in enumerate(paths):
        target = db_path.with_name(f"{db_path.stem}-{i}.ndjson")
        with open(target, "wb") as handle:
            handle.write(b"\n".join(m.data for m in Container(p).messages() if m.topic == TOPIC_ROUTE))
        files.append(str(target))
    _fresh(db_path)
    routes = 0
    try:
        with _Timer() as load:
            con = duckdb.connect(str(db_path))
            db._prepare(con, str(db_path))
            with db._settings(con, db_load.LOAD_SETTINGS):
                for i, f in enumerate(files):
                    con.begin()
                    con.execute('CREATE TEMP TABLE town_routes AS SELECT *, list_reverse("order") AS'
                                f" town_reversed_order FROM {db_messages.read_json(f, ROUTE_JSON)}")  # fmt: skip
                    for table, source in db_messages.FROM_ROUTES:
                        n = con.execute(db_messages.insert_select(table, source), (f"{i:064x}", "bench")).fetchone()
                        routes += n[0] if table == "routes" and n else 0
                    con.execute("DROP TABLE town_routes")
                    con.commit()
            con.execute("CHECKPOINT")
            con.close()
    finally:
        for f in files:
            os.unlink(f)
    return {"load": {**load.figures(routes), "db_bytes": _db_bytes(db_path)}}


def measure_walk(paths: list[str]) -> dict[str, Any]:
    """The container walk alone: every message of every file, decompressed and checked, then dropped."""
    from schema.constants import TOPIC_ROUTE
    from schema.container import Container

    routes = 0
    with _Timer() as walk:
        for p in paths:
            routes += sum(m.topic == TOPIC_ROUTE for m in Container(p).messages())
    return {"walk": walk.figures(routes)}


def measure_build(paths: list[str], db_path: Path, jobs: int, settings: dict[str, str]) -> dict[str, Any]:
    """`town db build` as it runs: verification and load, then the rebuild that skips every file;
    `settings` changed from the loader's DuckDB settings."""
    from verifier import db, db_load

    settings = dict(settings)
    if "templates" in settings:
        from verifier import db_messages

        db_messages.TEMPLATES = int(settings.pop("templates"))
    if settings:
        changed = {**db_load.LOAD_SETTINGS, **settings}
        db.LOAD_SETTINGS = db_load.LOAD_SETTINGS = changed  # type: ignore[attr-defined]  # db imports it by name
    _fresh(db_path)
    with _Timer() as build:
        result = db.build(paths, db_path, progress=False, jobs=jobs)
    size = _db_bytes(db_path)
    _, counts = db.query(db_path, " UNION ALL ".join(f"SELECT '{t.name}', count(*) FROM {t.name}" for t in db.TABLES))
    started = time.perf_counter()
    again = db.build(paths, db_path, progress=False, jobs=jobs)
    rebuild = time.perf_counter() - started
    return {"build": {**build.figures(result.routes), "rows": result.rows, "db_bytes": size,
                      "table_rows": dict(counts), "rebuild_seconds": rebuild, "rebuild_loaded": len(again.loaded),
                      "rebuild_skipped": len(again.skipped)}}  # fmt: skip


def measure_views(db_path: Path, repeat: int) -> dict[str, Any]:
    import duckdb

    from verifier import db

    out: dict[str, Any] = {}
    for view in db.VIEWS:
        times, n = [], 0
        for _ in range(repeat):
            started = time.perf_counter()
            con = duckdb.connect(str(db_path), read_only=True)
            n = len(con.execute(f"SELECT * FROM {view}").fetchall())
            con.close()
            times.append(time.perf_counter() - started)
        out[view] = {"rows": n, "seconds": times, "median_seconds": statistics.median(times)}
    return out


def measure_export(db_path: Path, folder: Path) -> dict[str, Any]:
    from verifier import db

    started = time.perf_counter()
    written = db.export_parquet(db_path, folder, force=True)  # the cache's folder of an earlier run
    seconds = time.perf_counter() - started
    return {"seconds": seconds, "bytes": {p.name: p.stat().st_size for p in written}}


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------


def median_of(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The median run (by wall seconds) of `runs`, with every run's seconds, CPU seconds and load."""
    chosen = sorted(runs, key=lambda r: r["seconds"])[(len(runs) - 1) // 2]
    return {**chosen, "runs_seconds": [r["seconds"] for r in runs],
            "runs_cpu_seconds": [r["cpu_seconds"] for r in runs], "runs_loadavg": [r["loadavg"] for r in runs],
            "median_routes_per_cpu_second": statistics.median(r["routes_per_cpu_second"] for r in runs)}  # fmt: skip


def _row(name: str, m: dict[str, Any]) -> str:
    runs = m["runs_seconds"]
    loads = [x for pair in m["runs_loadavg"] for x in pair]
    return (f"| {name} | {m['seconds']:.2f} ({min(runs):.2f}-{max(runs):.2f}) | {m['cpu_seconds']:.2f} |"
            f" {m['routes_per_second']:,.0f} | {m['median_routes_per_cpu_second']:,.0f} |"
            f" {min(loads):.1f}-{max(loads):.1f} |")  # fmt: skip


def table(report: dict[str, Any]) -> str:
    """The figures as Markdown tables."""
    t = report["trace_set"]
    f = report["figures"]
    lines = [f"trace set: {t['audit_routes']:,} routes in {t['route_files']} route shards"
             f" ({t['route_mcap_bytes'] / 1e6:,.1f} MB of MCAP); {t['episode_routes']:,} routes, {t['episodes']:,}"
             f" episodes and {t['steps']:,} steps in {t['episode_files']} episode traces", "",
             f"| route shards, {t['audit_routes']:,} routes | wall s, median (min-max) of {report['repeat']} | CPU s |"
             " routes/s | routes per CPU-s | load |", "|---|---|---|---|---|---|"]  # fmt: skip
    names = {"verify": "verify alone (`check_file`)", "load_records": "load alone, records path (first version)",
             "duckdb": "DuckDB alone: the baseline's read_json + unnest SQL", "walk": "container walk alone",
             "build_before": f"**before** ({report['baseline_rev']}): `town db build --jobs 1`",
             "build_1": "**now**: `town db build --jobs 1` (one pass)", "build_2": "now: `town db build --jobs 2`",
             **{f"variant_{k}": f"now, `--jobs 1`, {', '.join(f'{n}={v}' for n, v in d.items())}"
                for k, d in VARIANTS.items()}}  # fmt: skip
    for key, name in names.items():
        if key in f["routes"]:
            lines.append(_row(name, f["routes"][key]))
    lines += ["", f"| episode traces, {t['episode_routes']:,} routes + steps + episodes | wall s | CPU s | routes/s |"
              " routes per CPU-s | load |", "|---|---|---|---|---|---|"]  # fmt: skip
    for key in ("verify", "load_records", "build_before", "build_1"):
        if key in f["episodes"]:
            lines.append(_row(names[key], f["episodes"][key]))
    r = report["ratios"]
    lines += ["", "ratios (medians of the same run): " + "; ".join(f"{k} {v:.2f}" for k, v in r.items())]
    b = f["routes"]["build_1"]
    lines += [f"database: {b['db_bytes'] / 1e6:,.1f} MB ({b['db_bytes'] / b['routes']:.0f} B/route); rebuild of the"
              f" same files: {b['rebuild_loaded']} loaded, {b['rebuild_skipped']} skipped in"
              f" {b['rebuild_seconds']:.2f} s (hashing only)", "",
              f"| view (`SELECT *`) | rows | median ms of {report['repeat']} |", "|---|---|---|"]  # fmt: skip
    for view, v in report["views"].items():
        lines.append(f"| `{view}` | {v['rows']:,} | {v['median_seconds'] * 1000:.1f} |")
    e = report["export"]
    lines += ["", f"export_parquet: {e['seconds']:.2f} s, {sum(e['bytes'].values()) / 1e6:,.1f} MB in"
              f" {len(e['bytes'])} files"]  # fmt: skip
    m = report["machine"]
    lines += ["", f"machine: {m['cpu_count']} CPUs (affinity {m['cpu_affinity']}), {m['platform']}, Python"
              f" {m['python']}, duckdb {m['versions']['duckdb']}; load average at start"
              f" {', '.join(f'{x:.2f}' for x in m['loadavg_at_start'])}"]  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--routes", type=int, default=20_000, help="routes in the route shards")
    p.add_argument("--shards", type=int, default=4, help="route shard files")
    p.add_argument("--states-per-cell", type=int, default=30, help="initial states per cell (28 cells, 3 arms)")
    p.add_argument("--steps", type=int, default=5, help="steps per episode")
    p.add_argument("--writers", type=int, default=2, help="processes writing the trace set")
    p.add_argument("--repeat", type=int, default=3, help="rounds of every measurement (and runs per view query)")
    p.add_argument("--out", default="bench/out/db_load.json")
    p.add_argument("--cache-dir", default="bench/out/db_load")
    p.add_argument("--regenerate", action="store_true", help="rewrite the trace set even if cached")
    p.add_argument("--baseline-rev", default=BASELINE_REV, help="git revision of the build before ('': none)")
    p.add_argument("--no-variants", dest="variants", action="store_false", help="skip the DuckDB setting variants")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    started = time.perf_counter()
    machine = machine_facts(("duckdb", "numpy", "mcap", "pydantic"))
    paths, manifest = ensure_traces(args)
    files = plan(args)
    route_paths = [str(p) for p, f in zip(paths, files, strict=True) if f["kind"] == "routes"]
    episode_paths = [str(p) for p, f in zip(paths, files, strict=True) if f["kind"] == "episodes"]
    episode_states = 28 * args.states_per_cell
    trace_set = {"audit_routes": args.routes, "route_files": args.shards,
                 "route_mcap_bytes": sum(Path(p).stat().st_size for p in route_paths),
                 "episode_routes": len(EPISODE_ARMS) * episode_states, "episode_files": len(EPISODE_ARMS),
                 "episodes": len(EPISODE_ARMS) * episode_states,
                 "steps": len(EPISODE_ARMS) * episode_states * args.steps,
                 "episode_mcap_bytes": sum(Path(p).stat().st_size for p in episode_paths),
                 "files": [f["name"] for f in files], "generation": manifest}  # fmt: skip
    cache = Path(args.cache_dir)
    runs: dict[str, dict[str, list[dict[str, Any]]]] = {"routes": {}, "episodes": {}}

    def record(group: str, key: str, result: dict[str, Any], part: str) -> None:
        runs[group].setdefault(key, []).append({**result[part], "loadavg": [result["loadavg_before"],
                                                                            result["loadavg_after"]]})  # fmt: skip

    baseline = baseline_tree(args.baseline_rev, cache) if args.baseline_rev else None
    for round_ in range(args.repeat):
        print(f"db_load: round {round_ + 1} of {args.repeat}", file=sys.stderr, flush=True)
        for group, group_paths in (("routes", route_paths), ("episodes", episode_paths)):
            record(group, "verify", in_subprocess({"kind": "verify", "paths": group_paths}), "verify")
            records = {"kind": "records", "paths": group_paths, "db": str(cache / f"records-{group}.duckdb")}
            record(group, "load_records", in_subprocess(records), "load")
            builds = [("build_before", baseline, 1)] if baseline else []
            for key, tree, jobs in [*builds, ("build_1", None, 1), *([("build_2", None, 2)] * (group == "routes"))]:
                result = in_subprocess({"kind": "build", "paths": group_paths, "jobs": jobs,
                                        "db": str(cache / f"{key}-{group}.duckdb")}, tree)  # fmt: skip
                record(group, key, result, "build")
        record("routes", "duckdb", in_subprocess({"kind": "duckdb", "paths": route_paths,
                                                  "db": str(cache / "duckdb-alone.duckdb")}), "load")  # fmt: skip
        record("routes", "walk", in_subprocess({"kind": "walk", "paths": route_paths}), "walk")
        for name, settings in VARIANTS.items() if args.variants else ():
            result = in_subprocess({"kind": "build", "paths": route_paths, "jobs": 1, "settings": settings,
                                    "db": str(cache / f"variant-{name}.duckdb")})  # fmt: skip
            record("routes", f"variant_{name}", result, "build")
    figures = {group: {key: median_of(found) for key, found in by_key.items()} for group, by_key in runs.items()}
    fr, fe = figures["routes"], figures["episodes"]

    def per_cpu(m: dict[str, Any]) -> float:
        return float(m["median_routes_per_cpu_second"])

    def per_wall(m: dict[str, Any]) -> float:
        return float(m["routes_per_second"])

    ratios = {
        "verify CPU / build-now CPU": fr["verify"]["cpu_seconds"] / fr["build_1"]["cpu_seconds"],
        "build --jobs 2 / --jobs 1 (routes/s)": per_wall(fr["build_2"]) / per_wall(fr["build_1"]),
    }  # fmt: skip
    if baseline:
        ratios = {
            "build now/before (routes/s)": per_wall(fr["build_1"]) / per_wall(fr["build_before"]),
            "build now/before (per CPU-s)": per_cpu(fr["build_1"]) / per_cpu(fr["build_before"]),
            "episode traces build now/before (per CPU-s)": per_cpu(fe["build_1"]) / per_cpu(fe["build_before"]),
            **ratios,
        }
    db_path = cache / "build_1-routes.duckdb"
    print("db_load: timing the views and the Parquet export", file=sys.stderr, flush=True)
    views = in_subprocess({"kind": "views", "db": str(db_path), "repeat": args.repeat})
    views.pop("loadavg_before", None)
    views.pop("loadavg_after", None)
    export = in_subprocess({"kind": "export", "db": str(db_path), "dir": str(cache / "parquet")})
    report = {"machine": machine, "trace_set": trace_set, "repeat": args.repeat, "baseline_rev": args.baseline_rev,
              "figures": figures, "ratios": ratios,
              "runs": runs, "views": views, "export": export, "total_seconds": time.perf_counter() - started,
              "loadavg_at_end": list(os.getloadavg()), "notes": NOTES}  # fmt: skip
    rendered = table(report)
    print(rendered)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    print(f"\nwrote {out} ({report['total_seconds']:.0f} s in all)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
