"""Route-id uniqueness in constant memory for the usual case.

Interfaces number their routes: `<prefix>-<n>`, n counting up. `RouteIds` keeps, per prefix, the
numbers seen as a sorted list of disjoint closed intervals, so a file of a million consecutive
routes costs one interval, and a repeat is found however the file was edited (even a duplicated
route whose `seq` and counts were renumbered to look consistent). Ids of any other form are kept
in a set.
"""

from __future__ import annotations

import bisect
import re

_NUMBERED = re.compile(r"^(.*)-(\d+)$")


class RouteIds:
    """Remembers route ids; `add` says whether an id was seen before."""

    def __init__(self) -> None:
        # prefix -> (starts, ends): intervals [starts[i], ends[i]] of numbers seen, sorted, disjoint.
        self._intervals: dict[str, tuple[list[int], list[int]]] = {}
        self._other: set[str] = set()

    def add(self, route_id: str) -> bool:
        """Record `route_id`; True when it was already recorded."""
        match = _NUMBERED.match(route_id)
        if match is None:
            if route_id in self._other:
                return True
            self._other.add(route_id)
            return False
        prefix, digits = match.group(1), match.group(2)
        # "x-007" and "x-7" are different ids: keep the width in the key.
        key = f"{prefix}\x00{len(digits)}"
        n = int(digits)
        starts, ends = self._intervals.setdefault(key, ([], []))
        i = bisect.bisect_right(starts, n) - 1
        if i >= 0 and n <= ends[i]:
            return True
        joins_left = i >= 0 and ends[i] == n - 1
        joins_right = i + 1 < len(starts) and starts[i + 1] == n + 1
        if joins_left and joins_right:
            ends[i] = ends[i + 1]
            del starts[i + 1], ends[i + 1]
        elif joins_left:
            ends[i] = n
        elif joins_right:
            starts[i + 1] = n
        else:
            starts.insert(i + 1, n)
            ends.insert(i + 1, n)
        return False

    def intervals(self) -> int:
        """How many intervals are held (a measure of the memory used)."""
        return sum(len(s) for s, _ in self._intervals.values()) + len(self._other)
