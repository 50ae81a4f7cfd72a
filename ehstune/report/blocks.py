"""The content of a report as blocks (headings, paragraphs, tables, figures).

Both output formats (:mod:`ehstune.report.render`) are rendered from the same blocks, so the
Markdown twin says exactly what the HTML says. Text in blocks is HTML-escaped already; the only
markup used is ``<b>`` and ``<code>``.
"""

from __future__ import annotations

import html
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from ..sim.metrics import METRIC_NAMES, METRICS
from ..tune.pareto import HV_REFERENCE
from .build import Report
from .data import ReportData, gain_columns
from .escape import user_html
from .fmt import fmt, pct
from .statistics import Comparison
from .style import label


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


def _overview(rep: Report) -> list[Block]:
    d = rep.data
    st = d.study
    sim = st.simulation
    out = [
        _p(
            f"Study <b>{html.escape(d.name)}</b>"
            + (f": {user_html(d.description)}" if d.description else "")
            + f". Objectives (minimised): {', '.join(d.objectives)}, aggregated as "
            f"<code>{d.aggregate}</code> over {len(d.scenarios)} scenarios "
            f"(digest {str(d.meta.get('scenario_digest', '?'))[:12]}). Simulation "
            f"{sim.duration:g} s at Ts = {sim.sample_time:g} s; reference "
            f"{html.escape(st.reference.label())}; "
            f"stability constraint <code>{st.stability.constraint}</code>; decision rule "
            f"<code>{d.decision}</code>."
        )
    ]
    if d.notes:
        out.append(Block("note", items=tuple(html.escape(n) for n in d.notes)))
    out += [_h("Verdict"), Block("ul", items=tuple(html.escape(v) for v in rep.verdict))]
    return out


def _fronts(rep: Report, figs: dict[str, Path]) -> list[Block]:
    d, s = rep.data, rep.stats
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
                fmt(float(s.hypervolume[c])),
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
    if s.normalisation is not None:
        ideal = ", ".join(
            f"{m} {fmt(v)}" for m, v in zip(d.objectives, s.normalisation.ideal, strict=True)
        )
        nadir = ", ".join(
            f"{m} {fmt(v)}" for m, v in zip(d.objectives, s.normalisation.nadir, strict=True)
        )
        union = "both fronts" if len(s.controllers) == 2 else "all fronts"
        out.append(
            _p(
                "Hypervolume by pymoo's <code>HV</code> on objectives normalised over the union of "
                f"{union} (ideal: {ideal}; nadir: {nadir}), reference point {HV_REFERENCE} in "
                "each normalised objective."
            )
        )
    return out + _dominance(s)


def _dominance(s: Comparison) -> list[Block]:
    """The dominance matrix (two controllers: also the sentence of the earlier report)."""
    names = list(s.controllers)
    if len(names) < 2:
        return []
    out = []
    if len(names) == 2:
        a, b = (label(c) for c in names)
        out.append(
            _p(
                f"Share of {b}'s front dominated by {a}'s: {pct(s.share(*names))}; "
                f"share of {a}'s front dominated by {b}'s: {pct(s.share(names[1], names[0]))}."
            )
        )
    out.append(
        _p(
            "Dominance matrix: the share of the column controller's front dominated by the "
            "row controller's front (— on the diagonal and where a front is empty)."
        )
    )
    rows = [(label(i), *(pct(s.share(i, j)) for j in names)) for i in names]
    out.append(_table(("dominating ↓ / dominated →", *(label(j) for j in names)), rows))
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


def _gain_cells(row: pd.Series) -> str:
    return ", ".join(f"{n} = {float(row[n]):.4g}" for n in gain_columns(row))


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
                _gain_cells(rec),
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
                _gain_cells(t),
            )
            for _, t in shown.iterrows()
        ]
        out.append(_table(("trial", *d.objectives, "gains"), rows))
    return out
