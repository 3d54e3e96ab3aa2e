"""`town report`: the audit as Markdown and HTML, with the paper's tables and honest statistics.

The report is a list of blocks (headings, paragraphs, tables, figures) rendered twice, to
`report.md` and `report.html`, beside PNG plots (`verifier.report_plots`). Its numbers come from
the audit database's views (`route_audit`, `sr_by_cell`, `paired_outcomes`); its intervals and
tests from `verifier.stats` (Wilson intervals per cell, exact McNemar and the paired-cell
bootstrap on matched episodes, the two-sided Fisher test on pooled counts).

When the episodes come from several policies (a panel evaluated with `town eval --policies`),
the views would mix them, so every count is taken within one policy (`CELLS_BY_POLICY`,
`PAIRS_BY_POLICY`): a panel table of success by policy, method and axis, each method paired
against Base within each policy with a forest plot, then per policy the Table 1 and 2 layouts,
its plots (`sr_by_axis-<policy>.png`, ...) and its paired comparisons.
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
from verifier.report_plots import plot_forest, plot_rates, plot_states

# The paper's axis and suite order (Tables 1 and 2); other values follow, sorted.
AXES = ("camera", "robot", "language", "light", "background", "noise", "layout")
SUITES = ("spatial", "object", "goal", "long")
# The comparison every panel row is paired against.
BASELINE = "base"

# `sr_by_cell` and `paired_outcomes` of one policy: with a panel of policies in one audit, success
# and pairs are counted within each policy (both views carry `policy_id`), never across two.
CELLS_BY_POLICY = "SELECT * FROM sr_by_cell WHERE policy_id = ?"
PAIRS_BY_POLICY = (
    "SELECT * FROM paired_outcomes WHERE policy_id = ? AND success_a IS NOT NULL AND success_b IS NOT NULL"
)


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


def _fetch(con: duckdb.DuckDBPyConnection, sql: str, params: Sequence[object] = ()) -> list[dict[str, Any]]:
    cursor = con.execute(sql, list(params))
    names = [d[0] for d in cursor.description]
    return [dict(zip(names, row, strict=True)) for row in cursor.fetchall()]


def _order(values: Sequence[str | None], preferred: Sequence[str]) -> list[str | None]:
    present = list(dict.fromkeys(values))
    head = [v for v in preferred if v in present]
    return head + sorted((v for v in present if v not in head), key=lambda v: (v is None, v or ""))


def _arm(row: dict[str, Any], suffix: str = "") -> str:
    return f"{row['method' + suffix]}/{row['profile' + suffix]}"


def _label(policy: str | None) -> str:
    """A policy id as a file-name part."""
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in str(policy))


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


def _counted(con: duckdb.DuckDBPyConnection) -> str:
    """The episodes the statistics count (`arm_episodes`), or, in a database made before that view, every one."""
    found = con.execute("SELECT count(*) FROM duckdb_views() WHERE view_name = 'arm_episodes'").fetchone()
    return "arm_episodes" if found and found[0] else "(SELECT * FROM episodes JOIN runs USING (file_sha256))"


def repeat_blocks(con: duckdb.DuckDBPyConnection) -> list[Block]:
    """How many episodes the statistics leave out as repeats of an arm on one initial state (`arm_episodes`)."""
    row = _fetch(con, f"SELECT (SELECT count(*) FROM episodes) AS n, (SELECT count(*) FROM {_counted(con)}) AS k")[0]
    n, left_out = int(row["n"]), int(row["n"]) - int(row["k"])
    if not left_out:
        return [_para("No episode repeats an arm on one initial state: every episode is counted.")] if n else []
    return [_para(f"{left_out} of {n} episode(s) left out of every success rate and paired comparison below as "
                  "repeats of an arm on one initial state (a second run of one plan or of an arm: a deterministic "
                  "rerun repeats its outcome, and counting it again would inflate n); each arm counts one episode "
                  "per initial state, the first by (run_id, episode_id) (view arm_episodes).")]  # fmt: skip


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
    routes: dict[tuple[str, str], int] = defaultdict(int)
    for r in rows:
        routes[(_arm(r), r["state"])] += int(r["routes"])
    plot_states(sorted({_arm(r) for r in rows}), routes, out / "route_states.png")
    blocks.append(_figure("route_states.png", "Routes per state, by method and profile."))
    return blocks


def _cells(con: duckdb.DuckDBPyConnection, policy: str | None) -> list[dict[str, Any]]:
    """Success per arm and cell: the `sr_by_cell` view, or its rows for one policy."""
    if policy is None:
        return _fetch(con, "SELECT * FROM sr_by_cell")
    return _fetch(con, CELLS_BY_POLICY, [policy])


def _counts(cells: list[dict[str, Any]], column: str) -> dict[tuple[str, str | None], list[int]]:
    counts: dict[tuple[str, str | None], list[int]] = defaultdict(lambda: [0, 0])
    for c in cells:
        k_n = counts[(_arm(c), c[column])]
        k_n[0] += int(c["successes"])
        k_n[1] += int(c["judged"])
    return counts


def success_blocks(con: duckdb.DuckDBPyConnection, out: Path, policy: str | None = None, level: int = 2) -> list[Block]:
    """Success by perturbation axis (Table 1 layout) and by suite (Table 2 layout), with Wilson intervals.

    With `policy`, only that policy's episodes (headings at `level`, plots named after the policy).
    """
    cells = _cells(con, policy)
    if not cells:
        return [_heading("Success", level), _para("No executed episodes: the traces hold routes only.")]
    blocks: list[Block] = []
    tag = f"-{_label(policy)}" if policy is not None else ""
    for title, column, preferred, figure in (
        ("Success by perturbation axis (paper Table 1 layout)", "axis", AXES, f"sr_by_axis{tag}.png"),
        ("Success by suite (paper Table 2 layout)", "suite", SUITES, f"sr_by_suite{tag}.png"),
    ):
        counts = _counts(cells, column)
        arms = sorted({arm for arm, _ in counts})
        groups = _order([g for _, g in counts], preferred)
        rows = []
        for arm in arms:
            total_k = sum(counts[(arm, g)][0] for g in groups)
            total_n = sum(counts[(arm, g)][1] for g in groups)
            rows.append((arm, *(_pct(*counts[(arm, g)]) if counts.get((arm, g)) else "-" for g in groups),
                         _pct(total_k, total_n)))  # fmt: skip
        blocks += [_heading(title, level), _table(("method", *(str(g) for g in groups), "weighted mean"), rows)]
        plot_rates(arms, groups, counts, out / figure, column, title=policy)
        who = f" of {policy}" if policy is not None else ""
        blocks.append(_figure(figure, f"Success rate{who} by {column} with Wilson 95% intervals, per method."))
    detail = []
    for c in cells:
        n, k = int(c["judged"]), int(c["successes"])
        ci = stats.wilson(k, n) if n else None
        interval = f"[{100 * ci.low:.1f}, {100 * ci.high:.1f}]" if ci else "-"
        detail.append((_arm(c), c["suite"], c["axis"], c["cell"], n, k, _pct(k, n), interval))
    blocks += [_heading("Cells", min(3, level + 1)), _table(("method", "suite", "axis", "cell", "episodes",
                                                             "successes", "SR %", "Wilson 95%"), detail)]  # fmt: skip
    return blocks


def unpaired_blocks(con: duckdb.DuckDBPyConnection) -> list[Block]:
    """Episodes without an initial-state hash (logged trials): methods compared per suite (scene).

    Physical trials cannot be paired on an initial state, so each pair of methods is compared per
    scene and over all scenes with Wilson intervals and the two-sided Fisher exact test, as the
    paper's PiPER table does.
    """
    rows = _fetch(con, f"""
        SELECT e.method, e.profile, coalesce(e.suite, '-') AS suite, count(*) AS n,
               count(*) FILTER (WHERE e.success) AS k
        FROM {_counted(con)} e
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


