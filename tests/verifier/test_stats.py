"""verifier.stats and `town stats` against scipy (a dev-only reference) and the paper's published counts."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from collections.abc import Callable

import numpy as np
import pytest
from scipy import stats as sp

from schema.cli_support import EXIT_OK, EXIT_USAGE
from schema.errors import UsageError
from verifier.stats import (
    BootstrapResult,
    Cell,
    StatsInputError,
    fisher_exact,
    mcnemar_exact,
    paired_cell_bootstrap,
    wilson,
)
from verifier.stats_cli import main

# The paper's PiPER comparison: Base 79/150, TOWN-VLA 118/150, "p=3.16\times10^{-6}, Fisher exact test".
PIPER_BASE, PIPER_TOWN, PIPER_TRIALS, PIPER_P = 79, 118, 150, "3.16e-06"
# Agreement with scipy demanded of the exact tests (relative), and of Wilson ends (absolute).
P_RTOL, WILSON_ATOL = 1e-9, 1e-13


def _close(ours: float, theirs: float) -> bool:
    # Below ~1e-300 both sides are at the edge of double precision; 0.0 and a subnormal agree.
    return (ours < 1e-300 and theirs < 1e-300) or math.isclose(ours, theirs, rel_tol=P_RTOL)


def _same_ratio(ours: float, theirs: float) -> bool:
    return (math.isnan(ours) and math.isnan(theirs)) or ours == theirs


# ---------------------------------------------------------------------------------------- Wilson


@pytest.mark.slow
def test_wilson_matches_scipy_on_a_grid() -> None:
    wrong = []
    for confidence in (0.5, 0.95, 0.999):
        for n in range(1, 61):
            for k in range(n + 1):
                ours = wilson(k, n, confidence)
                theirs = sp.binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
                if abs(ours.low - theirs.low) > WILSON_ATOL or abs(ours.high - theirs.high) > WILSON_ATOL:
                    wrong.append((k, n, confidence, ours, theirs))
    assert wrong == []


def test_wilson_matches_scipy_on_large_counts() -> None:
    rng = np.random.default_rng(7)
    for n in rng.integers(100, 200_000, size=200):
        k = int(rng.integers(0, n + 1))
        ours, theirs = wilson(k, int(n)), sp.binomtest(k, int(n)).proportion_ci(method="wilson")
        assert ours.low == pytest.approx(theirs.low, abs=WILSON_ATOL)
        assert ours.high == pytest.approx(theirs.high, abs=WILSON_ATOL)


def test_wilson_ends_are_exact_at_zero_and_all_successes() -> None:
    assert wilson(0, 10).low == 0.0
    assert wilson(10, 10).high == 1.0
    interval = wilson(79, 150)
    assert (interval.k, interval.n, interval.p_hat, interval.confidence) == (79, 150, 79 / 150, 0.95)
    assert interval.low < interval.p_hat < interval.high


# ---------------------------------------------------------------------------------------- Fisher


def _fisher_mismatch(k1: int, n1: int, k2: int, n2: int) -> tuple[object, ...] | None:
    ours = fisher_exact(k1, n1, k2, n2)
    theirs = sp.fisher_exact([[k1, n1 - k1], [k2, n2 - k2]])
    if _close(ours.p_value, float(theirs.pvalue)) and _same_ratio(ours.odds_ratio, float(theirs.statistic)):
        return None
    return (k1, n1, k2, n2, ours, theirs)


@pytest.mark.slow
def test_fisher_matches_scipy_on_every_small_table() -> None:
    # Every table with 1 <= n1, n2 <= 12, zero cells and empty columns included.
    wrong = [
        bad
        for n1 in range(1, 13)
        for n2 in range(1, 13)
        for k1 in range(n1 + 1)
        for k2 in range(n2 + 1)
        if (bad := _fisher_mismatch(k1, n1, k2, n2)) is not None
    ]
    assert wrong == []


def test_fisher_matches_scipy_on_large_tables() -> None:
    rng = np.random.default_rng(11)
    wrong = []
    for _ in range(300):
        n1, n2 = (int(v) for v in rng.integers(1, 3000, size=2))
        # Mostly similar rates (moderate p-values), sometimes anything (tiny ones).
        rate = rng.uniform()
        if rng.uniform() < 0.7:
            k1, k2 = int(rng.binomial(n1, rate)), int(rng.binomial(n2, rate))
        else:
            k1, k2 = int(rng.integers(0, n1 + 1)), int(rng.integers(0, n2 + 1))
        if (bad := _fisher_mismatch(k1, n1, k2, n2)) is not None:
            wrong.append(bad)
    assert wrong == []


def test_fisher_reproduces_the_papers_piper_p_value() -> None:
    result = fisher_exact(PIPER_BASE, PIPER_TRIALS, PIPER_TOWN, PIPER_TRIALS)
    assert f"{result.p_value:.3g}" == PIPER_P
    assert result.table == ((79, 71), (118, 32))
    assert result.odds_ratio == (79 * 32) / (71 * 118)
    # The test is symmetric in the two groups.
    swapped = fisher_exact(PIPER_TOWN, PIPER_TRIALS, PIPER_BASE, PIPER_TRIALS)
    assert swapped.p_value == pytest.approx(result.p_value, rel=1e-12)


@pytest.mark.parametrize(
    ("counts", "odds_ratio", "p_value"),
    [((5, 5, 0, 5), math.inf, 2 / 252), ((0, 10, 0, 10), math.nan, 1.0), ((7, 7, 3, 3), math.nan, 1.0)],
    ids=["zero-denominator", "no-successes", "no-failures"],
)
def test_fisher_zero_cell_conventions(counts: tuple[int, int, int, int], odds_ratio: float, p_value: float) -> None:
    result = fisher_exact(*counts)
    assert _same_ratio(result.odds_ratio, odds_ratio)
    assert result.p_value == pytest.approx(p_value, rel=1e-12)


# --------------------------------------------------------------------------------------- McNemar


def test_mcnemar_matches_scipy_binomtest() -> None:
    rng = np.random.default_rng(3)
    grid = [(b, c) for b in range(41) for c in range(41) if b + c > 0]
    large = [(int(b), int(c)) for b, c in rng.integers(0, 5000, size=(100, 2))]
    wrong = []
    for b, c in grid + large:
        ours = mcnemar_exact(b, c).p_value
        theirs = float(sp.binomtest(min(b, c), b + c, 0.5).pvalue)
        if not _close(ours, theirs):
            wrong.append((b, c, ours, theirs))
    assert wrong == []


def test_mcnemar_hand_cases() -> None:
    assert mcnemar_exact(0, 0).p_value == 1.0  # no discordant pairs: no evidence
    assert mcnemar_exact(4, 5).p_value == 1.0  # adjacent counts: exactly 1, not 0.9999...
    assert mcnemar_exact(0, 5).p_value == pytest.approx(2 / 32, rel=1e-14)
    assert mcnemar_exact(3, 5).p_value == pytest.approx(2 * (1 + 8 + 28 + 56) / 256, rel=1e-14)
    assert mcnemar_exact(2, 9) == dataclasses.replace(mcnemar_exact(9, 2), b=2, c=9)


# ------------------------------------------------------------------------------------- bootstrap


def _libero_like_cells() -> list[Cell]:
    """28 suite x axis cells shaped like the paper's LIBERO-Plus evaluation (10,030 episodes per method)."""
    rng = np.random.default_rng(2026)
    suites, axes = ("spatial", "object", "goal", "long"), ("camera", "robot", "language", "light", "bg", "noise", "lay")
    cells = []
    for suite in suites:
        for axis in axes:
            n = int(rng.integers(300, 420))
            base = float(rng.uniform(0.3, 0.95))
            a = int(rng.binomial(n, base))
            b = int(rng.binomial(n, min(1.0, base + rng.normal(0.035, 0.03))))
            cells.append(Cell(key=f"{suite}/{axis}", n=n, successes_a=a, successes_b=b))
    return cells


