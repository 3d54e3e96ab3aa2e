"""Small builders shared by tests."""

from __future__ import annotations

import json

from town_core.memory import Memory, parse_memory


def make_memory(*entries: tuple[str, str, str, str, str], source: str = "<test>") -> Memory:
    """A memory from (id, description, object, relation, target) tuples."""
    rows = [
        {
            "id": i,
            "description": d,
            "context": {"object": o, "relation": r, "target": t},
            "raw_plan": f"Step 1: grasp the {o}. Step 2: place it {r} the {t}.",
            "hint": f"{o} -> {t}",
        }
        for i, d, o, r, t in entries
    ]
    return parse_memory(json.dumps({"format": "town-memory", "version": 1, "entries": rows}), source)