def unmatched_blocks(con: duckdb.DuckDBPyConnection) -> list[Block]:
    """Per pair of arms, the episodes without a partner on the same initial state (`verifier.unmatched`)."""
    from verifier import unmatched

    rows = unmatched.unmatched_rows(con, _counted(con))
    return [_heading(unmatched.HEADING), _para(unmatched.NOTE), _table(unmatched.HEADER, rows)] if rows else []


def _pairs(con: duckdb.DuckDBPyConnection, policy: str | None) -> list[dict[str, Any]]:
    """Judged pairs of two arms on one initial state: the `paired_outcomes` view, or one policy's pairs."""
    if policy is None:
        return _fetch(con, "SELECT * FROM paired_outcomes WHERE success_a IS NOT NULL AND success_b IS NOT NULL")
    return _fetch(con, PAIRS_BY_POLICY, [policy])


@dataclass(frozen=True)
class Paired:
    """Two arms on matched initial states: counts, discordant pairs and the tests."""

    n: int
    ka: int
    kb: int
    only_a: int
    only_b: int
    cells: int
    boot: stats.BootstrapResult
    mcnemar: stats.McNemarResult
    fisher: stats.FisherResult


def paired(matched: Sequence[dict[str, Any]], flip: bool = False) -> Paired:
    """The statistics of matched pairs (`flip`: B is the view's A side); the bootstrap resamples suite x axis cells."""
    sa, sb = ("success_b", "success_a") if flip else ("success_a", "success_b")
    n = len(matched)
    ka = sum(bool(p[sa]) for p in matched)
    kb = sum(bool(p[sb]) for p in matched)
    only_a = sum(bool(p[sa]) and not p[sb] for p in matched)
    only_b = sum(bool(p[sb]) and not p[sa] for p in matched)
    cells: dict[str, list[int]] = defaultdict(lambda: [0, 0, 0])
    for p in matched:
        cell = cells[f"{p['suite']}|{p['axis']}"]
        cell[0] += 1
        cell[1] += bool(p[sa])
        cell[2] += bool(p[sb])
    boot = stats.paired_cell_bootstrap([stats.Cell(key, *v) for key, v in sorted(cells.items())])
    return Paired(n, ka, kb, only_a, only_b, len(cells), boot, stats.mcnemar_exact(only_a, only_b),
                  stats.fisher_exact(kb, n, ka, n))  # fmt: skip


