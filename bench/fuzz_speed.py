"""Examples per second of the `town fuzz` engine on the default configuration (strict, town) and on paper.

    HF_HUB_OFFLINE=1 .venv/bin/python bench/fuzz_speed.py [--examples 500] [--rounds 2] [--seed 0]
        [--out bench/out/fuzz_speed.json]

Each round runs `town_fuzz.search.fuzz` on a real `TownInterface` (embedded memory, MiniLM) exactly as
`town fuzz` does: hypothesis generates `--examples` inputs, every route is checked against the
verifier's catalogue, re-resolved twice for determinism, and (strict) checked for leaks. A round
uses its own seed, so its instructions are new; the encoder cache starts empty in every round
(`cold`: MiniLM runs for every new text, as on a first `town fuzz`), and a second pass over the same
seed shows the cost of everything but the model (`warm`). MiniLM loading and a warm-up forward
per sequence length are not timed; the profiles alternate in running first. On a shared machine the
cold figures swing several-fold with the other processes' load (torch's OpenMP threads spin when
the cores are busy; `--torch-threads 1` steadies them); the load average is recorded per run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = ROOT / "bench" / "out" / "fuzz_speed.json"
PROFILES = ("strict", "paper")
WARMUP_TOKENS = 260
WARMUP_STEP = 1


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=500)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--torch-threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    args = parser.parse_args(argv)
    import torch

    if args.torch_threads is not None:
        # Fewer threads than busy cores avoids OpenMP spin contention with other processes.
        torch.set_num_threads(args.torch_threads)

    import tempfile

    from town_core.config import TownConfig
    from town_core.encoders import CachedEncoder, MiniLMEncoder
    from town_core.interface import TownInterface
    from town_core.memory import load_memory
    from town_fuzz.search import fuzz

    model, memory = MiniLMEncoder(), load_memory()
    # torch prepares kernels per input shape on first sight: one forward per sequence length up to
    # MiniLM's truncation, so that neither profile pays for the other's first encounters.
    for n in range(1, WARMUP_TOKENS + 1, WARMUP_STEP):
        model.encode(["put " * n])
    results: dict[str, dict[str, list[float]]] = {p: {"cold": [], "warm": [], "seconds_cold": []} for p in PROFILES}
    loads: list[float] = []
    with tempfile.TemporaryDirectory() as scratch:
        for r in range(args.rounds):
            # Alternate which profile runs first, so that machine-load drift hits both alike.
            for profile in PROFILES if r % 2 == 0 else PROFILES[::-1]:
                encoder = CachedEncoder(model)
                config = TownConfig(profile=profile)

                def factory(config: TownConfig = config, encoder: CachedEncoder = encoder) -> TownInterface:
                    return TownInterface(config, memory=memory, encoder=encoder)

                for phase in ("cold", "warm"):
                    result = fuzz(factory, examples=args.examples, seed=args.seed + r, out=Path(scratch) / "out")
                    if result.counterexamples:
                        print(f"counterexample under {profile}: {result.counterexamples[0]}", file=sys.stderr)
                        return 1
                    results[profile][phase].append(result.examples_per_second)
                    if phase == "cold":
                        results[profile]["seconds_cold"].append(result.seconds)
                load = os.getloadavg()[0]
                loads.append(load)
                cold, warm = results[profile]["cold"][-1], results[profile]["warm"][-1]
                print(f"round {r + 1}/{args.rounds} {profile}: cold {cold:.1f}, warm {warm:.1f} examples/s "
                      f"(load {load:.2f})", file=sys.stderr)  # fmt: skip
    summary = {
        "examples": args.examples,
        "rounds": args.rounds,
        "cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "load_average_after_each_run": loads,
        "profiles": {
            p: {k: {"median": statistics.median(v), "all": v} for k, v in d.items()} for p, d in results.items()
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    print(f"{'profile':<8}{'cold ex/s':>11}{'warm ex/s':>11}{'cold s/run':>12}   ({args.examples} examples per run)")
    for p in PROFILES:
        d = summary["profiles"][p]
        print(f"{p:<8}{d['cold']['median']:>11.1f}{d['warm']['median']:>11.1f}{d['seconds_cold']['median']:>12.1f}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
