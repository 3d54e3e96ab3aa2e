"""`town report`: the audit as Markdown and HTML, with the paper's tables and honest statistics.

The report is a list of blocks (headings, paragraphs, tables, figures) rendered twice, to
`report.md` and `report.html`, beside PNG plots. Its numbers come from the audit database's
views (`route_audit`, `sr_by_cell`, `paired_outcomes`); its intervals and tests from
`verifier.stats` (Wilson intervals per cell, exact McNemar and the paired-cell bootstrap on
matched episodes, the two-sided Fisher test on pooled counts).
"""

from __future__ import annotations

import html
import tempfile
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import duckdb

from schema.outputs import StagedFolder
from verifier import stats

# The paper's axis and suite order (Tables 1 and 2); other values follow, sorted.
AXES = ("camera", "robot", "language", "light", "background", "noise", "layout")
SUITES = ("spatial", "object", "goal", "long")


@dataclass(frozen=True)
class Table:
    """A table block: header row and body rows of preformatted cells."""

    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]


@dataclass(frozen=True)
class Block:
    """One piece of the report: a heading (level 1-3), a paragraph, a table or a figure."""

    kind: str
    text: str = ""
    level: int = 2
    table: Table | None = None


def _heading(text: str, level: int = 2) -> Block:
    return Block("heading", text, level)


def _para(text: str) -> Block:
    return Block("para", text)


def _table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> Block:
    return Block("table", table=Table(tuple(header), tuple(tuple(str(c) for c in r) for r in rows)))


def _figure(name: str, caption: str) -> Block:
    return Block("figure", name, table=Table((caption,), ()))


def _fetch(con: duckdb.DuckDBPyConnection, sql: str) -> list[dict[str, Any]]:
    cursor = con.execute(sql)
    names = [d[0] for d in cursor.description]
    return [dict(zip(names, row, strict=True)) for row in cursor.fetchall()]


def _order(values: Sequence[str | None], preferred: Sequence[str]) -> list[str | None]:
    present = list(dict.fromkeys(values))
    head = [v for v in preferred if v in present]
    return head + sorted((v for v in present if v not in head), key=lambda v: (v is None, v or ""))


def _arm(row: dict[str, Any], suffix: str = "") -> str:
    return f"{row['method' + suffix]}/{row['profile' + suffix]}"


def _pct(k: int, n: int) -> str:
    return f"{100 * k / n:.1f} ({k}/{n})" if n else "-"


def verification_blocks(con: duckdb.DuckDBPyConnection) -> list[Block]:
    """Whether every trace passed `town verify` on load; the files that did not (loaded with
    --allow-invalid) with their first violation, since every table after this counts them."""
    blocks = [_heading("Verification")]
    try:
        rows = _fetch(con, "SELECT * FROM unverified_traces")
    except duckdb.CatalogException:
        return blocks + [_para("This database predates verification on load: its traces were not checked "
                               "by town verify when they were loaded.")]  # fmt: skip
    if not rows:
        return blocks + [_para("Every trace file passed town verify before it was loaded.")]
    routes = sum(int(r["routes"] or 0) for r in rows)
    blocks.append(_para(f"WARNING: {len(rows)} trace file(s) failed town verify and were loaded with "
                        f"--allow-invalid; every count below includes their {routes} routes (filter on "
                        "runs.verified in SQL to leave them out)."))  # fmt: skip
    blocks.append(_table(
        ("file", "violations", "warnings", "first property", "first route", "first reason"),
        [(r["path"], r["violations"], r["warnings"], r["first_property"] or "-", r["first_route_id"] or "-",
          r["first_reason"] or "-") for r in rows],
    ))  # fmt: skip
    return blocks


def route_audit_blocks(con: duckdb.DuckDBPyConnection, out: Path) -> list[Block]:
    """The route audit: states per method and profile, exact-Base restorations, signatures."""
    rows = _fetch(con, "SELECT * FROM route_audit")
    blocks = [_heading("Route audit")]
    if not rows:
        return blocks + [_para("No routes.")]
    blocks.append(_table(
        ("method", "profile", "state", "routes", "exact-Base restorations", "Base mismatches",
         "authorized, signature kept", "authorized, signature changed"),
        [(r["method"], r["profile"], r["state"], r["routes"], r["exact_base_restorations"], r["base_mismatches"],
          r["authorized_signature_kept"], r["authorized_signature_changed"]) for r in rows],
    ))  # fmt: skip
    _plot_states(rows, out / "route_states.png")
    blocks.append(_figure("route_states.png", "Routes per state, by method and profile."))
    return blocks


