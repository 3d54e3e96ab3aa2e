"""The exact tests' p-values at large counts, in time that does not grow with the counts.

`verifier.stats` sums every outcome's probability from `math.lgamma` up to `EXACT_MAX_N` trials.
Past it that sum is both slow (one term per outcome: 2 * 10^9 terms for `mcnemar 10^9 10^9`) and
imprecise (its log weights are differences of lgamma values near n log n, whose rounding grows
with n). Two methods take over, chosen by the null distribution's standard deviation `sd`:

- `sd <= LOG_SPACE_MAX_SD`: the same exact p-value, summed in log space over the outcomes whose
  probability is within e^-760 of the mode's (beyond them every term is 0.0 in double precision,
  and log-concavity bounds their total), each log weight a prefix sum, from the mode, of the logs
  of exact ratios of consecutive probabilities: about 1e-14 from the exact rational value at any
  n tried (scipy's own hypergeometric tail is ~1e-9 off there).
- `sd > LOG_SPACE_MAX_SD`: the normal approximation with continuity correction, O(1) in n. Both
  null distributions are then within skewness 1/sd of symmetric. Measured against the exact sums
  just past the limit (sd 1000 to 6000): at most 1.4e-3 relative for Fisher tables with unequal
  margins, 1.5e-5 for McNemar (Binomial(n, 1/2) is symmetric); both shrink as sd grows (McNemar:
  ~1e-11 at n = 2 * 10^9). Each result says which method computed it.

Counts may be any size (Python integers): no count is converted to a float, only their logarithms
and correctly rounded ratios of integer products (the recurrence needs n < 2^500 for those ratios
to be floats; beyond, the normal approximation).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from itertools import accumulate, islice

import numpy as np

# Up to this many trials (b + c for McNemar, n1 + n2 for Fisher) the exact tests sum every outcome
# from lgamma, as they always have: there their log weights round to ~1e-9 and their sums take
# milliseconds (only the terms that are not exactly 0.0 are computed).
EXACT_MAX_N = 10**6
# Past EXACT_MAX_N, the largest standard deviation (in outcomes) for which the exact p-value is
# still summed, by the log-space recurrence (about 80 terms per unit of sd, ~0.05 s at the limit);
# past it, the normal approximation.
LOG_SPACE_MAX_SD = 1000.0
# exp() of a log weight this far below the largest is exactly 0.0 (the smallest subnormal double
# is e^-744.4): such terms add nothing to a sum, so sums skip them without changing a bit.
NEGLIGIBLE_LOG = -760.0
# A safety stop for the recurrence (never reached within LOG_SPACE_MAX_SD): past it, the normal
# approximation, so that no input can make a test run long.
_MAX_STEPS = 400_000
# The recurrence's ratios of products of counts are floats only below this many trials.
_RATIO_MAX_N = 2**500

# How a p-value was computed (the `method` field of the results).
EXACT = "exact"
LOG_SPACE = "log-space"
NORMAL = "normal"
# What `town stats` prints after a p-value that the full lgamma sum did not compute.
METHOD_NOTES = {
    EXACT: "",
    LOG_SPACE: "summed in log space around the mode, n > 10^6",
    NORMAL: "normal approximation, n > 10^6 and sd > 10^3",
}

# Outcomes whose log ratios are computed in one list (one prefix sum) at a time.
_CHUNK = 1024

# The ratios w(x + 1) / w(x) (or w(x - 1) / w(x)) of consecutive weights, for each x of a range.
Ratios = Callable[[range], list[float]]


def window(log_weight: Callable[[int], float], low: int, high: int, mode: int) -> tuple[int, int]:
    """[lo, hi] within [low, high], outside which every log weight is below log_weight(mode) + NEGLIGIBLE_LOG.

    The weights must be log-concave with their maximum at (or next to) `mode`, as binomial and
    hypergeometric weights are: the two ends are then found by bisection, in O(log n) evaluations.
    """
    floor = log_weight(mode) + NEGLIGIBLE_LOG
    a, b = low, mode
    while a < b:  # leftmost x in [low, mode] with log_weight(x) >= floor
        middle = (a + b) // 2
        if log_weight(middle) >= floor:
            b = middle
        else:
            a = middle + 1
    lo = a
    a, b = mode, high
    while a < b:  # rightmost x in [mode, high] with log_weight(x) >= floor
        middle = (a + b + 1) // 2
        if log_weight(middle) >= floor:
            a = middle
        else:
            b = middle - 1
    return lo, a


def _side(start: int, stop: int, step: int, ratios: Ratios) -> list[float] | None:
    """Log weights relative to w(start) at start + step, start + 2 step, ... up to `stop`, until they fall
    below NEGLIGIBLE_LOG (the weights are log-concave, so they only fall further); None past `_MAX_STEPS`.

    Each chunk's prefix sums start from the exactly rounded (fsum) total of the chunks before it, so the
    rounding of the running sum stays below ~1e-11 however long the walk.
    """
    found: list[float] = []
    base = 0.0
    x = start
    while x != stop and base >= NEGLIGIBLE_LOG:
        if len(found) >= _MAX_STEPS:
            return None
        end = min(x + _CHUNK, stop) if step > 0 else max(x - _CHUNK, stop)
        logs = list(map(math.log, ratios(range(x, end, step))))
        found += islice(accumulate(logs, initial=base), 1, None)
        base += math.fsum(logs)
        x = end
    return found


def log_space_weights(mode: int, low: int, high: int, up: Ratios, down: Ratios) -> tuple[int, np.ndarray] | None:
    """(first outcome, log weights relative to the mode's) over the window of non-negligible outcomes.

    `up(xs)` lists w(x + 1) / w(x) and `down(xs)` lists w(x - 1) / w(x) for the x in `xs`. None when
    the window would be longer than the recurrence's safety stop.
    """
    right = _side(mode, high, 1, up)
    left = _side(mode, low, -1, down)
    if right is None or left is None:
        return None
    return mode - len(left), np.array([*reversed(left), 0.0, *right])


def _share(log_weights: np.ndarray, kept: np.ndarray) -> float:
    """sum(w[kept]) / sum(w) from log weights (numpy's pairwise sums: rounding ~1e-15 at 10^5 terms)."""
    terms = np.exp(log_weights - log_weights.max())
    return min(1.0, float(terms[kept].sum() / terms.sum()))


def _two_sided_normal(log_z: float) -> float:
    """2 * Phi(-z) for z = exp(log_z) > 0, accurate far into the tail (erfc, not 1 - Phi)."""
    return min(1.0, math.erfc(math.exp(log_z) / math.sqrt(2.0)))


def mcnemar_large(b: int, c: int) -> tuple[float, str]:
    """(p-value, method) of the exact McNemar test for b + c > EXACT_MAX_N discordant pairs.

    p = min(1, 2 P(X <= min(b, c))), X ~ Binomial(b + c, 1/2), as `mcnemar_exact` defines it.
    """
    n, m = b + c, min(b, c)
    if 0.5 * math.log(n) - math.log(2.0) <= math.log(LOG_SPACE_MAX_SD):
        if abs(b - c) <= 1:
            return 1.0, LOG_SPACE  # by symmetry P(X <= min(b, c)) >= 1/2 exactly

        def up(xs: range) -> list[float]:
            return [(n - i) / (i + 1) for i in xs]

        def down(xs: range) -> list[float]:
            return [i / (n - i + 1) for i in xs]

        walked = log_space_weights(n // 2, 0, n, up, down)
        if walked is not None:
            start, log_weights = walked
            return min(1.0, 2.0 * _share(log_weights, np.arange(start, start + len(log_weights)) <= m)), LOG_SPACE
    # z = (min + 1/2 - n/2) / (sqrt(n) / 2) = -gap / sqrt(n); gap <= 0 means p = 1.
    gap = n - 2 * m - 1
    if gap <= 0:
        return 1.0, NORMAL
    return _two_sided_normal(math.log(gap) - 0.5 * math.log(n)), NORMAL


def fisher_large(k1: int, n1: int, k2: int, n2: int, tie_tolerance: float) -> tuple[float, str]:
    """(p-value, method) of the two-sided Fisher exact test for n1 + n2 > EXACT_MAX_N trials.

    Both columns must be non-empty (k1 + k2 >= 1 successes and failures). The exact p-value sums the
    tables at most (1 + tie_tolerance) times as likely as the observed one, as `fisher_exact` does;
    the approximation is 2 * Phi(-(|k1 - mean| - 1/2) / sd) for the hypergeometric mean and sd.
    """
    total, successes = n1 + n2, k1 + k2
    failures = total - successes
    log_margins = math.log(n1) + math.log(n2) + math.log(successes) + math.log(failures)
    log_variance = log_margins - 2.0 * math.log(total) - math.log(total - 1)
    if 0.5 * log_variance <= math.log(LOG_SPACE_MAX_SD) and total < _RATIO_MAX_N:
        low, high = max(0, successes - n2), min(n1, successes)
        mode = min(high, max(low, (n1 + 1) * (successes + 1) // (total + 2)))
        spare = n2 - successes  # n2 - s + x is the second group's failures when the first has x successes

        # Exact integer products, one correctly rounded division each.
        def up(xs: range) -> list[float]:
            return [(n1 - x) * (successes - x) / ((x + 1) * (spare + x + 1)) for x in xs]

        def down(xs: range) -> list[float]:
            return [x * (spare + x) / ((n1 - x + 1) * (successes - x + 1)) for x in xs]

        walked = log_space_weights(mode, low, high, up, down)
        if walked is not None:
            start, log_weights = walked
            if not start <= k1 < start + len(log_weights):
                return 0.0, LOG_SPACE  # below e^-760 of the mode: no double is smaller than its p
            threshold = log_weights[k1 - start] + math.log1p(tie_tolerance)
            return _share(log_weights, log_weights <= threshold), LOG_SPACE
    # |k1 - mean| - 1/2 = (2 |k1 N - n1 s| - N) / (2 N), in integers; N sd = sqrt(n1 n2 s f / (N - 1)).
    gap = 2 * abs(k1 * total - n1 * successes) - total
    if gap <= 0:
        return 1.0, NORMAL
    log_z = math.log(gap) - math.log(2.0) - 0.5 * (log_margins - math.log(total - 1))
    return _two_sided_normal(log_z), NORMAL
