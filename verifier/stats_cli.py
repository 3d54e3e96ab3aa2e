"""`town stats wilson|fisher|mcnemar ...`: the paper's exact statistics from counts typed on the command line.

    town stats wilson 79 150 [--confidence 0.95]
    town stats fisher 79/150 118/150
    town stats mcnemar 3 5

Each prints one readable line, or with `--json` one JSON object. Past 10^6 trials the tests' p-values
come from `verifier.stats_large` and the line says how, e.g. "(normal approximation, n > 10^6 and
sd > 10^3)"; the JSON has the method in `method`. Counts are parsed here rather than
by argparse so that a bad count (`79/abc`, `200/150`, `-3`) is a `StatsInputError`: one stderr line
naming the argument, exit code 3. Non-finite floats (an infinite or undefined odds ratio) appear in
JSON as the strings "inf" and "nan", which keeps the output strict JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from collections.abc import Sequence

from schema.cli_support import EXIT_OK, Parser, run_guarded
from verifier.stats import StatsInputError, fisher_exact, mcnemar_exact, wilson
from verifier.stats_large import EXACT, METHOD_NOTES, NORMAL

PROG = "town stats"
_WHOLE = re.compile(r"\d+")
_PROPORTION = re.compile(r"(\d+)/(\d+)")
# Counts typed with more digits are refused (Python's int() stops at 4300 digits by default).
MAX_DIGITS = 1000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the `wilson`, `fisher` and `mcnemar` sub-subcommands (dest `stats_command`) on `parser`."""
    sub = parser.add_subparsers(dest="stats_command", required=True, metavar="STATISTIC", parser_class=Parser)

    w = sub.add_parser("wilson", help="Wilson score interval for K successes in N trials")
    w.add_argument("k", metavar="K", help="successes")
    w.add_argument("n", metavar="N", help="trials")
    w.add_argument("--confidence", default="0.95", help="two-sided coverage in (0, 1) (default 0.95)")

    f = sub.add_parser("fisher", help="two-sided Fisher exact test of K1/N1 against K2/N2 successes")
    f.add_argument("first", metavar="K1/N1", help="successes/trials of the first group")
    f.add_argument("second", metavar="K2/N2", help="successes/trials of the second group")

    m = sub.add_parser("mcnemar", help="exact McNemar test on B and C discordant pairs")
    m.add_argument("b", metavar="B", help="pairs where only the first method succeeded")
    m.add_argument("c", metavar="C", help="pairs where only the second method succeeded")

    for each in (w, f, m):
        each.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def run(args: argparse.Namespace) -> int:
    """Compute the chosen statistic and print it; raises `StatsInputError` (a UsageError) on bad counts."""
    command: str = args.stats_command
    if command == "wilson":
        k, n = _within("K", _whole("K", args.k), "N", _whole("N", args.n))
        interval = wilson(k, n, _level(args.confidence))
        percent = f"{interval.confidence * 100:g}%"
        text = f"wilson {k}/{n}: p = {interval.p_hat:.4f}, {percent} interval [{interval.low:.4f}, {interval.high:.4f}]"
        record: dict[str, object] = {
            "statistic": "wilson",
            "k": k,
            "n": n,
            "p_hat": interval.p_hat,
            "low": interval.low,
            "high": interval.high,
            "confidence": interval.confidence,
        }
    elif command == "fisher":
        k1, n1 = _proportion("K1/N1", args.first)
        k2, n2 = _proportion("K2/N2", args.second)
        fisher = fisher_exact(k1, n1, k2, n2)
        text = (f"fisher {k1}/{n1} vs {k2}/{n2}: odds ratio {fisher.odds_ratio:.4g}, two-sided p = "
                f"{fisher.p_value:.3g}{_note(fisher.method)}")  # fmt: skip
        record = {
            "statistic": "fisher",
            "table": [list(row) for row in fisher.table],
            "odds_ratio": _finite_or_name(fisher.odds_ratio),
            "p_value": fisher.p_value,
            "method": fisher.method,
        }
    elif command == "mcnemar":
        b, c = _whole("B", args.b), _whole("C", args.c)
        mcnemar = mcnemar_exact(b, c)
        exact = "" if mcnemar.method == NORMAL else "exact "
        text = f"mcnemar b={b} c={c}: {exact}two-sided p = {mcnemar.p_value:.3g}{_note(mcnemar.method)}"
        record = {"statistic": "mcnemar", "b": b, "c": c, "p_value": mcnemar.p_value, "method": mcnemar.method}
    else:  # argparse only lets the registered names through
        raise StatsInputError("STATISTIC", f"expected wilson, fisher or mcnemar, found {command!r}")
    print(json.dumps(record, allow_nan=False) if args.json else text)
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """`town stats` as a standalone program: exit 0 on success, 3 on bad usage (one stderr line)."""
    parser = Parser(prog=PROG, description="Exact statistics of the TOWN-VLA paper, from counts.")
    add_arguments(parser)
    return run_guarded(run, parser.parse_args(argv), PROG)


def _whole(name: str, raw: str) -> int:
    """A count typed on the command line; the range checks are the statistic's own."""
    if _WHOLE.fullmatch(raw.strip()) is None:
        raise StatsInputError(name, f"expected a whole number >= 0, found {raw!r}")
    _digits(name, raw.strip())
    return int(raw)


def _proportion(name: str, raw: str) -> tuple[int, int]:
    """`K/N` as two counts; the range is checked here so the message quotes what was typed."""
    match = _PROPORTION.fullmatch(raw.strip())
    if match is None:
        raise StatsInputError(name, f"expected successes/trials such as 79/150, found {raw!r}")
    _digits(name, match.group(1))
    _digits(name, match.group(2))
    k, n = int(match.group(1)), int(match.group(2))
    if n == 0 or k > n:
        raise StatsInputError(name, f"expected successes <= trials and trials >= 1, found {raw!r}")
    return k, n


def _within(k_name: str, k: int, n_name: str, n: int) -> tuple[int, int]:
    """K and N checked together, so the message uses the command line's names."""
    if n == 0:
        raise StatsInputError(n_name, "expected at least 1 trial, found 0")
    if k > n:
        raise StatsInputError(k_name, f"expected {k_name} <= {n_name} = {n}, found {k}")
    return k, n


def _level(raw: str) -> float:
    try:
        level = float(raw)
    except ValueError:
        raise StatsInputError("--confidence", f"expected a number in (0, 1), found {raw!r}") from None
    if not 0.0 < level < 1.0:
        raise StatsInputError("--confidence", f"expected a number in (0, 1), found {raw!r}")
    return level


def _digits(name: str, digits: str) -> None:
    if len(digits) > MAX_DIGITS:
        raise StatsInputError(name, f"expected a count of at most {MAX_DIGITS} digits, found {len(digits)} digits")


def _note(method: str) -> str:
    """' (how)' after a p-value the full exact sum did not compute; '' when it did."""
    return "" if method == EXACT else f" ({METHOD_NOTES[method]})"


def _finite_or_name(value: float) -> float | str:
    return value if math.isfinite(value) else str(value)


if __name__ == "__main__":
    raise SystemExit(main())
