"""How close a route's float-decided choices came to going the other way (`schema.records.Margins`).

Three choices of a route depend on floating-point values: which memory entries make the top K,
their clip ranks, and the reranked `order`. A float32 encoder recomputed elsewhere may move each
similarity by a little; a choice flips only if a gap between two values is smaller than what they
can move together. Each margin is the smallest such gap. Values come with a key, the memory
entry's description: entries with equal descriptions get identical vectors in every run, so the
gap between them (0, or fixed by exact terms of the score) never flips and is left out.
"""

from __future__ import annotations

from collections.abc import Sequence

# (value, key): a similarity or a score, and the description of its memory entry.
Keyed = tuple[float, str]


def adjacent_gap(ranked: Sequence[Keyed]) -> float | None:
    """Smallest gap between consecutive values of a descending ranking, over pairs with different keys."""
    gaps = [a - b for (a, ka), (b, kb) in zip(ranked, ranked[1:], strict=False) if ka != kb]
    return min(gaps) if gaps else None


def boundary_gap(inside: Sequence[Keyed], outside: Sequence[Keyed]) -> float | None:
    """Smallest gap between a value kept (`inside`) and one left out (`outside`), over pairs with different keys.

    Both sequences descend and every kept value is >= every value left out.
    """
    gaps = [a - b for a, ka in inside for b, kb in outside if ka != kb]
    return min(gaps) if gaps else None
