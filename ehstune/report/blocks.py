"""The content of a report as blocks (headings, paragraphs, tables, figures).

Both output formats (:mod:`ehstune.report.render`) are rendered from the same blocks, so the
Markdown twin says exactly what the HTML says. Text in blocks is HTML-escaped already; the only
markup used is ``<b>`` and ``<code>``.
"""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from ..controllers import REGISTRY
from ..sim.metrics import METRIC_NAMES, METRICS
from ..tune.pareto import HV_REFERENCE
from .data import ReportData
from .verdict import fmt, fmt_p, label, pct


@dataclass(frozen=True)
class Block:
    """One piece of the report: kind h2 | p | ul | table | img | note."""

    kind: str
    text: str = ""
    items: tuple[str, ...] = ()
    header: tuple[str, ...] = ()
    rows: tuple[tuple[str, ...], ...] = ()
    key: str = ""  # figure key for "img"


#: Largest number of front points listed per controller (all of them are in fronts.csv).
MAX_FRONT_ROWS = 20


def _h(t: str) -> Block:
    return Block("h2", t)


def _p(t: str) -> Block:
    return Block("p", t)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> Block:
    return Block("table", header=tuple(header), rows=tuple(tuple(r) for r in rows))


def _metric(row: object, m: str) -> str:
    v = float(row[m])  # type: ignore[index]
    return fmt(v, METRICS[m][0] if METRICS[m][0] != "1" else "")


def _overview(d: ReportData) -> list[Block]:
    st = d.study
    sim = st.simulation
    out = [
        _p(
            f"Study <b>{html.escape(d.name)}</b>"
            + (f": {html.escape(d.description)}" if d.description else "")
            + f". Objectives (minimised): {', '.join(d.objectives)}, aggregated as "
            f"<code>{d.aggregate}</code> over {len(d.scenarios)} scenarios "
            f"(digest {str(d.meta.get('scenario_digest', '?'))[:12]}). Simulation "
            f"{sim.duration:g} s at Ts = {sim.sample_time:g} s; reference "
            f"{st.reference.amplitude_deg:g}°·sin({st.reference.frequency:g} t); "
            f"stability constraint <code>{st.stability.constraint}</code>; decision rule "
            f"<code>{d.decision}</code>."
        )
    ]
    if d.notes:
        out.append(Block("note", items=tuple(html.escape(n) for n in d.notes)))
    out += [_h("Verdict"), Block("ul", items=tuple(html.escape(v) for v in d.verdict))]
    return out


def _fronts(d: ReportData, figs: dict[str, Path]) -> list[Block]:
    out = [
        _h("Pareto fronts"),
        _p(
            "Feasible Pareto fronts in every 2-D projection of the objectives. Filled dots are "
            "feasible trials, large dots the feasible front, hollow faint circles infeasible "
            "trials; diverged trials have infinite metrics and are only counted in the legend. "
            "Diamonds mark the recommended points, stars the paper's gains."
        ),
        Block("img", key="fronts", text="trials and fronts"),
    ]
    if "parallel" in figs:
        out.append(Block("img", key="parallel", text="fronts in parallel coordinates"))
    rows = []
    for c, r in d.controllers.items():
        k = r.counts
        rows.append(
            (
                label(c),
                f"{k['complete']} / {k['target']}",
                str(k["running"]),
                str(k["failed"]),
                str(k["feasible"]),
                str(k["diverged"]),
                str(len(r.front)),
                fmt(r.hypervolume),
            )
        )
    out += [
        _h("Quality indicators"),
        _table(
            (
                "controller",
                "complete / target",
                "running",
                "failed",
                "feasible",
                "diverged",
                "front size",
                "hypervolume",
            ),
            rows,
        ),
    ]
    if d.normalisation is not None:
        ideal = ", ".join(
            f"{m} {fmt(v)}" for m, v in zip(d.objectives, d.normalisation.ideal, strict=True)
        )
        nadir = ", ".join(
            f"{m} {fmt(v)}" for m, v in zip(d.objectives, d.normalisation.nadir, strict=True)
        )
        out.append(
            _p(
                "Hypervolume by pymoo's <code>HV</code> on objectives normalised over the union of "
                f"both fronts (ideal: {ideal}; nadir: {nadir}), reference point {HV_REFERENCE} in "
                "each normalised objective."
            )
        )
    pair = list(d.controllers)[:2]
    if len(pair) == 2 and tuple(pair) in d.dominance:
        a, b = pair
        na, nb = label(a), label(b)
        out.append(
            _p(
                f"Share of {nb}'s front dominated by {na}'s: {pct(d.dominance[(a, b)])}; "
                f"share of {na}'s front dominated by {nb}'s: {pct(d.dominance[(b, a)])}."
            )
        )
    return out


def _value(v: object) -> str:
    if isinstance(v, float):
        return html.escape(fmt(v))
    return html.escape(str(v))


def _flat(v: object) -> str:
    """A JSON value in one table cell: nested objects as ``key = value`` pairs."""
    if isinstance(v, dict):
        return "; ".join(f"{html.escape(str(k))} = {_flat(x)}" for k, x in v.items())
    if isinstance(v, list):
        return "[" + ", ".join(_flat(x) for x in v) + "]"
    return "—" if v is None else _value(v)