PAIRED_NOTE = ("Episodes of two methods on the same initial state (same suite, task, axis and cell). Difference: "
               "B - A in success-rate points; interval: paired-cell bootstrap over matched suite x axis cells, "
               "weighted by episodes (10,000 resamples, seed 0, percentile); discordant: A-only/B-only "
               "successes; McNemar: exact two-sided; Fisher: two-sided on the pooled counts (ignores pairing).")


def paired_blocks(con: duckdb.DuckDBPyConnection, out: Path, policy: str | None = None, level: int = 2) -> list[Block]:
    """Paired comparisons on matched initial states: McNemar, paired-cell bootstrap, Fisher on pooled counts.

    With `policy`, only pairs of that policy's episodes.
    """
    pairs = _pairs(con, policy)
    if not pairs:
        return []
    by_pair: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for p in pairs:
        by_pair[(_arm(p, "_a"), _arm(p, "_b"))].append(p)
    rows, forest = [], []
    for (a, b), matched in sorted(by_pair.items()):
        r = paired(matched)
        rows.append((a, b, r.n, _pct(r.ka, r.n), _pct(r.kb, r.n), f"{100 * r.boot.difference:+.2f}",
                     f"[{100 * r.boot.low:+.2f}, {100 * r.boot.high:+.2f}]", r.cells, f"{r.only_a}/{r.only_b}",
                     f"{r.mcnemar.p_value:.3g}", f"{r.fisher.p_value:.3g}"))  # fmt: skip
        forest.append((f"{b} - {a}", r.boot.difference, r.boot.low, r.boot.high))
    figure = f"paired_differences-{_label(policy)}.png" if policy is not None else "paired_differences.png"
    blocks = [
        _heading("Paired comparisons", level),
        _para(PAIRED_NOTE),
        _table(("A", "B", "pairs", "SR A %", "SR B %", "difference", "95% interval", "cells", "discordant",
                "McNemar p", "Fisher p"), rows),
    ]  # fmt: skip
    plot_forest(forest, out / figure)
    return blocks + [_figure(figure, "Paired differences with bootstrap 95% intervals.")]


def episode_policies(con: duckdb.DuckDBPyConnection) -> list[str]:
    """The policy ids of the traces holding executed episodes, sorted."""
    rows = _fetch(con, "SELECT DISTINCT u.policy_id AS p FROM episodes e JOIN runs u USING (file_sha256) "
                       "WHERE u.policy_id IS NOT NULL ORDER BY 1")  # fmt: skip
    return [str(r["p"]) for r in rows]


def _wilson_cell(k: int, n: int) -> str:
    if not n:
        return "-"
    ci = stats.wilson(k, n)
    return f"{_pct(k, n)} [{100 * ci.low:.1f}, {100 * ci.high:.1f}]"


