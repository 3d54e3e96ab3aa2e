"""Route every instruction of a LIBERO / LIBERO-Plus folder and audit the authorizations.

    python bench/libero_audit.py PATH/TO/data/libero [--out bench/out/libero_audit.json]

For each (method, profile) it reports routes per state and the share of authorized routes whose
capsule names the original task's bddl goal object and target (`raw_append` has no capsule: its
authorized routes append a raw plan), and how many authorized capsules stand for an instruction
the parser flags as not representable (a location clause the capsule drops, a second task,
chatter): those name the goal's words but not necessarily its object (which of two bowls).
LIBERO-Plus rewrites are read from the given folder and never copied. Under `strict` every
authorization must match its goal; the script exits 1 if not.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

from tqdm import tqdm

from town_core.config import TownConfig
from town_core.interface import TownInterface
from town_core.libero import capsule_matches_goal

RUNS = (("town", "strict"), ("town", "paper"), ("reranked", "paper"), ("raw_append", "paper"))


def load_rows(root: Path) -> list[dict[str, object]]:
    rows: list[dict[str, object]] = []
    for file in sorted(root.glob("libero_*.jsonl")):
        rows += [json.loads(line) for line in file.read_text(encoding="utf-8").splitlines() if line]
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("libero_dir", type=Path)
    parser.add_argument("--out", type=Path, default=Path("bench/out/libero_audit.json"))
    args = parser.parse_args(argv)
    rows = load_rows(args.libero_dir)
    encoder = None
    report: dict[str, object] = {"instructions": len(rows), "runs": []}
    failures = 0
    for method, profile in RUNS:
        interface = TownInterface(TownConfig(method=method, profile=profile), encoder=encoder)
        encoder = encoder if encoder is not None else interface.encoder
        by_kind: dict[str, Counter[str]] = {"original": Counter(), "language": Counter()}
        mismatches: list[dict[str, str]] = []
        start = time.perf_counter()
        for row in tqdm(rows, desc=f"{method}/{profile}", file=sys.stderr, disable=None, leave=False):
            route = interface.resolve(str(row["eval_instruction"])).route
            counts = by_kind[str(row["kind"])]
            counts[route.state] += 1
            if route.capsule is not None and route.task.issues:
                # Authorized although the parser says the capsule cannot represent the instruction
                # (a dropped location clause, a second task, chatter): correct words, wrong task.
                counts["authorized_with_issues"] += 1
            if route.capsule is not None:
                ok = capsule_matches_goal(route.capsule.object, route.capsule.target, row["goal"])  # type: ignore[arg-type]
                counts["goal_match" if ok else "goal_mismatch"] += 1
                if not ok and len(mismatches) < 20:
                    mismatches.append(
                        {
                            "instruction": str(row["eval_instruction"]),
                            "capsule": route.capsule.text,
                            "goal": json.dumps(row["goal"]),
                        }
                    )
        elapsed = time.perf_counter() - start
        total = by_kind["original"] + by_kind["language"]
        authorized_capsules = total["goal_match"] + total["goal_mismatch"]
        share = total["goal_match"] / authorized_capsules if authorized_capsules else float("nan")
        if profile == "strict" and method == "town" and total["goal_mismatch"]:
            failures += total["goal_mismatch"]
        run = {
            "method": method,
            "profile": profile,
            "seconds": round(elapsed, 2),
            "original": dict(by_kind["original"]),
            "language": dict(by_kind["language"]),
            "goal_match_share": share,
            "mismatch_examples": mismatches,
        }
        report["runs"].append(run)  # type: ignore[attr-defined]
        print(
            f"{method:<10} {profile:<6} bypass {total['bypass']:>5} rejected {total['rejected']:>5} "
            f"authorized {total['authorized']:>5}  goal-match {total['goal_match']}/{authorized_capsules}"
            f" ({share:.1%})  despite parser issues {total['authorized_with_issues']}"
            f"  [originals: {dict(by_kind['original'])}]  {elapsed:.1f}s"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    print(f"report: {args.out}")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