def success_blocks(con: duckdb.DuckDBPyConnection, out: Path) -> list[Block]:
    """Success by perturbation axis (Table 1 layout) and by suite (Table 2 layout), with Wilson intervals."""
    cells = _fetch(con, "SELECT * FROM sr_by_cell")
    if not cells:
        return [_heading("Success"), _para("No executed episodes: the traces hold routes only.")]
    blocks: list[Block] = []
    for title, column, preferred, figure in (
        ("Success by perturbation axis (paper Table 1 layout)", "axis", AXES, "sr_by_axis.png"),
        ("Success by suite (paper Table 2 layout)", "suite", SUITES, "sr_by_suite.png"),
    ):
        counts: dict[tuple[str, str | None], list[int]] = defaultdict(lambda: [0, 0])
        for c in cells:
            k_n = counts[(_arm(c), c[column])]
            k_n[0] += int(c["successes"])
            k_n[1] += int(c["judged"])
        arms = sorted({arm for arm, _ in counts})
        groups = _order([g for _, g in counts], preferred)
        rows = []
        for arm in arms:
            total_k = sum(counts[(arm, g)][0] for g in groups)
            total_n = sum(counts[(arm, g)][1] for g in groups)
            rows.append((arm, *(_pct(*counts[(arm, g)]) if counts.get((arm, g)) else "-" for g in groups),
                         _pct(total_k, total_n)))  # fmt: skip
        blocks += [_heading(title), _table(("method", *(str(g) for g in groups), "weighted mean"), rows)]
        _plot_rates(arms, groups, counts, out / figure, column)
        blocks.append(_figure(figure, f"Success rate by {column} with Wilson 95% intervals."))
    detail = []
    for c in cells:
        n, k = int(c["judged"]), int(c["successes"])
        ci = stats.wilson(k, n) if n else None
        interval = f"[{100 * ci.low:.1f}, {100 * ci.high:.1f}]" if ci else "-"
        detail.append((_arm(c), c["suite"], c["axis"], c["cell"], n, k, _pct(k, n), interval))
    blocks += [_heading("Cells", 3), _table(("method", "suite", "axis", "cell", "episodes", "successes", "SR %",
                                              "Wilson 95%"), detail)]  # fmt: skip
    return blocks


def unpaired_blocks(con: duckdb.DuckDBPyConnection) -> list[Block]:
    """Episodes without an initial-state hash (logged trials): methods compared per suite (scene).

    Physical trials cannot be paired on an initial state, so each pair of methods is compared per
    scene and over all scenes with Wilson intervals and the two-sided Fisher exact test, as the
    paper's PiPER table does.
    """
    rows = _fetch(con, """
        SELECT u.method, u.profile, coalesce(e.suite, '-') AS suite, count(*) AS n,
               count(*) FILTER (WHERE e.success) AS k
        FROM episodes e JOIN runs u USING (file_sha256)
        WHERE e.initial_state_sha256 IS NULL AND e.success IS NOT NULL
        GROUP BY ALL""")
    if not rows:
        return []
    counts: dict[tuple[str, str], list[int]] = defaultdict(lambda: [0, 0])
    for r in rows:
        for scene in (r["suite"], "all scenes"):
            counts[(_arm(r), scene)][0] += int(r["k"])
            counts[(_arm(r), scene)][1] += int(r["n"])
    arms = sorted({arm for arm, _ in counts})
    scenes = sorted({s for _, s in counts if s != "all scenes"}) + ["all scenes"]

    def cell(k: int, n: int) -> str:
        ci = stats.wilson(k, n)
        return f"{_pct(k, n)} [{100 * ci.low:.1f}, {100 * ci.high:.1f}]"

    table = []
    for scene in scenes:
        for i, a in enumerate(arms):
            for b in arms[i + 1:]:
                if (a, scene) in counts and (b, scene) in counts:
                    (ka, na), (kb, nb) = counts[(a, scene)], counts[(b, scene)]
                    p = stats.fisher_exact(kb, nb, ka, na).p_value
                    diff = 100 * (kb / nb - ka / na)
                    table.append((scene, a, cell(ka, na), b, cell(kb, nb), f"{diff:+.2f}", f"{p:.3g}"))
    if not table:
        return []
    return [
        _heading("Logged trials by scene (unpaired)"),
        _para("Episodes without an initial-state hash (imported real-robot trials) cannot be paired: each pair of "
              "methods is compared per scene (the episode's suite) with Wilson 95% intervals and the two-sided "
              "Fisher exact test."),
        _table(("scene", "A", "SR A % [Wilson 95%]", "B", "SR B % [Wilson 95%]", "B - A", "Fisher p"), table),
    ]  # fmt: skip


