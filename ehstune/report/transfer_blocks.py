"""Report blocks of the transfer gap: both fronts on both loops, at matched hf_power."""

from __future__ import annotations

import html
import math

from .blocks import Block, _h, _p, _table
from .data import ReportData
from .fmt import fmt, times
from .style import label
from .transfer import LOOP_TEXT, BestPoint, Matched, TransferGap, TransferRow

HEADER = (
    "simulated on",
    "hf_power budget",
    "hardware-tuned front: lowest RMS",
    "ideal-tuned front: lowest RMS",
    "ideal-tuned / hardware-tuned",
)


def _best(p: BestPoint | None) -> str:
    if p is None:
        return "no point within the budget"
    return (
        f"{fmt(p.rms_error_deg, 'deg')} (trial {p.trial}; hf_power {fmt(p.hf_power, 'V^2')}, "
        f"saturation {fmt(p.saturation)})"
    )


def _ratio(m: Matched) -> str:
    k = m.ratio
    if not (math.isfinite(k) and k > 0.0):
        return fmt(k)
    return f"{fmt(k)} ({times(max(k, 1.0 / k))} {'hardware' if k >= 1 else 'ideal'}-tuned better)"


def _rows(r: TransferRow) -> list[tuple[str, ...]]:
    out: list[tuple[str, ...]] = []
    for m in r.matched:
        budget = "none" if m.kind == "no budget" else f"≤ {fmt(m.budget, 'V^2')} ({m.kind})"
        out.append(
            (LOOP_TEXT[m.loop], budget, _best(m.hardware_tuned), _best(m.ideal_tuned), _ratio(m))
        )
    return out


def transfer_blocks(d: ReportData) -> list[Block]:
    """The "Transfer gap" section; only a sentence when there is no gap to show."""
    gap = d.transfer
    if gap is None:
        why = (
            "no recommended point to simulate"
            if d.study.has_effects
            else "the study has no deployment effects (SPEC §10), its loop is the ideal one"
        )
        return [_p(f"No transfer gap: {why}.")]
    out = [_h("Transfer gap")]
    out.append(_p(_intro(gap)))
    out.append(Block("ul", items=tuple(html.escape(gap.statement(c)) for c in gap.rows)))
    for c, r in gap.rows.items():
        rows = _rows(r)
        if rows:
            out += [_p(f"{label(c)}:"), _table(HEADER, rows)]
    return out


def _intro(gap: TransferGap) -> str:
    twin = (
        "the ideal twin's front (the same study tuned with every effect off, same seed, "
        "objectives and budget)"
        if gap.twin is not None
        else "no ideal-tuned front (" + html.escape("; ".join(gap.notes)) + ")"
    )
    return (
        "Each controller's feasible Pareto front tuned on the hardware model (the study's "
        f"deployment effects) and {twin}, every point re-simulated on the hardware model and "
        "on the ideal loop (ideal valve, exact sensors, no delay, no load torque), over the "
        f"same {gap.n_scenarios} scenarios (same leakage, friction and Δf; aggregated as "
        f"<code>{html.escape(gap.aggregate)}</code>). The fronts are compared at matched "
        "high-frequency power: on each loop, the lowest aggregate RMS error each front reaches "
        "among its points with hf_power at or below a common budget: the tightest budget both "
        "fronts meet, the geometric middle between it and the smaller of their largest "
        "hf_power, and no budget. A ratio above 1 means the hardware-tuned front tracks "
        "better at that budget."
    )