def test_bootstrap_point_estimate_is_the_episode_weighted_difference() -> None:
    cells = _libero_like_cells()
    result = paired_cell_bootstrap(cells)
    episodes = sum(c.n for c in cells)
    assert result.difference == sum(c.successes_b - c.successes_a for c in cells) / episodes
    assert (result.cells, result.episodes, result.resamples, result.seed, result.confidence) == (
        28,
        episodes,
        10000,
        0,
        0.95,
    )
    assert result.low < result.difference < result.high


def test_bootstrap_is_deterministic_and_ignores_cell_order() -> None:
    cells = _libero_like_cells()
    first = paired_cell_bootstrap(cells, resamples=3000, seed=5)
    assert paired_cell_bootstrap(cells, resamples=3000, seed=5) == first
    assert paired_cell_bootstrap(cells[::-1], resamples=3000, seed=5) == first
    other = paired_cell_bootstrap(cells, resamples=3000, seed=6)
    assert other.difference == first.difference
    assert (other.low, other.high) != (first.low, first.high)


def test_bootstrap_agrees_with_scipy_percentile_bootstrap() -> None:
    # Different random streams: the ends agree to Monte Carlo error (a few hundredths of a point).
    cells = sorted(_libero_like_cells(), key=lambda c: c.key)
    gains = np.array([c.successes_b - c.successes_a for c in cells])
    episodes = np.array([c.n for c in cells])

    def weighted(index: np.ndarray, axis: int = -1) -> np.ndarray:
        chosen = index.astype(np.int64)
        return np.asarray(gains[chosen].sum(axis=axis) / episodes[chosen].sum(axis=axis))

    theirs = sp.bootstrap(
        (np.arange(len(cells)),), weighted, n_resamples=10000, method="percentile", rng=np.random.default_rng(1)
    ).confidence_interval
    ours = paired_cell_bootstrap(cells)
    assert ours.low == pytest.approx(theirs.low, abs=0.002)
    assert ours.high == pytest.approx(theirs.high, abs=0.002)