def paired_blocks(con: duckdb.DuckDBPyConnection, out: Path) -> list[Block]:
    """Paired comparisons on matched initial states: McNemar, paired-cell bootstrap, Fisher on pooled counts."""
    pairs = _fetch(con, "SELECT * FROM paired_outcomes WHERE success_a IS NOT NULL AND success_b IS NOT NULL")
    if not pairs:
        return []
    by_pair: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for p in pairs:
        by_pair[(_arm(p, "_a"), _arm(p, "_b"))].append(p)
    rows, forest = [], []
    for (a, b), matched in sorted(by_pair.items()):
        n = len(matched)
        ka = sum(bool(p["success_a"]) for p in matched)
        kb = sum(bool(p["success_b"]) for p in matched)
        only_a = sum(bool(p["success_a"]) and not p["success_b"] for p in matched)
        only_b = sum(bool(p["success_b"]) and not p["success_a"] for p in matched)
        cells: dict[str, list[int]] = defaultdict(lambda: [0, 0, 0])
        for p in matched:
            cell = cells[f"{p['suite']}|{p['axis']}"]
            cell[0] += 1
            cell[1] += bool(p["success_a"])
            cell[2] += bool(p["success_b"])
        boot = stats.paired_cell_bootstrap([stats.Cell(key, *v) for key, v in sorted(cells.items())])
        mcnemar = stats.mcnemar_exact(only_a, only_b)
        fisher = stats.fisher_exact(kb, n, ka, n)
        rows.append((a, b, n, _pct(ka, n), _pct(kb, n), f"{100 * boot.difference:+.2f}",
                     f"[{100 * boot.low:+.2f}, {100 * boot.high:+.2f}]", len(cells), f"{only_a}/{only_b}",
                     f"{mcnemar.p_value:.3g}", f"{fisher.p_value:.3g}"))  # fmt: skip
        forest.append((f"{b} - {a}", boot.difference, boot.low, boot.high))
    blocks = [
        _heading("Paired comparisons"),
        _para("Episodes of two methods on the same initial state (same suite, task, axis and cell). Difference: "
              "B - A in success-rate points; interval: paired-cell bootstrap over matched suite x axis cells, "
              "weighted by episodes (10,000 resamples, seed 0, percentile); discordant: A-only/B-only "
              "successes; McNemar: exact two-sided; Fisher: two-sided on the pooled counts (ignores pairing)."),
        _table(("A", "B", "pairs", "SR A %", "SR B %", "difference", "95% interval", "cells", "discordant",
                "McNemar p", "Fisher p"), rows),
    ]  # fmt: skip
    _plot_forest(forest, out / "paired_differences.png")
    return blocks + [_figure("paired_differences.png", "Paired differences with bootstrap 95% intervals.")]


