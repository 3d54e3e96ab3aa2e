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


class RouteNumbering:
    """Route ids of one file: `<prefix>-<n>`, n = first, first + 1, ... in file order, 6 digits at least.

    An interface numbers its routes this way and writes the prefix and the first number into the
    run header (schema 1.2), so a route removed, moved, repeated or copied in from another run
    breaks the sequence even when `seq` and the `trace_end` counts were renumbered to match.
    Traces before 1.2 name no prefix: the first route's is taken, and it must start with the run
    id. Files whose routes were copied from another trace (`routes_copied`) are checked for uniqueness
    (`RouteIds`) and for ids that count up per prefix (gaps allowed: a subset of the source's routes).
    """

    def __init__(self, run_id: str, prefix: str | None, first: int, copied: bool) -> None:
        self.run_id, self.prefix, self.next, self.copied = run_id, prefix, first, copied
        self.first = first
        self.last: int | None = None
        self._seen = RouteIds()
        self._copied_last: dict[str, int] = {}

    def span(self) -> tuple[str, str, int, int] | None:
        """(run id, prefix, first number, last number) of the routes added, None before the first one."""
        if self.prefix is None or self.last is None:
            return None
        return self.run_id, self.prefix, self.first, self.last

    def add(self, route_id: str) -> str | None:
        """Why `route_id` cannot be the file's next route (None: it is)."""
        if self._seen.add(route_id):
            return "route_id logged twice"
        match = _NUMBERED.match(route_id)
        if match is None:
            return None if self.copied else f"route_id {route_id!r} is not of the form <prefix>-<number>"
        prefix, digits = match.group(1), match.group(2)
        if self.copied:
            # Copied routes keep the deployed gate's ids: a subset of its numbering, still counting up in file order.
            number, last = int(digits), self._copied_last.get(prefix)
            self._copied_last[prefix] = max(number, last if last is not None else number)
            if last is not None and number < last:
                return (f"route_id {route_id!r} after {prefix}-{last:0{len(digits)}d}: copied routes keep their "
                        "order, and their ids count up")  # fmt: skip
            return None
        if self.prefix is None:
            if prefix != self.run_id and not prefix.startswith(f"{self.run_id}-"):
                return f"route_id {route_id!r} does not carry the run id {self.run_id!r}: a route of another run"
            self.prefix = prefix
        expected = f"{self.prefix}-{self.next:06d}"
        self.next += 1
        if route_id == expected:
            self.last = self.next - 1
            return None
        if prefix != self.prefix:
            return f"route_id {route_id!r} has prefix {prefix!r}, the run's is {self.prefix!r}: a route of another run"
        # Resynchronise, so that one removed route is one finding, not one per route after it.
        self.next = int(digits) + 1
        self.last = self.next - 1
        return f"route_id {route_id!r} where {expected!r} comes next: routes removed, moved or added"
