"""Bytes per route on disk: the live journal, the compacted trace, and zstd-3 JSON lines of the same records.

    HF_HUB_OFFLINE=1 .venv/bin/python bench/trace_size.py [--routes 20000] [--distinct 1000] [--seed 0]

The routes: `--distinct` distinct instructions (the 130 LIBERO originals, then rewrites of the
simulator's task wordings by `replay.sim.language.rewrite`), resolved by a real strict
`TownInterface`, then written `--routes` times in turn with unique route and input ids. Within a
4 MiB compacted chunk (~1,000 routes) the content barely repeats, so the figure is close to that
of fully distinct routes; it is not that figure (say `--distinct` equal to `--routes` for it).
Writes: the journal (`TraceWriter(compact=False)`, one chunk per route, what a live run leaves),
the closed trace (`compact=True`), and the baseline: the same records as JSON lines compressed
with zstd level 3 in one frame. Prints bytes per route for each and the ratio to the baseline.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import zstandard

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench.common import machine_facts  # noqa: E402


def instructions(count: int) -> list[str]:
    from replay.sim.language import rewrite
    from replay.sim.tasks import SUITES, tasks
    from town_core.libero import libero_tasks

    found = list(dict.fromkeys(t.instruction for t in libero_tasks()))
    wordings = [t.instruction for suite in SUITES for t in tasks(suite)]
    seed = 0
    while len(found) < count:
        for text in wordings:
            found.append(rewrite(text, seed))
        found = list(dict.fromkeys(found))
        seed += 1
    return found[:count]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--routes", type=int, default=20_000)
    parser.add_argument("--distinct", type=int, default=1_000)
    parser.add_argument("--keep", type=Path, default=None, help="also copy the closed trace here")
    args = parser.parse_args()
    from schema.io import TraceWriter
    from town_core.config import TownConfig
    from town_core.interface import TownInterface

    town = TownInterface(TownConfig(profile="strict"), run_id="size")
    texts = instructions(args.distinct)
    started = time.perf_counter()
    routes = [town.resolve(text, input_id=str(i)).route for i, text in enumerate(texts)]
    print(f"resolved {len(routes)} distinct instructions in {time.perf_counter() - started:.1f} s", file=sys.stderr)
    header = town.header.model_copy(update={"first_route": 1, "route_prefix": "size"})
    with tempfile.TemporaryDirectory() as folder:
        sizes = {}
        for name, compact in (("journal", False), ("closed", True)):
            path = Path(folder) / f"{name}.mcap"
            started = time.perf_counter()
            with TraceWriter(path, header, compact=compact) as writer:
                for n in range(args.routes):
                    route = routes[n % len(routes)]
                    writer.write(route.model_copy(update={"route_id": f"size-{n + 1:06d}", "input_id": str(n)}))
            sizes[name] = (path.stat().st_size, time.perf_counter() - started)
            if args.keep is not None and compact:
                args.keep.write_bytes(path.read_bytes())
        lines = b"".join(
            json.dumps(routes[n % len(routes)].model_copy(update={"route_id": f"size-{n + 1:06d}", "input_id": str(n)})
                       .model_dump(mode="json"), separators=(",", ":")).encode() + b"\n"
            for n in range(args.routes)
        )  # fmt: skip
        baseline = len(zstandard.ZstdCompressor(level=3).compress(lines))
    result = {"routes": args.routes, "distinct": len(routes), "load": os.getloadavg(),
              "machine": machine_facts(["mcap"]),
              "bytes_per_route": {name: size / args.routes for name, (size, _) in sizes.items()},
              "seconds": {name: seconds for name, (_, seconds) in sizes.items()},
              "baseline_zstd3_jsonl_bytes_per_route": baseline / args.routes}  # fmt: skip
    print(f"{args.routes} routes ({len(routes)} distinct), load {result['load'][0]:.1f}")
    for name, (size, seconds) in sizes.items():
        print(f"  {name:<8} {size / args.routes:8.0f} B/route  ({size / baseline:.2f}x baseline, written in "
              f"{seconds:.1f} s)")  # fmt: skip
    print(f"  baseline {baseline / args.routes:8.0f} B/route  (zstd-3 JSON lines)")
    out = Path("bench/out/trace_size.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