def panel_blocks(con: duckdb.DuckDBPyConnection, out: Path, policies: Sequence[str]) -> list[Block]:
    """Several policies in one audit: each policy's success by axis per method, and each method paired against
    Base within each policy (which architectures the gate helps and which it hurts); then a section per policy."""
    info = _fetch(con, "SELECT policy_id, string_agg(DISTINCT policy_sha256, ', ') AS sha256, count(*) AS files, "
                       "sum(episodes) AS episodes FROM runs WHERE policy_id IS NOT NULL AND episodes > 0 "
                       "GROUP BY policy_id ORDER BY policy_id")  # fmt: skip
    blocks = [
        _heading("Panel of policies"),
        _para(f"{len(policies)} policies ran the same paired plan; every count below is within one policy, and "
              "every pair is two methods of one policy on one initial state."),  # fmt: skip
        _table(("policy", "parameter sha256", "trace files", "episodes"),
               [(r["policy_id"], r["sha256"], r["files"], r["episodes"] or 0) for r in info]),
    ]  # fmt: skip
    per_policy = {p: _counts(_cells(con, p), "axis") for p in policies}
    groups = _order([g for counts in per_policy.values() for _, g in counts], AXES)
    rows = []
    for policy, counts in per_policy.items():
        for arm in sorted({a for a, _ in counts}):
            total = [sum(counts[(arm, g)][i] for g in groups if (arm, g) in counts) for i in (0, 1)]
            rows.append((policy, arm, *(_pct(*counts[(arm, g)]) if (arm, g) in counts else "-" for g in groups),
                         _wilson_cell(*total)))  # fmt: skip
    blocks += [_heading("Success by policy, method and axis", 3),
               _para("SR % (successes/episodes) per cell; the last column with its Wilson 95% interval."),
               _table(("policy", "method", *(str(g) for g in groups), "weighted mean [Wilson 95%]"), rows)]
    diffs, forest = [], []
    for policy in policies:
        by_arm: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for p in _pairs(con, policy):
            if p["method_a"] == BASELINE and p["method_b"] != BASELINE:
                by_arm[f"{_arm(p, '_a')}|{_arm(p, '_b')}"].append({**p, "_flip": False})
            elif p["method_b"] == BASELINE and p["method_a"] != BASELINE:
                by_arm[f"{_arm(p, '_b')}|{_arm(p, '_a')}"].append({**p, "_flip": True})
        for key, matched in sorted(by_arm.items()):
            base, arm = key.split("|")
            r = paired(matched, flip=matched[0]["_flip"])
            diffs.append((policy, base, arm, r.n, _pct(r.ka, r.n), _pct(r.kb, r.n), f"{100 * r.boot.difference:+.2f}",
                          f"[{100 * r.boot.low:+.2f}, {100 * r.boot.high:+.2f}]", f"{r.only_a}/{r.only_b}",
                          f"{r.mcnemar.p_value:.3g}"))  # fmt: skip
            forest.append((f"{policy}: {arm}", r.boot.difference, r.boot.low, r.boot.high))
    if diffs:
        blocks += [_heading("Each method against Base, within each policy", 3), _para(PAIRED_NOTE),
                   _table(("policy", "A", "B", "pairs", "SR A %", "SR B %", "difference", "95% interval",
                           "discordant", "McNemar p"), diffs)]  # fmt: skip
        plot_forest(forest, out / "panel_differences.png")
        blocks.append(_figure("panel_differences.png", "Each method minus Base, per policy, with paired-cell "
                                                       "bootstrap 95% intervals."))  # fmt: skip
    for policy in policies:
        blocks += [_heading(f"Policy {policy}"), *success_blocks(con, out, policy, level=3),
                   *paired_blocks(con, out, policy, level=3)]  # fmt: skip
    return blocks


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
    from verifier.db_guard import open_audit

    with tempfile.TemporaryDirectory() as scratch:
        if len(sources) == 1 and Path(sources[0]).is_file() and is_database(sources[0]):
            db = Path(sources[0])
        else:
            db = Path(scratch) / "audit.duckdb"
            build(list(sources), db, progress=False, allow_invalid=allow_invalid)
        # Checked, without file access, town's views shadowing any stored in the file (`verifier.db_guard`).
        con = open_audit(str(db))
        try:
            totals = _fetch(con, "SELECT count(*) AS files, sum(routes) AS routes, sum(episodes) AS episodes "
                                 "FROM runs")[0]  # fmt: skip
            blocks = [
                _heading("town audit report", 1),
                _para(f"{totals['files']} trace file(s), {totals['routes'] or 0} routes, "
                      f"{totals['episodes'] or 0} episodes. Sources: {', '.join(sources)}."),  # fmt: skip
                *verification_blocks(con),
                *repeat_blocks(con),
                *route_audit_blocks(con, out),
            ]
            policies = episode_policies(con)
            if len(policies) > 1:
                blocks += panel_blocks(con, out, policies)
            else:
                blocks += [*success_blocks(con, out), *paired_blocks(con, out)]
            blocks += unmatched_blocks(con)
            blocks += unpaired_blocks(con)
        finally:
            con.close()
    return blocks
