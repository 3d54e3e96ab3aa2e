"""RouteIds finds every repeat, like a set, while holding intervals instead of ids."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from verifier.route_ids import RouteIds

ids = st.one_of(
    st.builds(lambda p, n, w: f"{p}-{n:0{w}d}", st.sampled_from(["run", "eval-a-s0", "x-y"]),
              st.integers(0, 60), st.integers(1, 6)),  # fmt: skip
    st.text(max_size=6),
)


@given(st.lists(ids, max_size=200))
def test_repeats_agree_with_a_set(sequence: list[str]) -> None:
    tracker, seen = RouteIds(), set()
    for route_id in sequence:
        assert tracker.add(route_id) == (route_id in seen), route_id
        seen.add(route_id)


def test_a_million_consecutive_routes_are_one_interval() -> None:
    tracker = RouteIds()
    assert not any(tracker.add(f"run-{n:06d}") for n in range(1_000_000))
    assert tracker.intervals() == 1
    assert tracker.add("run-000500")
    # Zero-padding matters: "run-7" is not "run-000007".
    assert not tracker.add("run-7")
