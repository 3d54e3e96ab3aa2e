"""Loading a 1,000,000-route audit into the DuckDB audit database, and querying its views.

    python bench/db_load.py [--routes 1000000] [--shards 4] [--states-per-cell 238] [--steps 5] [--repeat 5]
        [--writers 2] [--jobs 1 2] [--compare-routes 20000] [--out bench/out/db_load.json]
        [--cache-dir bench/out/db_load] [--regenerate]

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

Measurements, each in a fresh subprocess: `verifier.db.build` of every file into a new database
with each `--jobs` value (wall seconds, routes/s, all rows/s, database size on disk after the
closing checkpoint), the incremental rebuild that skips every file, `export_parquet`, the latency of
`SELECT * FROM <view>` for each view (fresh read-only connection, median of `--repeat` runs), and
a comparison of bulk-insert methods on the rows of `--compare-routes` routes. Prints a table and
writes the figures as JSON; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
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
NOTES = (
    "seconds are perf_counter around verifier.db.build (or the query) only, in a fresh subprocess per measurement;"
    " cpu_seconds adds the user+sys time of waited-for children (the --jobs pool workers).",
    "rows counts every row added to every table (runs, routes, candidates, checks, episodes, steps, loaded_files).",
    "db_bytes is the database file (plus any WAL) after build's closing CHECKPOINT.",
    "The routes repeat 130 resolved decisions per configuration with fresh ids, so DuckDB's dictionary and FSST"
    " compression shrink the string columns far more than on real, varied traces; parsing and inserting a route"
    " cost the same.",
    "View latency: a fresh read-only connection, then `SELECT * FROM <view>` fetched in full; the first of the"
    " runs is included in the median.",
)


def in_subprocess(spec: dict[str, Any]) -> dict[str, Any]:
    """`worker(spec)` in a fresh interpreter (stderr passes through); the JSON it printed last."""
    load = os.getloadavg()[0]
    done = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(spec)],
                          stdout=subprocess.PIPE, text=True, check=True)  # fmt: skip
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    result["loadavg_before"] = round(load, 2)
    return result


def worker(spec: dict[str, Any]) -> dict[str, Any]:
    """One step in this (fresh) process."""
    kind = spec["kind"]
    if kind == "resolve":
        return resolve_templates(Path(spec["templates"]))
    if kind == "write":
        return write_files(Path(spec["templates"]), spec["files"])
    if kind == "build":
        return measure_build(spec["paths"], Path(spec["db"]), spec["jobs"])
    if kind == "views":
        return measure_views(Path(spec["db"]), spec["repeat"])
    if kind == "export":
        return measure_export(Path(spec["db"]), Path(spec["dir"]))
    if kind == "inserts":
        return compare_inserts(spec["path"], spec["routes"])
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
        # Copies of the 130 resolved routes under new ids: the verifier checks only that the ids are unique.
        header = RunHeader.model_validate(config["header"]).model_copy(update={"routes_copied": True})
        target = Path(spec["path"])
        part = target.with_suffix(".part")
        part.unlink(missing_ok=True)  # a killed run's leftover: the trace writer refuses to overwrite
        if spec["kind"] == "routes":
            header = header.model_copy(update={"shard": spec["shard"]})
            with TraceWriter(part, header, flush_every=FLUSH_EVERY) as writer:
                for i in range(spec["start"], spec["stop"]):
                    base = routes[i % len(routes)]
                    writer.write(base.model_copy(update={"route_id": f"{header.run_id}-{i:07d}",
                                                         "input_id": f"{base.input_id}#{i:07d}"}))  # fmt: skip
        else:
            run_id = f"bench-episodes-{spec['method']}"
            header = header.model_copy(update={"run_id": run_id, "policy": policy})
            by_suite = {s: [r for r in routes if (r.input_id or "").startswith(s + "/")] for s in SUITES}
            n = 0
            with TraceWriter(part, header, flush_every=FLUSH_EVERY) as writer:
                for suite in SUITES:
                    for axis in AXES:
                        for k in range(spec["states_per_cell"]):
                            # Every arm draws the same task for a cell's k-th initial state.
                            base = by_suite[suite][k % len(by_suite[suite])]
                            stamp = {"route_id": f"{run_id}-{n:07d}", "input_id": f"{base.input_id}#{n:07d}"}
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


# ---------------------------------------------------------------------------------------------
# Measurements
# ---------------------------------------------------------------------------------------------


def _db_bytes(db: Path) -> int:
    return sum(p.stat().st_size for p in (db, Path(f"{db}.wal")) if p.exists())


def measure_build(paths: list[str], db_path: Path, jobs: int) -> dict[str, Any]:
    from verifier import db

    for p in (db_path, Path(f"{db_path}.wal")):
        p.unlink(missing_ok=True)
    cpu = cpu_seconds()
    result = db.build(paths, db_path, progress=True, jobs=jobs)
    cpu = cpu_seconds() - cpu
    size = _db_bytes(db_path)
    _, counts = db.query(db_path, " UNION ALL ".join(f"SELECT '{t.name}', count(*) FROM {t.name}" for t in db.TABLES))
    started = time.perf_counter()
    again = db.build(paths, db_path, progress=False, jobs=jobs)
    rebuild = time.perf_counter() - started
    return {"seconds": result.seconds, "cpu_seconds": cpu, "files": len(result.loaded), "routes": result.routes,
            "rows": result.rows, "table_rows": dict(counts), "db_bytes": size,
            "routes_per_second": result.routes / result.seconds, "rows_per_second": result.rows / result.seconds,
            "rebuild_seconds": rebuild, "rebuild_loaded": len(again.loaded),
            "rebuild_skipped": len(again.skipped)}  # fmt: skip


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


def compare_inserts(path: str, n_routes: int) -> dict[str, Any]:
    """The same batch rows (from `n_routes` routes) inserted by each bulk method into an empty database."""
    import csv

    import duckdb

    from schema.io import iter_trace
    from schema.records import Route
    from verifier import db

    batch = db._Batch("0" * 64, "bench")
    for record in iter_trace(path):
        if isinstance(record, Route):
            batch.add_route(record)
            if len(batch.rows["routes"]) >= n_routes:
                break
    tables = [t for t in db._BODY_TABLES if batch.rows[t.name]]
    n_rows = sum(len(batch.rows[t.name]) for t in tables)

    def chunks(table: db.Table) -> list[list[Any]]:
        rows = batch.rows[table.name]
        return [rows[i:i + db.BATCH_ROWS] for i in range(0, len(rows), db.BATCH_ROWS)]

    def appender(con: Any, table: db.Table, rows: list[Any]) -> None:
        with con.appender(table.name) as a:
            a.append_rows(rows)

    def numpy_scan(con: Any, table: db.Table, rows: list[Any]) -> None:
        saved, db._HAS_APPENDER = db._HAS_APPENDER, False
        try:
            db._insert(con, table, rows)
        finally:
            db._HAS_APPENDER = saved

    def ndjson(con: Any, table: db.Table, rows: list[Any]) -> None:
        names = [c for c, _ in table.columns]
        with tempfile.NamedTemporaryFile("w", suffix=".ndjson", delete=False, encoding="utf-8") as f:
            for row in rows:
                f.write(json.dumps(dict(zip(names, row, strict=True)), ensure_ascii=False) + "\n")
        spec = "{" + ", ".join(f"'{c}': '{k}'" for c, k in table.columns) + "}"
        try:
            con.execute(f"INSERT INTO {table.name} SELECT * FROM read_json('{f.name}', format='newline_delimited',"
                        f" columns={spec})")  # fmt: skip
        finally:
            os.unlink(f.name)

    def csv_file(con: Any, table: db.Table, rows: list[Any]) -> None:
        # Lists travel as JSON text; NULL is the empty field (so "" cannot be told from NULL here).
        with tempfile.NamedTemporaryFile("w", suffix=".csv", delete=False, encoding="utf-8", newline="") as f:
            w = csv.writer(f, lineterminator="\n")
            for row in rows:
                w.writerow([json.dumps(v) if isinstance(v, list) else ("" if v is None else v) for v in row])
        types = "{" + ", ".join(f"'{c}': '{'VARCHAR' if k.endswith('[]') else k}'" for c, k in table.columns) + "}"
        select = ", ".join(f"from_json({c}, '{json.dumps([k[:-2]])}')" if k.endswith("[]") else c
                           for c, k in table.columns)  # fmt: skip
        options = f"header=false, auto_detect=false, delim=',', quote='\"', escape='\"', nullstr='', columns={types}"
        try:
            con.execute(f"INSERT INTO {table.name} SELECT {select} FROM read_csv('{f.name}', {options})")
        finally:
            os.unlink(f.name)

    def executemany(con: Any, table: db.Table, rows: list[Any]) -> None:
        marks = ", ".join("?" * len(table.columns))
        con.executemany(f"INSERT INTO {table.name} VALUES ({marks})", rows)

    methods = {"appender": appender, "numpy_scan": numpy_scan, "ndjson_read_json": ndjson,
               "csv_read_csv": csv_file, "executemany": executemany}  # fmt: skip
    out: dict[str, Any] = {"routes": len(batch.rows["routes"]), "rows": n_rows, "methods": {}}
    for name, insert in methods.items():
        con = duckdb.connect(":memory:")
        db._prepare(con, ":memory:")
        # executemany is far slower: measured on a tenth of each table's rows, reported per row.
        share = 10 if name == "executemany" else 1
        started = time.perf_counter()
        con.begin()
        for table in tables:
            for rows in chunks(table):
                insert(con, table, rows[: max(1, len(rows) // share)])
        con.commit()
        seconds = time.perf_counter() - started
        inserted = sum(con.execute(f"SELECT count(*) FROM {t.name}").fetchone()[0] for t in tables)
        con.close()
        out["methods"][name] = {"seconds": seconds, "rows": inserted, "rows_per_second": inserted / seconds}
    return out


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------


def table(report: dict[str, Any]) -> str:
    """The figures as Markdown tables."""
    t = report["trace_set"]
    lines = [f"trace set: {t['routes']:,} routes ({t['audit_routes']:,} in {t['route_files']} route shards,"
             f" {t['episode_routes']:,} in {t['episode_files']} episode traces), {t['episodes']:,} episodes,"
             f" {t['steps']:,} steps; {t['mcap_bytes'] / 1e6:,.1f} MB of MCAP", "",
             "| build | wall s | CPU s | routes/s | rows/s | rows | database on disk |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for jobs, b in report["builds"].items():
        lines.append(f"| `--jobs {jobs}` | {b['seconds']:.1f} | {b['cpu_seconds']:.1f} | {b['routes_per_second']:,.0f}"
                     f" | {b['rows_per_second']:,.0f} | {b['rows']:,} | {b['db_bytes'] / 1e6:,.1f} MB"
                     f" ({b['db_bytes'] / b['routes']:.0f} B/route) |")  # fmt: skip
    first = next(iter(report["builds"].values()))
    lines += ["", f"rebuild of the same files: {first['rebuild_loaded']} loaded, {first['rebuild_skipped']} skipped"
              f" in {first['rebuild_seconds']:.2f} s (hashing only)",
              f"rows per table: {', '.join(f'{k} {v:,}' for k, v in first['table_rows'].items())}", "",
              f"| view (`SELECT *`) | rows | median ms of {report['repeat']} | min-max ms |",
              "|---|---|---|---|"]  # fmt: skip
    for view, v in report["views"].items():
        ms = [s * 1000 for s in v["seconds"]]
        lines.append(f"| `{view}` | {v['rows']:,} | {v['median_seconds'] * 1000:.1f} | {min(ms):.1f}-{max(ms):.1f} |")
    e = report["export"]
    lines += ["", f"export_parquet: {e['seconds']:.1f} s, {sum(e['bytes'].values()) / 1e6:,.1f} MB in"
              f" {len(e['bytes'])} files", ""]  # fmt: skip
    c = report["insert_methods"]
    lines += [f"| bulk insert of {c['rows']:,} rows ({c['routes']:,} routes) | seconds | rows/s |", "|---|---|---|"]
    for name, m in sorted(c["methods"].items(), key=lambda kv: -kv[1]["rows_per_second"]):
        lines.append(f"| {name} | {m['seconds']:.2f} | {m['rows_per_second']:,.0f} |")
    m = report["machine"]
    lines += ["", f"machine: {m['cpu_count']} CPUs (affinity {m['cpu_affinity']}), {m['platform']}, Python"
              f" {m['python']}, duckdb {m['versions']['duckdb']}; load average at start"
              f" {', '.join(f'{x:.2f}' for x in m['loadavg_at_start'])}"]  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--routes", type=int, default=1_000_000, help="routes in the route shards")
    p.add_argument("--shards", type=int, default=4, help="route shard files")
    p.add_argument("--states-per-cell", type=int, default=238, help="initial states per cell (28 cells, 3 arms)")
    p.add_argument("--steps", type=int, default=5, help="steps per episode")
    p.add_argument("--writers", type=int, default=2, help="processes writing the trace set")
    p.add_argument("--jobs", type=int, nargs="+", default=[1, 2], help="build with each of these --jobs values")
    p.add_argument("--repeat", type=int, default=5, help="runs per view query")
    p.add_argument("--compare-routes", type=int, default=20_000, help="routes for the insert-method comparison")
    p.add_argument("--out", default="bench/out/db_load.json")
    p.add_argument("--cache-dir", default="bench/out/db_load")
    p.add_argument("--regenerate", action="store_true", help="rewrite the trace set even if cached")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    started = time.perf_counter()
    machine = machine_facts(("duckdb", "numpy", "mcap", "pydantic"))
    paths, manifest = ensure_traces(args)
    files = plan(args)
    episode_states = 28 * args.states_per_cell
    trace_set = {"routes": args.routes + len(EPISODE_ARMS) * episode_states, "audit_routes": args.routes,
                 "episode_routes": len(EPISODE_ARMS) * episode_states, "route_files": args.shards,
                 "episode_files": len(EPISODE_ARMS), "episodes": len(EPISODE_ARMS) * episode_states,
                 "steps": len(EPISODE_ARMS) * episode_states * args.steps,
                 "mcap_bytes": sum(p.stat().st_size for p in paths), "files": [f["name"] for f in files],
                 "generation": manifest}  # fmt: skip
    cache = Path(args.cache_dir)
    builds = {}
    for jobs in args.jobs:
        print(f"db_load: building with --jobs {jobs}", file=sys.stderr, flush=True)
        builds[str(jobs)] = in_subprocess({"kind": "build", "paths": [str(p) for p in paths],
                                           "db": str(cache / f"audit-jobs{jobs}.duckdb"), "jobs": jobs})  # fmt: skip
    db_path = cache / f"audit-jobs{args.jobs[0]}.duckdb"
    print("db_load: timing the views, the Parquet export and the insert methods", file=sys.stderr, flush=True)
    views = in_subprocess({"kind": "views", "db": str(db_path), "repeat": args.repeat})
    views.pop("loadavg_before", None)
    export = in_subprocess({"kind": "export", "db": str(db_path), "dir": str(cache / "parquet")})
    inserts = in_subprocess({"kind": "inserts", "path": str(paths[0]), "routes": args.compare_routes})
    report = {"machine": machine, "trace_set": trace_set, "builds": builds, "repeat": args.repeat, "views": views,
              "export": export, "insert_methods": inserts, "total_seconds": time.perf_counter() - started,
              "notes": NOTES}  # fmt: skip
    rendered = table(report)
    print(rendered)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    print(f"\nwrote {out} ({report['total_seconds']:.0f} s in all)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
