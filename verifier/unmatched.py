"""`town report`'s "Episodes without a partner": per pair of arms, the episodes the paired comparison leaves out.

An episode with an initial-state hash pairs with the other arm's episode on the same initial state (the
`paired_outcomes` view); one re-run from another seed, or missing from one arm, has no partner and would
otherwise only show as a smaller pair count. `verifier.audit_report.unmatched_blocks` renders the rows.
"""

from __future__ import annotations

from collections import defaultdict
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import duckdb

HEADING = "Episodes without a partner"
NOTE = ("Episodes of one arm with no episode of the other arm on the same initial state (same suite, task, axis and "
        "cell): the paired comparison of that pair of arms leaves them out. An episode re-run from another seed, or "
        "missing from one arm, shows here.")  # fmt: skip
HEADER = ("policy", "A", "B", "A episodes without a B partner", "B episodes without an A partner")

Key = tuple[Any, ...]


def unmatched_rows(con: duckdb.DuckDBPyConnection, episodes: str, shown: int = 5) -> list[tuple[str, ...]]:
    """Per pair of arms (method/profile of one policy) of `episodes` (a table or subquery with the columns of
    `arm_episodes`) whose initial states differ: the policy, both arms, and each arm's episodes without a partner
    (count, then up to `shown` ids). Empty when every episode with an initial-state hash has its partner."""
    cursor = con.execute(f"SELECT policy_id, method, profile, suite, task, axis, cell, initial_state_sha256, "
                         f"episode_id FROM {episodes} WHERE initial_state_sha256 IS NOT NULL")  # fmt: skip
    arms: dict[tuple[str | None, str], dict[Key, list[str]]] = defaultdict(lambda: defaultdict(list))
    for policy, method, profile, *key, episode_id in cursor.fetchall():
        arms[(policy, f"{method}/{profile}")][tuple(key)].append(str(episode_id))

    def alone(mine: dict[Key, list[str]], theirs: dict[Key, list[str]]) -> str:
        ids = sorted(e for key, found in mine.items() if key not in theirs for e in found)
        more = f", ... ({len(ids) - shown} more)" if len(ids) > shown else ""
        return f"{len(ids)}: " + ", ".join(ids[:shown]) + more

    rows: list[tuple[str, ...]] = []
    names = sorted(arms, key=lambda k: (str(k[0]), k[1]))
    for i, (policy, a) in enumerate(names):
        for policy_b, b in names[i + 1 :]:
            ea, eb = arms[(policy, a)], arms[(policy_b, b)]
            if policy_b == policy and set(ea) != set(eb):
                rows.append((policy or "-", a, b, alone(ea, eb), alone(eb, ea)))
    return rows
