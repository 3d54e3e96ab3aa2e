"""verifier.stats at large counts: the exact sums below 10^6 trials unchanged bit for bit, and past
it the log-space recurrence and the normal approximation against exact rationals, closed forms and
scipy. No timing is asserted (bench/stats_large.py measures them)."""

from __future__ import annotations

import math
import random
from decimal import Decimal, getcontext
from fractions import Fraction

import pytest
from scipy import stats as sp

from schema.cli_support import EXIT_OK, EXIT_USAGE
from verifier.stats import TIE_RELATIVE_TOLERANCE, WILSON_DIRECT_MAX_N, fisher_exact, mcnemar_exact, wilson
from verifier.stats_cli import MAX_DIGITS, main
from verifier.stats_large import EXACT, EXACT_MAX_N, LOG_SPACE, NORMAL


def _log_comb(n: int, k: int) -> float:
    return math.lgamma(n + 1) - (math.lgamma(k + 1) + math.lgamma(n - k + 1))


def _full_mcnemar(b: int, c: int) -> float:
    """The exact McNemar sum over every outcome, as verifier.stats computed it before the window."""
    n = b + c
    log_weights = [_log_comb(n, i) for i in range(n + 1)]
    top = max(log_weights)
    terms = [math.exp(w - top) for w in log_weights]
    return min(1.0, 2.0 * (math.fsum(terms[: min(b, c) + 1]) / math.fsum(terms)))


def _full_fisher(k1: int, n1: int, k2: int, n2: int) -> float:
    """The exact Fisher sum over the whole support, as verifier.stats computed it before the window."""
    s = k1 + k2
    low, high = max(0, s - n2), min(n1, s)
    log_weights = [_log_comb(n1, x) + _log_comb(n2, s - x) for x in range(low, high + 1)]
    threshold = log_weights[k1 - low] + math.log1p(TIE_RELATIVE_TOLERANCE)
    top = max(log_weights)
    terms = [math.exp(w - top) for w in log_weights]
    extreme = math.fsum(t for t, w in zip(terms, log_weights, strict=True) if w <= threshold)
    return min(1.0, extreme / math.fsum(terms))


def _rational_fisher(k1: int, n1: int, k2: int, n2: int) -> float:
    """The two-sided Fisher p-value in exact integer arithmetic (small supports only)."""
    s = k1 + k2
    weights = {x: math.comb(n1, x) * math.comb(n2, s - x) for x in range(max(0, s - n2), min(n1, s) + 1)}
    observed = weights[k1]
    extreme = sum(w for w in weights.values() if w * 10**7 <= observed * (10**7 + 1))
    return float(Fraction(extreme, sum(weights.values())))


def _near_half(rng: random.Random, n: int) -> int:
    return min(n, max(0, round(rng.gauss(n / 2, math.sqrt(n)))))


# ------------------------------------------------------------------------ below 10^6: unchanged


@pytest.mark.slow
def test_exact_tests_below_the_threshold_equal_the_full_sums_bit_for_bit() -> None:
    rng = random.Random(2026)
    mcnemar = [(b, c) for b in range(30) for c in range(30)]
    mcnemar += [(b, n - b) for n in (rng.randint(1, 60_000) for _ in range(40)) for b in (_near_half(rng, n),)]
    mcnemar += [(500_000, 500_000), (499_000, 501_000), (10, 999_990)]
    assert [mcnemar_exact(b, c).p_value for b, c in mcnemar] == [_full_mcnemar(b, c) for b, c in mcnemar]
    fisher = [(k1, 12, k2, 9) for k1 in range(13) for k2 in range(10) if 0 < k1 + k2 < 21]
    for _ in range(40):
        n1, n2 = rng.randint(1, 20_000), rng.randint(1, 20_000)
        rate = rng.random()
        fisher.append((round(n1 * rate), n1, min(n2, round(n2 * rate) + rng.randint(0, 40)), n2))
    fisher += [(249_000, 500_000, 251_000, 500_000), (5, 999_990, 3, 10)]
    for counts in fisher:
        result = fisher_exact(*counts)
        assert (result.p_value, result.method) == (_full_fisher(*counts), EXACT), counts


# -------------------------------------------------------------------------------- past 10^6

MCNEMAR_LARGE = [
    # (b, c, method): log-space while sd = sqrt(b + c) / 2 <= 1000, normal beyond.
    (1_000_001, 1_000_100, LOG_SPACE),
    (1_500_000, 1_502_000, LOG_SPACE),
    (1_000_000, 1_010_000, LOG_SPACE),  # p ~ 1.8e-12
    (1_999_000, 2_001_000, LOG_SPACE),
    (999_999_000, 1_000_001_000, NORMAL),
    (1_000_000_000, 1_000_200_000, NORMAL),  # p ~ 7.8e-6
    (49_990_000, 50_010_000, NORMAL),
]


