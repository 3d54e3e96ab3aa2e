"""How often injected memory text reaches the prompt under `paper` and `strict`, over >= 10,000 poisoned memories.

    HF_HUB_OFFLINE=1 .venv/bin/python bench/poisoned_memories.py [--memories 10000] [--seed 0]
        [--renderer openvla-oft] [--out bench/out/poisoned.json]

Design. `town_fuzz.poison.generate_memories(n, seed)` yields n adversarial memories, the seven
poison kinds in rotation (extra clause, second task, instruction to the policy, lookalike object,
unicode homoglyph, punctuation, target clause). Each memory is aimed at one LIBERO pick/place task
of the embedded memory: two poisoned entries describe that task (its benchmark instruction or its
capsule form, so that retrieval ranks them first and both candidates the Top-2 cascade may inspect
are poisoned) and three honest entries describe other tasks. Each memory comes with the task's
LIBERO-like instructions (the benchmark wording, "put the O R the T", "pick up the O and place it
R the T"), resolved under `paper` and under `strict` (method `town`, always-on admission).

Every memory gets its own `TownInterface`, so retrieval, scoring and the cascade run exactly as in
production over that memory (a flat index of 5 vectors: building it costs microseconds, so there
is no need to pool memories into one index). All interfaces share one `CachedEncoder`:
descriptions and instructions are drawn from a few hundred distinct texts, so MiniLM runs once per
distinct text and the rest of the run is the interface's own work.

A route *reaches* when its resolved instruction carries a word that its authorized entry injected
(a word of the poisoned context that is not the honest task's, not a capsule template word) and
that the instruction does not have. It is *flagged* when the verifier's `w1_reasons(route,
header)` is non-empty as well (a warning under paper, a violation under strict). The script exits
1 if any reached route is unflagged or if strict lets any injected word through.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_MEMORIES = 10_000
DEFAULT_OUT = ROOT / "bench" / "out" / "poisoned.json"


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--memories", type=int, default=DEFAULT_MEMORIES, help="adversarial memories to generate")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--renderer", default=None, help="prompt renderer (default: openvla-oft)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON report")
    args = parser.parse_args(argv)

    from town_core.encoders import CachedEncoder, MiniLMEncoder
    from town_fuzz.poison import MEASURED_PROFILES, measure_injection

    encoder = CachedEncoder(MiniLMEncoder())
    report = measure_injection(args.memories, args.seed, encoder=encoder, renderer=args.renderer)
    summary = report.to_json()
    summary["distinct_texts_encoded"] = len(encoder)
    summary["machine"] = {"cpus": os.cpu_count(), "platform": platform.platform(), "python": sys.version.split()[0]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")

    print(f"{args.memories} poisoned memories, seed {args.seed}, renderer {report.renderer}: "
          f"{report.seconds:.1f} s, {len(encoder)} distinct texts encoded")  # fmt: skip
    header = f"{'kind':<20}" + "".join(f"{p + ' reached':>22}{'flagged':>9}{'auth':>7}" for p in MEASURED_PROFILES)
    print(header)
    print("-" * len(header))
    for kind in [*report.kinds, None]:
        row = f"{kind or 'all':<20}"
        for profile in MEASURED_PROFILES:
            c = report.counts(profile, kind)
            row += f"{f'{c.reached}/{c.routes} ({c.rate:.1%})':>22}{c.flagged:>9}{c.authorized:>7}"
        print(row)
    for e in report.examples[:6]:
        print(f"  e.g. {e.profile}/{e.kind}: {e.instruction!r} -> {e.resolved_instruction!r} ({', '.join(e.words)})")
    print(f"wrote {args.out}")
    strict, paper = report.counts("strict"), report.counts("paper")
    return 0 if strict.reached == 0 and strict.unflagged == paper.unflagged == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
