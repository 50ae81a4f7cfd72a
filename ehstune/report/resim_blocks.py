"""Report blocks of the re-simulated recommended points: paired tests and time responses."""

from __future__ import annotations

import html
import math

from ..sim.metrics import METRICS
from ..tune.pareto import PairedTest
from .blocks import Block, _h, _p, _table
from .build import Report
from .data import ReportData
from .fmt import fmt, fmt_p
from .statistics import MIN_PAIRED_SCENARIOS, Pair
from .style import label


def _unit(metric: str) -> str:
    return METRICS[metric][0]


def _paired_table(pair: Pair, tests: tuple[PairedTest, ...]) -> Block:
    lx, ly = (label(c) for c in pair)
    rows = [
        (
            t.metric,
            str(t.n),
            str(t.wins),
            str(t.losses),
            str(t.ties),
            fmt(t.median_diff, _unit(t.metric)),
            fmt(t.median_ratio),
            fmt_p(t.p_value) if t.n >= MIN_PAIRED_SCENARIOS else "not shown (n < 6)",
        )
        for t in tests
    ]
    head = ("metric", "n", f"{lx} lower", f"{lx} higher", "equal", f"median {lx} − {ly}")
    return _table((*head, "median ratio", "Wilcoxon"), rows)


def paired_blocks(rep: Report) -> list[Block]:
    d, s = rep.data, rep.stats
    out = [_h("Paired comparison of the recommended points")]
    if s.paired_note and s.pairs:
        return [*out, _p(f"Not shown: {html.escape(s.paired_note)}.")]
    if not s.paired:
        need = "both controllers" if len(d.controllers) <= 2 else "at least two controllers"
        return [*out, _p(f"Not available: it needs a recommended point of {need}.")]
    n = len(d.scenarios)
    test = "two-sided Wilcoxon signed-rank test (scipy, zero differences dropped)"
    if len(s.pairs) == 1:
        lx, ly = (label(c) for c in s.pairs[0])
        out.append(
            _p(
                f"Both recommended points re-simulated on the same {n} scenarios; difference "
                f"{lx} − {ly} per scenario; {test}."
            )
        )
    else:
        out.append(
            _p(
                f"Every recommended point re-simulated on the same {n} scenarios. Each controller "
                f"is compared with the best one, <b>{label(s.best or '')}</b> "
                f"({html.escape(s.best_rule)}): difference x − y per scenario, x being the one "
                f"listed first in this report; {test}."
            )
        )
    for pair in s.pairs:
        lx, ly = (label(c) for c in pair)
        if pair not in s.paired:
            out.append(_p(f"{lx} against {ly}: not available ({_unsimulated(d, pair)})."))
            continue
        if len(s.pairs) > 1:
            out.append(_p(f"{lx} against {ly}:"))
        out.append(_paired_table(pair, s.paired[pair]))
    return out


def _unsimulated(d: ReportData, pair: Pair) -> str:
    sim = d.resim.metrics if d.resim is not None else {}
    missing = [label(c) for c in pair if c not in sim]
    return f"{' and '.join(missing)} not re-simulated"


def time_domain_blocks(d: ReportData) -> list[Block]:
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