def test_bootstrap_equal_cell_differences_give_a_zero_width_interval() -> None:
    # Every cell gains exactly a tenth of its episodes: every resample's weighted difference is 0.1.
    cells = [Cell("a", 10, 3, 4), Cell("b", 20, 10, 12), Cell("c", 50, 40, 45)]
    result = paired_cell_bootstrap(cells, resamples=500)
    assert result.difference == result.low == result.high == 0.1


def test_bootstrap_two_cell_hand_case() -> None:
    # Resamples are {x,x}, {x,y}, {y,y} with probabilities 1/4, 1/2, 1/4: statistics 0, 0.5, 1.
    result = paired_cell_bootstrap([Cell("x", 10, 5, 5), Cell("y", 10, 0, 10)], resamples=2000)
    assert (result.difference, result.low, result.high) == (0.5, 0.0, 1.0)
    narrow = paired_cell_bootstrap([Cell("x", 10, 5, 5), Cell("y", 10, 0, 10)], resamples=2000, confidence=0.4)
    assert narrow.low == narrow.high == 0.5


# ------------------------------------------------------------------------------ malformed inputs

BAD_CALLS: list[tuple[str, Callable[[], object], str]] = [
    ("wilson-negative-k", lambda: wilson(-1, 10), "k"),
    ("wilson-k-over-n", lambda: wilson(11, 10), "k"),
    ("wilson-n-zero", lambda: wilson(0, 0), "n"),
    ("wilson-float-k", lambda: wilson(1.5, 10), "k"),  # type: ignore[arg-type]
    ("wilson-bool-n", lambda: wilson(1, True), "n"),
    ("wilson-confidence-one", lambda: wilson(1, 10, 1.0), "confidence"),
    ("wilson-confidence-zero", lambda: wilson(1, 10, 0.0), "confidence"),
    ("wilson-confidence-nan", lambda: wilson(1, 10, math.nan), "confidence"),
    ("fisher-negative", lambda: fisher_exact(-1, 10, 1, 10), "k1"),
    ("fisher-k2-over-n2", lambda: fisher_exact(1, 10, 11, 10), "k2"),
    ("fisher-n1-zero", lambda: fisher_exact(0, 0, 1, 10), "n1"),
    ("fisher-n2-zero", lambda: fisher_exact(1, 10, 0, 0), "n2"),
    ("mcnemar-negative-b", lambda: mcnemar_exact(-1, 3), "b"),
    ("mcnemar-string-c", lambda: mcnemar_exact(1, "3"), "c"),  # type: ignore[arg-type]
    ("bootstrap-no-cells", lambda: paired_cell_bootstrap([]), "cells"),
    ("bootstrap-duplicate-key", lambda: paired_cell_bootstrap([Cell("a", 5, 1, 2), Cell("a", 5, 1, 2)]), "cells"),
    ("bootstrap-zero-episodes", lambda: paired_cell_bootstrap([Cell("a", 0, 0, 0)]), "cells[0].n"),
    ("bootstrap-b-over-n", lambda: paired_cell_bootstrap([Cell("a", 5, 1, 2), Cell("b", 5, 1, 6)]), "cells[1]"),
    ("bootstrap-negative-a", lambda: paired_cell_bootstrap([Cell("a", 5, -1, 2)]), "cells[0].successes_a"),
    ("bootstrap-empty-key", lambda: paired_cell_bootstrap([Cell("", 5, 1, 2)]), "cells[0].key"),
    ("bootstrap-zero-resamples", lambda: paired_cell_bootstrap([Cell("a", 5, 1, 2)], resamples=0), "resamples"),
    ("bootstrap-negative-seed", lambda: paired_cell_bootstrap([Cell("a", 5, 1, 2)], seed=-1), "seed"),
    ("bootstrap-confidence", lambda: paired_cell_bootstrap([Cell("a", 5, 1, 2)], confidence=1.5), "confidence"),
]


