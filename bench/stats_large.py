"""`town stats` at large counts: how long each statistic takes, and by which method.

    python bench/stats_large.py [--repeat 3] [--out bench/out/stats_large.json]

For each case: the best of `--repeat` in-process calls of `verifier.stats` (the statistic alone)
and one wall-clock run of the command (`town stats ...` in a subprocess: interpreter start and
imports included, which dominate). The cases straddle the thresholds of `verifier.stats_large`:
10^6 trials for the full exact sums, sd = 10^3 for the log-space recurrence. Prints a table and
writes the figures as JSON.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from common import ROOT, machine_facts

# (statistic, command-line arguments)
CASES = [
    ("mcnemar", ["3", "5"]),
    ("mcnemar", ["499000", "501000"]),
    ("mcnemar", ["1500000", "1502000"]),
    ("mcnemar", ["1000000000", "1000000001"]),
    ("mcnemar", ["1000000000", "1000200000"]),
    ("fisher", ["79/150", "118/150"]),
    ("fisher", ["249000/500000", "251000/500000"]),
    ("fisher", ["3/100000000", "5/10"]),
    ("fisher", ["50000000/100000000", "50010000/100000000"]),
    ("wilson", ["79", "150"]),
    ("wilson", ["5", "1" + "0" * 400]),
]


def _call(statistic: str, argv: list[str]) -> tuple[float, str]:
    from verifier.stats import fisher_exact, mcnemar_exact, wilson

    if statistic == "mcnemar":
        result = mcnemar_exact(int(argv[0]), int(argv[1]))
        return result.p_value, result.method
    if statistic == "fisher":
        (k1, n1), (k2, n2) = (map(int, a.split("/")) for a in argv)
        fisher = fisher_exact(k1, n1, k2, n2)
        return fisher.p_value, fisher.method
    interval = wilson(int(argv[0]), int(argv[1]))
    return interval.high, "closed form"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--out", default="bench/out/stats_large.json")
    args = p.parse_args()
    town = str(Path(sys.executable).with_name("town"))
    rows = []
    for statistic, argv in CASES:
        best = float("inf")
        for _ in range(args.repeat):
            started = time.perf_counter()
            value, method = _call(statistic, argv)
            best = min(best, time.perf_counter() - started)
        started = time.perf_counter()
        done = subprocess.run([town, "stats", statistic, *argv], capture_output=True, text=True, check=False)
        wall = time.perf_counter() - started
        shown = " ".join(a if len(a) <= 20 else f"{a[:6]}...({len(a)} digits)" for a in argv)
        rows.append({"statistic": statistic, "args": shown, "method": method, "value": value,
                     "compute_ms": best * 1000, "command_s": wall, "exit": done.returncode})  # fmt: skip
    print(f"{'case':<52}{'method':<13}{'compute':>11}{'command':>10}")
    for r in rows:
        case = f"{r['statistic']} {r['args']}"
        print(f"{case:<52}{r['method']:<13}{r['compute_ms']:>9.2f}ms{r['command_s']:>9.2f}s")
    out = ROOT / args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine_facts(("numpy",)), "cases": rows}, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