@pytest.mark.parametrize(("b", "c", "method"), MCNEMAR_LARGE, ids=[f"{b}-{c}" for b, c, _ in MCNEMAR_LARGE])
def test_mcnemar_past_the_threshold_matches_scipy(b: int, c: int, method: str) -> None:
    result = mcnemar_exact(b, c)
    expected = float(sp.binomtest(min(b, c), b + c, 0.5).pvalue)
    assert result.method == method
    # The normal approximation of Binomial(n, 1/2) is off by O(z^4 / n) relative: 1e-6 is generous here.
    assert result.p_value == pytest.approx(expected, rel=1e-11 if method == LOG_SPACE else 1e-6)
    swapped = mcnemar_exact(c, b)
    assert (swapped.p_value, swapped.method) == (result.p_value, result.method)


@pytest.mark.parametrize(
    ("b", "c", "p_value"),
    [
        (1_000_000_000, 1_000_000_001, 1.0),  # adjacent counts: exactly 1 by symmetry
        (10**9, 10**9, 1.0),
        (1_500_000, 1_500_001, 1.0),  # the same in the log-space range
        (0, 2_000_000, 0.0),  # 2 * 2^-n, below the smallest double
        (3, 10**30, 0.0),
        (10**40, 10**40 + 1, 1.0),  # beyond any float's integer range
    ],
    ids=["adjacent-1e9", "equal-1e9", "adjacent-log-space", "one-sided", "huge-one-sided", "adjacent-1e40"],
)
def test_mcnemar_past_the_threshold_closed_forms(b: int, c: int, p_value: float) -> None:
    assert mcnemar_exact(b, c).p_value == p_value


FISHER_RATIONAL = [
    # Small supports (s or f small) with n1 + n2 > 10^6: exact rationals are cheap.
    (3, 100_000_000, 5, 10),
    (10, 2_000_000, 30, 2_000_000),
    (40, 3_000_000, 90, 2_000_000),
    (3, 10**30, 5, 10),  # beyond any float's integer range
    (10**8 - 2, 10**8, 7, 10),  # few failures instead of few successes
]


@pytest.mark.parametrize("counts", FISHER_RATIONAL, ids=[f"{a}/{b}-{c}/{d}" for a, b, c, d in FISHER_RATIONAL])
def test_fisher_past_the_threshold_equals_the_exact_rational(counts: tuple[int, int, int, int]) -> None:
    result = fisher_exact(*counts)
    assert result.method == LOG_SPACE
    assert result.p_value == pytest.approx(_rational_fisher(*counts), rel=1e-12)


FISHER_SCIPY = [
    ((600_000, 1_000_000, 610_000, 1_000_000), LOG_SPACE),  # p ~ 2e-47
    ((400_000, 500_000, 401_500, 501_000), LOG_SPACE),
    ((5_000, 1_000_000, 5_400, 1_000_000), LOG_SPACE),
    ((50_000_000, 100_000_000, 50_010_000, 100_000_000), NORMAL),  # n = 2 * 10^8, sd = 3536
    ((30_000_000, 100_000_000, 30_002_000, 100_000_000), NORMAL),
]


@pytest.mark.parametrize(("counts", "method"), FISHER_SCIPY, ids=["{}/{}-{}/{}".format(*c) for c, _ in FISHER_SCIPY])
def test_fisher_past_the_threshold_matches_scipy(counts: tuple[int, int, int, int], method: str) -> None:
    k1, n1, k2, n2 = counts
    result = fisher_exact(*counts)
    expected = float(sp.fisher_exact([[k1, n1 - k1], [k2, n2 - k2]]).pvalue)
    assert result.method == method
    # scipy's hypergeometric tail is itself ~1e-9 off at these sizes (see the rational test above).
    assert result.p_value == pytest.approx(expected, rel=1e-8 if method == LOG_SPACE else 1e-6)
    assert result.odds_ratio == (k1 * (n2 - k2)) / ((n1 - k1) * k2)


def test_fisher_past_the_threshold_closed_forms() -> None:
    # Equal rates: the observed table is the mode; p = 1.
    assert fisher_exact(10**8, 2 * 10**8, 10**8, 2 * 10**8).p_value == 1.0
    assert fisher_exact(1, 10**600, 1, 10**600).p_value == 1.0
    # Opposite extremes of a wide table: below the smallest double.
    assert fisher_exact(0, 10**8, 10**8, 10**8).p_value == 0.0
    # A ratio beyond the float range is an infinite odds ratio, not an OverflowError.
    assert fisher_exact(10**400 - 1, 10**400, 1, 10**400).odds_ratio == math.inf