@pytest.mark.parametrize(("call", "argument"), [(c, a) for _, c, a in BAD_CALLS], ids=[i for i, _, _ in BAD_CALLS])
def test_bad_arguments_raise_a_usage_error_naming_the_argument(call: Callable[[], object], argument: str) -> None:
    with pytest.raises(StatsInputError) as caught:
        call()
    assert isinstance(caught.value, UsageError)
    assert caught.value.argument.startswith(argument)
    assert str(caught.value).startswith(argument) and "\n" not in str(caught.value)


def test_results_are_frozen_and_accept_numpy_integers() -> None:
    result = paired_cell_bootstrap([Cell("a", 5, 1, 2)], resamples=10)
    assert isinstance(result, BootstrapResult)
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.low = 0.0  # type: ignore[misc]
    assert wilson(np.int64(3), np.int64(10)) == wilson(3, 10)  # type: ignore[arg-type]


def test_stats_modules_do_not_import_scipy() -> None:
    code = "import sys, verifier.stats, verifier.stats_cli; print('scipy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


# ------------------------------------------------------------------------------------------- CLI


@pytest.mark.parametrize(
    ("argv", "line"),
    [
        (["fisher", "79/150", "118/150"], "fisher 79/150 vs 118/150: odds ratio 0.3017, two-sided p = 3.16e-06"),
        (["wilson", "79", "150"], "wilson 79/150: p = 0.5267, 95% interval [0.4471, 0.6049]"),
        # At k = 0 the upper end is z^2 / (n + z^2) = 2.7055 / 22.7055 for z = 1.6449.
        (["wilson", "0", "20", "--confidence", "0.9"], "wilson 0/20: p = 0.0000, 90% interval [0.0000, 0.1192]"),
        (["mcnemar", "3", "5"], "mcnemar b=3 c=5: exact two-sided p = 0.727"),
        (["mcnemar", "0", "0"], "mcnemar b=0 c=0: exact two-sided p = 1"),
    ],
    ids=["fisher-piper", "wilson", "wilson-confidence", "mcnemar", "mcnemar-no-discordant"],
)
def test_cli_prints_one_readable_line(argv: list[str], line: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == EXIT_OK
    out, err = capsys.readouterr()
    assert (out, err) == (line + "\n", "")


def test_cli_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fisher", "79/150", "118/150", "--json"]) == EXIT_OK
    record = json.loads(capsys.readouterr().out)
    assert record["statistic"] == "fisher" and record["table"] == [[79, 71], [118, 32]]
    assert f"{record['p_value']:.3g}" == PIPER_P
    assert main(["fisher", "5/5", "0/5", "--json"]) == EXIT_OK
    assert json.loads(capsys.readouterr().out)["odds_ratio"] == "inf"
    assert main(["wilson", "3", "10", "--json"]) == EXIT_OK
    record = json.loads(capsys.readouterr().out)
    assert (record["low"], record["high"]) == (wilson(3, 10).low, wilson(3, 10).high)
    assert main(["mcnemar", "2", "9", "--json"]) == EXIT_OK
    assert json.loads(capsys.readouterr().out) == {
        "statistic": "mcnemar",
        "b": 2,
        "c": 9,
        "p_value": mcnemar_exact(2, 9).p_value,
        "method": "exact",
    }


@pytest.mark.parametrize(
    ("argv", "argument"),
    [
        (["fisher", "79/abc", "118/150"], "K1/N1"),
        (["fisher", "79/150", "200/150"], "K2/N2"),
        (["fisher", "79/0", "1/2"], "K1/N1"),
        (["wilson", "11", "10"], "K"),
        (["wilson", "-1", "10"], "K"),
        (["wilson", "1", "0"], "N"),
        (["wilson", "1", "10", "--confidence", "95"], "--confidence"),
        (["wilson", "1", "10", "--confidence", "x"], "--confidence"),
        (["mcnemar", "-3", "5"], "B"),
        (["mcnemar", "3", "2.5"], "C"),
    ],
    ids=["not-a-number", "k-over-n", "no-trials", "wilson-k-over-n", "wilson-negative", "wilson-no-trials",
         "confidence-percent", "confidence-text", "mcnemar-negative", "mcnemar-fraction"],
)  # fmt: skip
def test_cli_bad_counts_exit_3_with_one_line(
    argv: list[str], argument: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == EXIT_USAGE
    out, err = capsys.readouterr()
    assert out == ""
    assert err.count("\n") == 1 and err.startswith(f"town stats: usage error: {argument}: ")


@pytest.mark.parametrize(
    "argv", [[], ["median", "1"], ["fisher", "79/150"], ["wilson", "1"]], ids=["none", "unknown", "missing", "short"]
)
def test_cli_misuse_exits_3(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as caught:
        main(argv)
    assert caught.value.code == EXIT_USAGE
    assert "town stats" in capsys.readouterr().err
