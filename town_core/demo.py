"""The main job on the embedded defaults: route every original LIBERO task with each method.

Writes one trace per (method, profile) under the output folder, prints, per trace, the routes
per state and how many authorized capsules name the task's bddl goal object and target, then
verifies the traces as `town verify` would.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from town_core.config import TownConfig
from town_core.inputs import RouteInput
from town_core.interface import TownInterface
from town_core.libero import capsule_matches_goal
from town_core.routing import route_all

# (method, profile) pairs of the main job.
# The comparison methods ignore the profile (they have no checker), so they run once each.
DEMO_RUNS = (("town", "strict"), ("town", "paper"), ("raw_append", "paper"), ("base", "paper"))


@dataclass(frozen=True)
class LiberoTask:
    """An original LIBERO task (embedded from LIBERO's bddl files, MIT)."""

    suite: str
    task: str
    instruction: str
    goal: list[list[str]]


def libero_tasks() -> list[LiberoTask]:
    """The 130 original tasks of libero_spatial, _object, _goal, _10 and _90."""
    text = resources.files("town_core.data").joinpath("libero_tasks.jsonl").read_text(encoding="utf-8")
    return [LiberoTask(**json.loads(line)) for line in text.splitlines() if line]


def run_demo(out_dir: Path) -> list[Path]:
    """Route the embedded LIBERO tasks with every DEMO_RUNS configuration; returns the traces."""
    tasks = libero_tasks()
    goals = {f"{t.suite}/{t.task}": t.goal for t in tasks}
    inputs = [RouteInput(i + 1, t.instruction, f"{t.suite}/{t.task}", None) for i, t in enumerate(tasks)]
    encoder = None
    written = []
    print(f"{'method':<11} {'profile':<7} {'bypass':>6} {'rejected':>8} {'authorized':>10} {'goal-match':>10}  trace")
    for method, profile in DEMO_RUNS:
        interface = TownInterface(TownConfig(method=method, profile=profile), encoder=encoder)
        encoder = encoder if encoder is not None else interface.encoder
        out = out_dir / (f"libero_{method}_{profile}.mcap" if method == "town" else f"libero_{method}.mcap")
        out.unlink(missing_ok=True)
        counts = route_all(interface, inputs, out, source="<builtin>/libero_tasks.jsonl")
        matched = _goal_matches(out, goals)
        share = f"{matched}/{counts['authorized']}" if method != "raw_append" else "n/a"
        shown = profile if method == "town" else "-"
        print(
            f"{method:<11} {shown:<7} {counts['bypass']:>6} {counts['rejected']:>8} {counts['authorized']:>10} "
            f"{share:>10}  {out}"
        )
        written.append(out)
    print("goal-match: authorized capsules that name the task's bddl goal object and target\n")
    return written


def verify_demo(traces: list[Path]) -> int:
    """`town verify` over the demo's traces; prints the table, returns the verifier's exit code."""
    from verifier.cli import check_paths
    from verifier.report import overall_exit, render_table

    reports = list(check_paths(traces, jobs=1))
    print(render_table(reports))
    return overall_exit(reports)


def _goal_matches(trace: Path, goals: dict[str, list[list[str]]]) -> int:
    from schema.io import iter_trace
    from schema.records import Route

    matched: Counter[bool] = Counter()
    for record in iter_trace(trace):
        if isinstance(record, Route) and record.capsule is not None and record.input_id is not None:
            matched[capsule_matches_goal(record.capsule.object, record.capsule.target, goals[record.input_id])] += 1
    return matched[True]
