"""Report blocks of the recommended points by phase (δ_f switch, load step)."""

from __future__ import annotations

import html

from ..sim.phases import PHASE_TEXT
from .blocks import Block, _h, _p, _table
from .data import ReportData
from .fmt import fmt
from .phases import TRACKING_TOL_DEG, PhaseReport, fmt_metric, phase_report
from .style import label


def _intro(pr: PhaseReport, n: int) -> str:
    load = "load_on" in pr.names
    return (
        "The metric window of every scenario split at its δ_f switch"
        + (" and, separately, at its load step" if load else "")
        + ": a sample at t_k belongs to the phase of the interval it starts (t_k ≥ t_switch: "
        "after the switch"
        + ("; t_k ≥ t_L with T_L ≠ 0: with the load" if load else "")
        + "). Each recommended point re-simulated over the study's "
        f"{n} scenarios; per phase, <code>{html.escape(pr.aggregate)}</code> over the scenarios "
        "that enter it (max_error_deg: the worst of them), and how many of them keep the max "
        f"|error| within the paper's {TRACKING_TOL_DEG}°. A phase that no scenario enters "
        "(a switch at or after the end of the run) shows —."
    )


def phase_blocks(d: ReportData) -> list[Block]:
    """The per-phase table of the recommended points and the claim check on the paper's case."""
    out = [_h("Tracking by phase (δ_f switch, load step)")]
    pr = phase_report(d)
    if pr is None:
        return [*out, _p("Not available: no recommended point was re-simulated.")]
    out.append(_p(_intro(pr, len(d.scenarios))))
    rows = [
        (
            label(r.controller),
            html.escape(f"{r.phase} ({PHASE_TEXT[r.phase]})"),
            str(r.scenarios),
            *(fmt_metric(m, r.values[m]) for m in pr.metrics),
            f"{r.within} / {r.scenarios}" if r.scenarios else "—",
        )
        for r in pr.rows
    ]
    head = ("controller", "phase", "scenarios", *pr.metrics, f"max error ≤ {TRACKING_TOL_DEG}°")
    out.append(_table(head, rows))
    if not pr.paper_label:
        return out
    out.append(
        _p(
            f"The paper's claim (tracking within about {TRACKING_TOL_DEG}°) by phase on the "
            f"{html.escape(pr.paper_label)}:"
        )
    )
    ctrl = list(pr.paper[0].max_error_deg) if pr.paper else []
    rows = [
        (
            html.escape(f"{k.phase} ({PHASE_TEXT[k.phase]})"),
            f"{k.t_start:g}–{k.t_end:g} s",
            "—" if k.delta_f is None else f"{k.delta_f:+.2f}",
            *(fmt(k.max_error_deg[c], "deg") + (" ✓" if c in k.within else " ✗") for c in ctrl),
        )
        for k in pr.paper
    ]
    rows += [
        (html.escape(f"{p} ({PHASE_TEXT[p]})"), "no samples", "—", *("—" for _ in ctrl))
        for p in pr.paper_empty
    ]
    heads = ("phase", "window", "δ_f", *(f"{label(c)} max error" for c in ctrl))
    out.append(_table(heads, rows))
    return out