# ---------------------------------------------------------------------------------------------
# Plots
# ---------------------------------------------------------------------------------------------


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot_states(rows: list[dict[str, Any]], path: Path) -> None:
    plt = _pyplot()
    arms = sorted({_arm(r) for r in rows})
    fig, ax = plt.subplots(figsize=(max(4.0, 1.4 * len(arms)), 3.2))
    bottom = [0] * len(arms)
    for state, color in (("authorized", "#2b8a3e"), ("rejected", "#868e96"), ("bypass", "#74c0fc")):
        heights = [sum(r["routes"] for r in rows if _arm(r) == arm and r["state"] == state) for arm in arms]
        ax.bar(arms, heights, bottom=bottom, label=state, color=color)
        bottom = [b + h for b, h in zip(bottom, heights, strict=True)]
    ax.set_ylabel("routes")
    ax.legend(frameon=False, fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.tick_params(axis="x", labelsize=8, rotation=20)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_rates(arms: list[str], groups: list[str | None], counts: dict[tuple[str, str | None], list[int]],
                path: Path, column: str) -> None:  # fmt: skip
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(max(5.0, 0.9 * len(groups) * max(1, len(arms)) / 2), 3.4))
    width = 0.8 / max(1, len(arms))
    for i, arm in enumerate(arms):
        xs, ys, lows, highs = [], [], [], []
        for j, g in enumerate(groups):
            k, n = counts.get((arm, g), [0, 0])
            if not n:
                continue
            ci = stats.wilson(k, n)
            xs.append(j + (i - (len(arms) - 1) / 2) * width)
            ys.append(100 * ci.p_hat)
            lows.append(100 * (ci.p_hat - ci.low))
            highs.append(100 * (ci.high - ci.p_hat))
        ax.bar(xs, ys, width=width, label=arm, yerr=[lows, highs], capsize=2)
    ax.set_xticks(range(len(groups)), [str(g) for g in groups], fontsize=8)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_xlabel(column)
    ax.legend(frameon=False, fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_forest(rows: list[tuple[str, float, float, float]], path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 0.6 + 0.45 * len(rows)))
    for y, (_, d, lo, hi) in enumerate(rows):
        ax.errorbar([100 * d], [y], xerr=[[100 * (d - lo)], [100 * (hi - d)]], fmt="o", color="#1c7ed6", capsize=3)
    ax.axvline(0, color="#868e96", linewidth=0.8)
    ax.set_yticks(range(len(rows)), [r[0] for r in rows], fontsize=8)
    ax.set_xlabel("difference in success rate (points)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------------------------


def to_markdown(blocks: Sequence[Block]) -> str:
    """The report as Markdown."""
    out: list[str] = []
    for b in blocks:
        if b.kind == "heading":
            out.append(f"{'#' * b.level} {b.text}")
        elif b.kind == "para":
            out.append(b.text)
        elif b.kind == "figure" and b.table is not None:
            out.append(f"![{b.table.header[0]}]({b.text})")
        elif b.table is not None:
            t = b.table
            out += ["| " + " | ".join(t.header) + " |", "|" + "---|" * len(t.header)]
            out += ["| " + " | ".join(row) + " |" for row in t.rows]
        out.append("")
    return "\n".join(out)


def to_html(blocks: Sequence[Block], title: str) -> str:
    """The report as one self-contained HTML page (the PNGs beside it)."""
    body: list[str] = []
    for b in blocks:
        if b.kind == "heading":
            body.append(f"<h{b.level}>{html.escape(b.text)}</h{b.level}>")
        elif b.kind == "para":
            body.append(f"<p>{html.escape(b.text)}</p>")
        elif b.kind == "figure" and b.table is not None:
            caption = html.escape(b.table.header[0])
            body.append(f'<figure><img src="{html.escape(b.text)}" alt="{caption}"><figcaption>{caption}'
                        "</figcaption></figure>")  # fmt: skip
        elif b.table is not None:
            head = "".join(f"<th>{html.escape(c)}</th>" for c in b.table.header)
            rows = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in b.table.rows)
            body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
    style = ("body{font-family:system-ui,sans-serif;max-width:72rem;margin:2rem auto;padding:0 1rem}"
             "table{border-collapse:collapse;margin:1rem 0;font-size:.9rem}td,th{border:1px solid #ccc;"
             "padding:.25rem .5rem;text-align:right}th{background:#f1f3f5}img{max-width:100%}")  # fmt: skip
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{style}</style></head><body>{''.join(body)}</body></html>\n")  # fmt: skip


def write_report(sources: Sequence[str], out: Path, *, force: bool = False,
                 allow_invalid: bool = False) -> list[Path]:  # fmt: skip
    """Write report.md, report.html and the PNG plots for traces (files, folders) or one .duckdb file.

    Traces are loaded as `town db build` loads them: one the verifier rejects stops the report
    (`RejectedTraceError`) unless `allow_invalid`; the report then names every unverified file first.

    The folder is built beside `out` and renamed into place when complete
    (`schema.outputs.StagedFolder`): an existing non-empty `out` is replaced only with `force`;
    `out` must not be, nor hold, a source; a failed report leaves no folder.
    """
    with StagedFolder(out, force=force, inputs=sources) as staged:
        blocks = _report_blocks(sources, staged.path, allow_invalid)
        (staged.path / "report.md").write_text(to_markdown(blocks), encoding="utf-8")
        (staged.path / "report.html").write_text(to_html(blocks, "town audit report"), encoding="utf-8")
        names = sorted(p.name for p in staged.path.iterdir())
    return [out / name for name in names]


def _report_blocks(sources: Sequence[str], out: Path, allow_invalid: bool) -> list[Block]:
    """The report's blocks; the plots are written into `out`."""
    from verifier.db import build, is_database

    with tempfile.TemporaryDirectory() as scratch:
        if len(sources) == 1 and Path(sources[0]).is_file() and is_database(sources[0]):
            db = Path(sources[0])
        else:
            db = Path(scratch) / "audit.duckdb"
            build(list(sources), db, progress=False, allow_invalid=allow_invalid)
        con = duckdb.connect(str(db), read_only=True)
        try:
            totals = _fetch(con, "SELECT count(*) AS files, sum(routes) AS routes, sum(episodes) AS episodes "
                                 "FROM runs")[0]  # fmt: skip
            blocks = [
                _heading("town audit report", 1),
                _para(f"{totals['files']} trace file(s), {totals['routes'] or 0} routes, "
                      f"{totals['episodes'] or 0} episodes. Sources: {', '.join(sources)}."),  # fmt: skip
                *verification_blocks(con),
                *route_audit_blocks(con, out),
                *success_blocks(con, out),
                *paired_blocks(con, out),
                *unpaired_blocks(con),
            ]
        finally:
            con.close()
    return blocks
