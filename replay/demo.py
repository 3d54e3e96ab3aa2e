"""The main job on the embedded defaults (`town demo`).

1. routing audit: the 130 original LIBERO instructions routed by each method (`town_core.demo`);
2. a small paired evaluation on the MuJoCo tabletop: every suite × every cell (unperturbed and
   the seven LIBERO-Plus axes), one episode per cell, methods base, raw_append and town;
3. `town verify` over every trace;
4. `town replay` of a sample of the evaluation's episodes (the first of each trace);
5. `town report` over everything: traces/report/report.md and .html with the plots.
Returns the worst exit code of verification and replay.
"""

from __future__ import annotations

import os
from pathlib import Path

from replay.evaluate import DEFAULT_METHODS, EvalConfig, format_summary, run_eval


def run_main_job(out_dir: Path, *, jobs: int | None = None, episodes_per_cell: int = 1, seed: int = 0) -> int:
    """Run the five stages into `out_dir`; returns 0 when everything verifies and replays identically."""
    from replay.replayer import replay_file
    from replay.sim.axes import CELL_AXES
    from replay.sim.tasks import SUITES
    from town_core.demo import run_demo, verify_demo
    from verifier.audit_report import write_report

    jobs = jobs or min(2, os.cpu_count() or 1)
    print("== 1/5 routing audit: the original LIBERO instructions")
    routing = run_demo(out_dir / "libero")
    config = EvalConfig(suites=SUITES, axes=CELL_AXES, episodes_per_cell=episodes_per_cell,
                        methods=DEFAULT_METHODS, seed=seed)  # fmt: skip
    print(f"== 2/5 paired evaluation: {len(SUITES)} suites x {len(CELL_AXES)} cells x {episodes_per_cell} "
          f"episode(s) x {len(DEFAULT_METHODS)} methods, {jobs} worker(s)")  # fmt: skip
    result = run_eval(config, out_dir / "eval", jobs=jobs, force=True)
    print(format_summary(result, config))
    print("\n== 3/5 verification")
    verified = verify_demo([*routing, *result.traces])
    print("\n== 4/5 replay of a sample (the first episode of each evaluation trace)")
    replayed = 0
    for trace in result.traces:
        for r in replay_file(trace):
            print(f"  {trace.name}  {r.episode_id}  {r.describe()}  ({r.seconds:.2f} s)")
            replayed = max(replayed, {"identical": 0, "diverged": 1, "unreplayable": 2}[r.status])
            break
    print("\n== 5/5 report")
    written = write_report([str(out_dir / "libero"), str(out_dir / "eval")], out_dir / "report")
    print(f"wrote {len(written)} files to {out_dir / 'report'}: {', '.join(p.name for p in written)}")
    return max(verified, replayed)