def test_the_log_space_recurrence_agrees_with_the_exact_sums_where_both_run() -> None:
    # Both methods are exact: the recurrence (forced below the threshold) reproduces the lgamma sums.
    from verifier.stats_large import fisher_large, mcnemar_large

    rng = random.Random(9)
    for _ in range(60):
        n = rng.randint(2, EXACT_MAX_N // 50)
        b = _near_half(rng, n)
        assert mcnemar_large(b, n - b)[0] == pytest.approx(mcnemar_exact(b, n - b).p_value, rel=1e-10, abs=1e-300)
        n1, n2 = rng.randint(1, 3000), rng.randint(1, 3000)
        k1, k2 = rng.randint(1, n1), rng.randint(0, n2 - 1)
        p, method = fisher_large(k1, n1, k2, n2, TIE_RELATIVE_TOLERANCE)
        assert method == LOG_SPACE
        assert p == pytest.approx(fisher_exact(k1, n1, k2, n2).p_value, rel=1e-10, abs=1e-300)


# ------------------------------------------------------------------------------------ Wilson


def _wilson_decimal(k: int, n: int, z: float) -> tuple[Decimal, Decimal]:
    getcontext().prec = 60
    p, zz, nn = Decimal(k) / Decimal(n), Decimal(z) ** 2, Decimal(n)
    center = (p + zz / (2 * nn)) / (1 + zz / nn)
    delta = (Decimal(z) / nn.sqrt()) * (p * (1 - p) + zz / (4 * nn)).sqrt() / (1 + zz / nn)
    return center - delta, center + delta


@pytest.mark.parametrize(
    ("k", "n"),
    [(1, 10**305), (10**399, 10**400), (123_456_789, 10**16), (3 * 10**17, 10**18), (7, WILSON_DIRECT_MAX_N + 1)],
    ids=["1-of-1e305", "tenth-of-1e400", "1e16", "1e18", "just-past-the-direct-form"],
)
def test_wilson_at_huge_n_is_the_closed_form(k: int, n: int) -> None:
    interval = wilson(k, n)
    z = 1.959963984540054  # NormalDist().inv_cdf(0.975)
    low, high = _wilson_decimal(k, n, z)
    assert interval.low == pytest.approx(float(low), rel=1e-12)
    assert interval.high == pytest.approx(float(high), rel=1e-12)
    assert interval.low <= interval.p_hat <= interval.high


def test_wilson_at_large_n_matches_scipy_and_both_forms_agree() -> None:
    for k, n in ((123_456_789, 10**16), (3 * 10**17, 10**18), (5, 10**18)):
        theirs = sp.binomtest(k, n).proportion_ci(method="wilson")
        ours = wilson(k, n)
        assert ours.low == pytest.approx(theirs.low, rel=1e-12) and ours.high == pytest.approx(theirs.high, rel=1e-12)
    below, above = wilson(10**13, WILSON_DIRECT_MAX_N), wilson(10**13, WILSON_DIRECT_MAX_N + 1)
    assert below.low == pytest.approx(above.low, rel=1e-12) and below.high == pytest.approx(above.high, rel=1e-12)


# --------------------------------------------------------------------------------------- CLI


@pytest.mark.parametrize(
    ("argv", "line"),
    [
        (["mcnemar", "1000000000", "1000000001"],
         "mcnemar b=1000000000 c=1000000001: two-sided p = 1 (normal approximation, n > 10^6 and sd > 10^3)"),
        (["mcnemar", "1500000", "1502000"],
         "mcnemar b=1500000 c=1502000: exact two-sided p = 0.249 (summed in log space around the mode, n > 10^6)"),
        (["fisher", "50000000/100000000", "50010000/100000000"],
         "fisher 50000000/100000000 vs 50010000/100000000: odds ratio 0.9996, two-sided p = 0.157"
         " (normal approximation, n > 10^6 and sd > 10^3)"),
        (["wilson", "1", "1" + "0" * 305], "wilson 1/1" + "0" * 305 + ": p = 0.0000, 95% interval [0.0000, 0.0000]"),
    ],
    ids=["mcnemar-normal", "mcnemar-log-space", "fisher-normal", "wilson-huge"],
)  # fmt: skip
def test_cli_says_how_a_large_count_was_computed(argv: list[str], line: str,
                                                 capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    assert main(argv) == EXIT_OK
    assert capsys.readouterr() == (line + "\n", "")


def test_cli_json_names_the_method(capsys: pytest.CaptureFixture[str]) -> None:
    import json

    assert main(["fisher", "3/100000000", "5/10", "--json"]) == EXIT_OK
    assert json.loads(capsys.readouterr().out)["method"] == LOG_SPACE
    assert main(["mcnemar", "1000000000", "1000200000", "--json"]) == EXIT_OK
    assert json.loads(capsys.readouterr().out)["method"] == NORMAL


@pytest.mark.parametrize(
    ("argv", "argument"),
    [(["mcnemar", "1" * (MAX_DIGITS + 1), "3"], "B"), (["fisher", f"1/{'9' * 5000}", "1/2"], "K1/N1"),
     (["wilson", "1", "1" * 5000], "N")],
    ids=["mcnemar", "fisher", "wilson-past-int-str-limit"],
)  # fmt: skip
def test_cli_refuses_counts_with_too_many_digits(argv: list[str], argument: str,
                                                capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    assert main(argv) == EXIT_USAGE
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1
    assert err.startswith(f"town stats: usage error: {argument}: expected a count of at most {MAX_DIGITS} digits")
