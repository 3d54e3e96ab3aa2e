"""Routes lost per SIGKILL: how many decided routes a killed run fails to leave on disk.

    python bench/kill_loss.py [--trials 30] [--routes 120] [--seed 0]

From outside, a killed process's decided-but-unwritten routes cannot be counted, so each trial
runs `route_all` (what `town route` runs) in a child process that kills itself with SIGKILL at a
moment the parent drew: after the k-th `resolve` returned (the route is decided, not yet written)
or inside the k-th `TraceWriter.write` before or after its flush. The parent then reads the file
with the real reader and counts lost = decided - readable. The bound to hold: lost <= 1 (the route
in flight). A second series kills at random wall-clock moments with no hook (lost is then not
knowable; it reports what survived and that the survivors are a gap-free prefix).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

CHILD = r"""
import os, signal, sys
from pathlib import Path
from schema.writer import TraceWriter
from town_core.inputs import RouteInput
from town_core.interface import TownInterface
from town_core.routing import route_all

k, phase, out, n = int(sys.argv[1]), sys.argv[2], Path(sys.argv[3]), int(sys.argv[4])
decided = 0
resolve, write, flush = TownInterface.resolve, TraceWriter.write, TraceWriter.flush

def killing_resolve(self, *a, **kw):
    global decided
    result = resolve(self, *a, **kw)
    decided += 1
    if phase == "after_resolve" and decided == k:
        os.kill(os.getpid(), signal.SIGKILL)
    return result

def killing_flush(self):
    if phase == "before_flush" and decided == k:
        os.kill(os.getpid(), signal.SIGKILL)
    flush(self)
    if phase == "after_flush" and decided == k:
        os.kill(os.getpid(), signal.SIGKILL)

TownInterface.resolve, TraceWriter.flush = killing_resolve, killing_flush
objects = ("black bowl", "ketchup", "milk", "butter", "white mug", "plate", "book", "wine bottle")
inputs = [RouteInput(i + 1, f"put the {objects[i % 8]} on the plate", str(i), None) for i in range(n)]
route_all(TownInterface(), inputs, out, source="<bench>")
"""


def readable_routes(path: Path) -> tuple[int, bool]:
    """(routes readable before the damage, whether their input ids are the gap-free prefix 0..R-1)."""
    from schema.errors import TraceError
    from schema.io import iter_trace
    from schema.records import Route

    ids: list[str] = []
    try:
        for record in iter_trace(path):
            if isinstance(record, Route):
                ids.append(record.input_id or "")
    except TraceError:
        pass
    return len(ids), ids == [str(i) for i in range(len(ids))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--routes", type=int, default=120)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="bench/out/kill_loss")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = random.Random(args.seed)
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    hooked: list[dict[str, object]] = []
    for trial in range(args.trials):
        k = rng.randint(1, args.routes)
        phase = rng.choice(["after_resolve", "before_flush", "after_flush"])
        path = out / f"hooked-{trial}.mcap"
        path.unlink(missing_ok=True)
        done = subprocess.run([sys.executable, "-c", CHILD, str(k), phase, str(path), str(args.routes)], env=env,
                              capture_output=True, timeout=600)  # fmt: skip
        readable, prefix = readable_routes(path)
        hooked.append({"k": k, "phase": phase, "returncode": done.returncode, "readable": readable,
                       "lost": k - readable, "prefix": prefix})  # fmt: skip
        print(f"hooked {trial:>2}: killed at route {k:>3} {phase:<13} -> {readable:>3} readable, lost {k - readable}")
    lost = Counter(int(str(h["lost"])) for h in hooked)
    print(f"hooked kills: lost per kill {dict(sorted(lost.items()))}; all prefixes gap-free: "
          f"{all(h['prefix'] for h in hooked)}; all killed by SIGKILL: "
          f"{all(h['returncode'] == -signal.SIGKILL for h in hooked)}")

    wall: list[dict[str, object]] = []
    for trial in range(max(5, args.trials // 3)):
        path = out / f"wall-{trial}.mcap"
        path.unlink(missing_ok=True)
        proc = subprocess.Popen([sys.executable, "-c", CHILD, "0", "none", str(path), str(20 * args.routes)],
                                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and readable_routes(path)[0] < 1 and proc.poll() is None:
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 1.0))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        readable, prefix = readable_routes(path)
        killed = proc.returncode == -signal.SIGKILL
        wall.append({"readable": readable, "prefix": prefix, "killed": killed})
        print(f"wall   {trial:>2}: {readable:>4} readable, gap-free prefix {prefix}, killed mid-run {killed}")
    (out / "figures.json").write_text(json.dumps({"hooked": hooked, "wall": wall}, indent=2) + "\n")


if __name__ == "__main__":
    main()