def _gain_cells(row: object, c: str) -> str:
    names = REGISTRY.get(c).all_gain_names if c in REGISTRY else ()
    return ", ".join(f"{n} = {float(row[n]):.4g}" for n in names if n in row)  # type: ignore[index, operator]


def _recommended(d: ReportData) -> list[Block]:
    out = [_h("Recommended points")]
    rows = []
    for c, r in d.controllers.items():
        if r.recommended is None:
            continue
        rec = r.recommended
        rows.append(
            (
                label(c),
                str(int(rec["trial"])),
                html.escape(r.rule),
                _gain_cells(rec, c),
                *(_metric(rec, m) for m in METRIC_NAMES),
                ", ".join(
                    f"{k.removeprefix('margin_')} {fmt(float(rec[k]))}"
                    for k in rec.index
                    if k.startswith("margin_") and pd.notna(rec[k])
                ),
            )
        )
    if rows:
        head = ("controller", "trial", "rule", "gains", *METRIC_NAMES, "stability margins")
        out.append(_table(head, rows))
    out += _front_tables(d)
    for c, r in d.controllers.items():
        if r.counts["feasible"] > 0:
            continue
        out.append(
            _p(
                f"<b>{label(c)} has no feasible trial</b> ({r.counts['complete']} "
                "completed)."
                + (
                    " Constraints violated, by number of trials: "
                    + ", ".join(f"{html.escape(n)} {k}" for n, k in r.binding)
                    + "."
                    if r.binding
                    else ""
                )
            )
        )
        if len(r.least_infeasible):
            li = r.least_infeasible
            mcols = [m for m in li.columns if m.startswith("margin_") and li[m].notna().any()]
            out.append(
                _p(
                    f"Least-infeasible {label(c)} trials (not diverged first, then by the "
                    "largest constraint violation):"
                )
            )
            out.append(
                _table(
                    ("trial", "reason", *d.objectives, *mcols),
                    [
                        (
                            str(int(t["trial"])),
                            html.escape(str(t["reason"])),
                            *(_metric(t, m) for m in d.objectives),
                            *(fmt(float(t[m])) for m in mcols),
                        )
                        for _, t in r.least_infeasible.iterrows()
                    ],
                )
            )
    return out


def _front_tables(d: ReportData) -> list[Block]:
    """Every feasible front point (up to ``MAX_FRONT_ROWS`` per controller)."""
    out = []
    for c, r in d.controllers.items():
        if len(r.front) < 2:
            continue
        rec = -1 if r.recommended is None else int(r.recommended["trial"])
        shown = r.front.iloc[:MAX_FRONT_ROWS]
        more = f" (first {MAX_FRONT_ROWS} of {len(r.front)}; all in fronts.csv)"
        out.append(
            _p(
                f"{label(c)} front, sorted by {d.objectives[0]}"
                + (more if len(r.front) > MAX_FRONT_ROWS else "")
                + "; ◆ marks the recommended point:"
            )
        )
        rows = [
            (
                ("◆ " if int(t["trial"]) == rec else "") + str(int(t["trial"])),
                *(_metric(t, m) for m in d.objectives),
                _gain_cells(t, c),
            )
            for _, t in shown.iterrows()
        ]
        out.append(_table(("trial", *d.objectives, "gains"), rows))
    return out


def _paired(d: ReportData) -> list[Block]:
    out = [_h("Paired comparison of the recommended points")]
    pair = d.pair()
    if not d.paired or pair is None:
        return [*out, _p("Not available: it needs a recommended point of both controllers.")]
    n = len(d.scenarios)
    na, nb = label(pair[0]), label(pair[1])
    out.append(
        _p(
            f"Both recommended points re-simulated on the same {n} scenarios; difference "
            f"{na} − {nb} per scenario; two-sided Wilcoxon signed-rank test (scipy, zero "
            "differences dropped)."
        )
    )
    rows = [
        (
            t.metric,
            str(t.n),
            str(t.wins),
            str(t.losses),
            str(t.ties),
            fmt(t.median_diff, METRICS[t.metric][0] if METRICS[t.metric][0] != "1" else ""),
            fmt(t.median_ratio),
            fmt_p(t.p_value),
        )
        for t in d.paired
    ]
    out.append(
        _table(
            (
                "metric",
                "n",
                f"{na} lower",
                f"{na} higher",
                "equal",
                f"median {na} − {nb}",
                "median ratio",
                "Wilcoxon",
            ),
            rows,
        )
    )
    return out


def _time_domain(d: ReportData) -> list[Block]:
    out = [_h("Time-domain responses (paper Figs. 3–5)")]
    if d.resim is None:
        return [*out, _p("Not available: no recommended point to simulate.")]
    for case in d.resim.cases:
        out.append(Block("img", key=case.key, text=html.escape(case.label)))
    rs = d.resim
    rows = [
        (label(c), m, fmt(rs.stored[c].get(m, math.nan)), fmt(rs.recomputed[c][m]))
        for c in rs.metrics
        for m in d.objectives
    ]
    out.append(
        _p(
            "Consistency: stored aggregate metrics of the recommended trials and the "
            "same aggregates re-simulated for this report."
        )
    )
    out.append(_table(("controller", "metric", "stored", "re-simulated"), rows))
    return out
