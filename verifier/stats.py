"""The paper's statistics, exact and dependency-light: Wilson intervals, Fisher and McNemar exact tests,
and the paired-cell bootstrap.

The paper reports Wilson 95% intervals for the paired Top-K results, a two-sided Fisher exact test for
physical PiPER success (79/150 vs 118/150, p = 3.16e-6), exact McNemar tests for the prompt-form
audit, and a bootstrap interval that "resamples its 28 matched suite--axis cells" for LIBERO-Plus.

Only the standard library and numpy are used: scipy is a test-time reference, not a dependency. The
exact tests sum probabilities in log space (``math.lgamma``) and normalise by the total mass over
the support, so the p-values agree with scipy to about 1e-11 relative error at the counts robot
evaluations produce, and never exceed 1.

Large counts answer in milliseconds too. Up to `EXACT_MAX_N` = 10^6 trials the exact tests sum
every outcome from lgamma (skipping only terms that are exactly 0.0 in double precision, so the
result is bit for bit the full sum); past it `verifier.stats_large` takes over: the same exact
p-value by a log-space recurrence while the null distribution is narrow (sd <= 1000 outcomes), the
normal approximation with continuity correction beyond. Each result's `method` says which, and
`town stats` prints it. The Wilson interval is closed-form at every n (past 10^15 it is evaluated
in a form that never converts n to a float, so n may exceed the float range).
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass
from statistics import NormalDist
from typing import SupportsIndex

import numpy as np

from schema.errors import UsageError
from verifier.stats_large import EXACT, EXACT_MAX_N, fisher_large, mcnemar_large, window

# Two-sided rule of the exact tests: an outcome is "as extreme" as the observed one when its
# probability is at most the observed probability times (1 + this). It absorbs rounding in the log
# weights, so mathematically tied outcomes are counted together; R's fisher.test and scipy's
# binomtest use the same 1e-7.
TIE_RELATIVE_TOLERANCE = 1e-7
# Past this many trials the Wilson interval is evaluated as (p + r/2 +- sqrt(r (p q + r/4))) / (1 + r),
# r = z^2 / n: the same interval, without the float(n) that overflows past 1.8e308.
WILSON_DIRECT_MAX_N = 10**15
# Bootstrap resamples are drawn this many at a time, to bound memory; the chunking is fixed so the
# random stream, and hence every result, depends only on the inputs and the seed.
_BOOTSTRAP_CHUNK = 1024


class StatsInputError(UsageError):
    """A statistic was called with impossible arguments (negative counts, k > n, an empty sample, ...)."""

    def __init__(self, argument: str, problem: str) -> None:
        self.argument, self.problem = argument, problem
        super().__init__(f"{argument}: {problem}")


@dataclass(frozen=True)
class Interval:
    """A binomial proportion with its Wilson score interval."""

    # Successes.
    k: int
    # Trials.
    n: int
    # The point estimate k / n.
    p_hat: float
    # Lower end of the interval; exactly 0.0 when k = 0.
    low: float
    # Upper end of the interval; exactly 1.0 when k = n.
    high: float
    # The interval's two-sided coverage, e.g. 0.95.
    confidence: float


@dataclass(frozen=True)
class FisherResult:
    """A two-sided Fisher exact test on a 2x2 table of successes and failures."""

    # Sample odds ratio (k1 * f2) / (f1 * k2); inf when f1 * k2 = 0 < k1 * f2, nan when a column is empty.
    odds_ratio: float
    # Two-sided p-value: the probability, given the margins, of a table no more likely than the observed one.
    p_value: float
    # ((k1, n1 - k1), (k2, n2 - k2)): one row per group, successes then failures.
    table: tuple[tuple[int, int], tuple[int, int]]
    # How p_value was computed: "exact" (every table, n1 + n2 <= 10^6), "log-space" (the exact value
    # by recurrence) or "normal" (approximation); see verifier.stats_large.
    method: str = EXACT


@dataclass(frozen=True)
class McNemarResult:
    """An exact McNemar test on the discordant pairs of a paired binary comparison."""

    # Pairs where only the first method succeeded.
    b: int
    # Pairs where only the second method succeeded.
    c: int
    # Two-sided exact p-value, min(1, 2 * P(X <= min(b, c))) with X ~ Binomial(b + c, 1/2); 1.0 when b = c = 0.
    p_value: float
    # How p_value was computed: "exact" (b + c <= 10^6), "log-space" or "normal"; see verifier.stats_large.
    method: str = EXACT


@dataclass(frozen=True)
class Cell:
    """One matched evaluation cell (e.g. suite x axis): the same n episodes run under methods A and B."""

    # The cell's name, unique within a comparison, e.g. "spatial/camera".
    key: str
    # Episodes in the cell, the same for both methods.
    n: int
    # Successes of method A (the baseline) in the cell.
    successes_a: int
    # Successes of method B (the treatment) in the cell.
    successes_b: int


@dataclass(frozen=True)
class BootstrapResult:
    """The episode-weighted success-rate difference B - A with its paired-cell percentile interval."""

    # sum(successes_b - successes_a) / sum(n) over all cells, as a fraction (0.0361 is 3.61 points).
    difference: float
    # Lower percentile of the resampled differences.
    low: float
    # Upper percentile of the resampled differences.
    high: float
    # Number of matched cells resampled.
    cells: int
    # Episodes per method, sum(n).
    episodes: int
    # Bootstrap resamples drawn.
    resamples: int
    # Seed of the numpy PCG64 generator the resamples were drawn from.
    seed: int
    # The interval's two-sided coverage, e.g. 0.95.
    confidence: float


def wilson(k: int, n: int, confidence: float = 0.95) -> Interval:
    """The Wilson score interval for k successes in n trials (two-sided, without continuity correction).

    Agrees with ``scipy.stats.binomtest(k, n).proportion_ci(confidence, method="wilson")``, including
    its exact 0.0 lower end at k = 0 and 1.0 upper end at k = n. Raises `StatsInputError` unless
    0 <= k <= n, n >= 1 and 0 < confidence < 1.
    """
    k, n = _count("k", k), _count("n", n)
    _require_trials("n", n)
    _require_at_most("k", k, "n", n)
    confidence = _confidence(confidence)
    z = NormalDist().inv_cdf(0.5 + 0.5 * confidence)
    p_hat = k / n
    if n <= WILSON_DIRECT_MAX_N:
        # Newcombe (1998), method 3, written as scipy writes it.
        denom = 2 * (n + z * z)
        center = (2 * n * p_hat + z * z) / denom
        delta = z / denom * math.sqrt(4 * n * p_hat * (1 - p_hat) + z * z)
    else:
        # The same interval divided through by 2n; sqrt(r) from logarithms, since n may not fit a float.
        root_r = math.exp(math.log(z) - 0.5 * math.log(n))
        r = root_r * root_r
        center = (p_hat + r / 2) / (1 + r)
        delta = root_r * math.sqrt(p_hat * (1 - p_hat) + r / 4) / (1 + r)
    low = 0.0 if k == 0 else center - delta
    high = 1.0 if k == n else center + delta
    return Interval(k=k, n=n, p_hat=p_hat, low=low, high=high, confidence=confidence)


def fisher_exact(k1: int, n1: int, k2: int, n2: int) -> FisherResult:
    """The two-sided Fisher exact test of k1/n1 against k2/n2 successes.

    The table is ((k1, n1 - k1), (k2, n2 - k2)). The p-value sums the hypergeometric probabilities
    (margins fixed) of every table at most as likely as the observed one, within a relative tolerance
    of `TIE_RELATIVE_TOLERANCE`; the odds ratio is the sample (unconditional) one. Both agree with
    ``scipy.stats.fisher_exact`` on the same table, including its conventions for zero cells: inf when
    exactly the denominator is zero, nan (and p = 1) when all trials succeeded or all failed. Raises
    `StatsInputError` unless 0 <= k1 <= n1, 0 <= k2 <= n2 and n1, n2 >= 1. Past `EXACT_MAX_N` trials
    the p-value comes from `verifier.stats_large.fisher_large` (`method` says how).
    """
    k1, n1, k2, n2 = _count("k1", k1), _count("n1", n1), _count("k2", k2), _count("n2", n2)
    _require_trials("n1", n1)
    _require_trials("n2", n2)
    _require_at_most("k1", k1, "n1", n1)
    _require_at_most("k2", k2, "n2", n2)
    f1, f2 = n1 - k1, n2 - k2
    table = ((k1, f1), (k2, f2))
    successes = k1 + k2
    if successes == 0 or f1 + f2 == 0:
        # One column is empty: every table with these margins is the observed one.
        return FisherResult(odds_ratio=math.nan, p_value=1.0, table=table)
    try:
        odds_ratio = k1 * f2 / (f1 * k2) if f1 > 0 and k2 > 0 else math.inf
    except OverflowError:  # integers whose ratio exceeds the float range
        odds_ratio = math.inf
    if n1 + n2 > EXACT_MAX_N:
        p_value, method = fisher_large(k1, n1, k2, n2, TIE_RELATIVE_TOLERANCE)
        return FisherResult(odds_ratio=odds_ratio, p_value=p_value, table=table, method=method)

    # Given the margins, k1 ~ Hypergeometric: weight C(n1, x) C(n2, successes - x) for x in the support.
    def log_weight(x: int) -> float:
        return _log_comb(n1, x) + _log_comb(n2, successes - x)

    low, high = max(0, successes - n2), min(n1, successes)
    mode = min(high, max(low, (n1 + 1) * (successes + 1) // (n1 + n2 + 2)))
    # Tables outside the window weigh exactly 0.0 after exp: the sums are the full support's.
    lo, hi = window(log_weight, low, high, mode)
    log_weights = [log_weight(x) for x in range(lo, hi + 1)]
    return FisherResult(odds_ratio=odds_ratio, p_value=_two_sided(log_weights, log_weight(k1)), table=table)


def mcnemar_exact(b: int, c: int) -> McNemarResult:
    """The exact (binomial) McNemar test on b and c discordant pairs.

    Under the null each discordant pair favours either method with probability 1/2, so the p-value is
    min(1, 2 * P(X <= min(b, c))) for X ~ Binomial(b + c, 1/2); it agrees with
    ``scipy.stats.binomtest(min(b, c), b + c, 0.5).pvalue``. With no discordant pairs there is no
    evidence either way and the p-value is 1.0. Raises `StatsInputError` on negative counts. Past
    `EXACT_MAX_N` pairs the p-value comes from `verifier.stats_large.mcnemar_large` (`method` says how).
    """
    b, c = _count("b", b), _count("c", c)
    n = b + c
    if n == 0:
        return McNemarResult(b=b, c=c, p_value=1.0)
    if n > EXACT_MAX_N:
        p_value, method = mcnemar_large(b, c)
        return McNemarResult(b=b, c=c, p_value=p_value, method=method)
    # Outcomes outside the window weigh exactly 0.0 after exp: the sums are the full support's.
    lo, hi = window(lambda i: _log_comb(n, i), 0, n, n // 2)
    log_weights = [_log_comb(n, i) for i in range(lo, hi + 1)]
    top = max(log_weights)
    terms = [math.exp(w - top) for w in log_weights]
    # The weights are symmetric bit for bit (see _log_comb), so when b and c differ by at most one
    # the two halves sum to the same float and the p-value is exactly 1.0.
    lower_tail = math.fsum(terms[: max(0, min(b, c) + 1 - lo)]) / math.fsum(terms)
    return McNemarResult(b=b, c=c, p_value=min(1.0, 2.0 * lower_tail))


def paired_cell_bootstrap(
    cells: Sequence[Cell], *, resamples: int = 10000, seed: int = 0, confidence: float = 0.95
) -> BootstrapResult:
    """The episode-weighted success-rate difference B - A over matched cells, with a bootstrap interval.

    The statistic is sum(successes_b - successes_a) / sum(n): each cell counts by its episodes, as
    in the paper's weighted means. Each resample draws len(cells) cells with replacement (a cell's
    A and B outcomes stay together, which is what makes it paired) and recomputes the statistic; the
    interval is the (1 - confidence) / 2 and (1 + confidence) / 2 percentiles of the resampled
    statistics (numpy's default linear interpolation). Draws come from
    ``numpy.random.Generator(PCG64(seed))`` after sorting the cells by key, so the result depends only
    on the set of cells, `resamples` and `seed` (for a given numpy version). The interval describes
    variation across matched cells, not run-to-run variation. Raises `StatsInputError` on an empty or
    malformed cell list, duplicate keys, resamples < 1, a negative seed, or confidence outside (0, 1).
    """
    if len(cells) == 0:
        raise StatsInputError("cells", "expected at least one matched cell, found none")
    resamples, seed = _count("resamples", resamples), _count("seed", seed)
    _require_trials("resamples", resamples)
    confidence = _confidence(confidence)
    ordered = sorted(_checked_cell(index, cell) for index, cell in enumerate(cells))
    for (key, *_), (next_key, *_) in zip(ordered, ordered[1:], strict=False):
        if key == next_key:
            raise StatsInputError("cells", f"duplicate cell key {key!r}")
    episodes = np.array([n for _, n, _ in ordered], dtype=np.int64)
    gains = np.array([gain for _, _, gain in ordered], dtype=np.int64)
    total_episodes = int(episodes.sum())
    difference = int(gains.sum()) / total_episodes

    rng = np.random.Generator(np.random.PCG64(seed))
    count = len(ordered)
    statistics = np.empty(resamples, dtype=np.float64)
    for start in range(0, resamples, _BOOTSTRAP_CHUNK):
        rows = min(_BOOTSTRAP_CHUNK, resamples - start)
        drawn = rng.integers(0, count, size=(rows, count))
        statistics[start : start + rows] = gains[drawn].sum(axis=1) / episodes[drawn].sum(axis=1)
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(statistics, [tail, 1.0 - tail])
    return BootstrapResult(
        difference=difference,
        low=float(low),
        high=float(high),
        cells=count,
        episodes=total_episodes,
        resamples=resamples,
        seed=seed,
        confidence=confidence,
    )


def _two_sided(log_weights: list[float], observed: float) -> float:
    """P(outcome no more likely than the observed one, of log weight `observed`), from unnormalised
    log probabilities (outcomes missing from `log_weights` weigh exactly 0.0 after exp)."""
    threshold = observed + math.log1p(TIE_RELATIVE_TOLERANCE)
    top = max(log_weights)
    terms = [math.exp(w - top) for w in log_weights]
    extreme = math.fsum(t for t, w in zip(terms, log_weights, strict=True) if w <= threshold)
    return min(1.0, extreme / math.fsum(terms))


def _log_comb(n: int, k: int) -> float:
    """log C(n, k); the sum in brackets is commutative, so _log_comb(n, k) == _log_comb(n, n - k) exactly."""
    return math.lgamma(n + 1) - (math.lgamma(k + 1) + math.lgamma(n - k + 1))


def _count(name: str, value: object) -> int:
    """A non-negative whole number, or a StatsInputError naming the argument."""
    if isinstance(value, bool) or not isinstance(value, SupportsIndex):
        raise StatsInputError(name, f"expected a whole number, found {value!r}")
    number = operator.index(value)
    if number < 0:
        raise StatsInputError(name, f"expected a count >= 0, found {number}")
    return int(number)


def _require_trials(name: str, n: int) -> None:
    if n == 0:
        raise StatsInputError(name, "expected at least 1, found 0")


def _require_at_most(k_name: str, k: int, n_name: str, n: int) -> None:
    if k > n:
        raise StatsInputError(k_name, f"expected {k_name} <= {n_name} = {n}, found {k}")


def _confidence(value: object) -> float:
    """A confidence level strictly between 0 and 1, or a StatsInputError."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise StatsInputError("confidence", f"expected a number in (0, 1), found {value!r}")
    level = float(value)
    if not 0.0 < level < 1.0:  # also rejects nan
        raise StatsInputError("confidence", f"expected a number in (0, 1), found {value!r}")
    return level


def _checked_cell(index: int, cell: Cell) -> tuple[str, int, int]:
    """(key, n, successes_b - successes_a) for a valid cell, or a StatsInputError naming the cell."""
    where = f"cells[{index}]"
    if not isinstance(cell, Cell):
        raise StatsInputError(where, f"expected a Cell, found {type(cell).__name__}")
    if not isinstance(cell.key, str) or not cell.key:
        raise StatsInputError(f"{where}.key", f"expected a non-empty string, found {cell.key!r}")
    n = _count(f"{where}.n", cell.n)
    _require_trials(f"{where}.n", n)
    successes_a = _count(f"{where}.successes_a", cell.successes_a)
    successes_b = _count(f"{where}.successes_b", cell.successes_b)
    _require_at_most(f"{where}.successes_a", successes_a, f"{where}.n", n)
    _require_at_most(f"{where}.successes_b", successes_b, f"{where}.n", n)
    return cell.key, n, successes_b - successes_a
