"""Report blocks of the transfer gap: ideal loop against the study's deployment effects."""

from __future__ import annotations

import html

from ..sim.metrics import METRICS
from .blocks import Block, _h, _p, _table
from .data import ReportData
from .fmt import fmt
from .style import label
from .transfer import LOSS_METRIC, LoopMetrics, TransferGap, TransferPoint

#: Metrics shown besides the study's objectives.
EXTRA_METRICS: tuple[str, ...] = (LOSS_METRIC, "hf_power", "saturation")


def _cells(m: LoopMetrics, metrics: list[str]) -> tuple[str, ...]:
    unit = {k: (METRICS[k][0] if METRICS[k][0] != "1" else "") for k in metrics}
    return (*(fmt(m.metrics[k], unit[k]) for k in metrics), str(m.diverged))


def _point_rows(
    what: str, p: TransferPoint | None, metrics: list[str], why: str
) -> list[tuple[str, ...]]:
    if p is None:
        return [(what, "—", html.escape(why), *("" for _ in metrics))]
    name = f"{what}, trial {p.trial}"
    return [
        (name, "ideal loop", *_cells(p.ideal, metrics)),
        (name, "hardware model", *_cells(p.hardware, metrics)),
    ]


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
    metrics = list(dict.fromkeys([*d.objectives, *EXTRA_METRICS]))
    head = ("gains", "simulated on", *metrics, "diverged")
    for c, r in gap.rows.items():
        rows = _point_rows(
            "recommended (tuned on the hardware model)", r.tuned_hardware, metrics, ""
        )
        rows += _point_rows(
            "ideal twin's recommended (tuned ideal)", r.tuned_ideal, metrics, r.note
        )
        out += [_p(f"{label(c)}:"), _table(head, rows)]
    return out


def _intro(gap: TransferGap) -> str:
    twin = (
        "the ideal twin's recommended point (the same study tuned with every effect off, same "
        "seed, objectives, budget and decision rule)"
        if gap.twin is not None
        else "no ideal-tuned point (" + html.escape("; ".join(gap.notes)) + ")"
    )
    return (
        "Each controller's recommended point, tuned on the hardware model (the study's "
        "deployment effects), and "
        f"{twin}, both re-simulated on the ideal loop (ideal valve, exact sensors, no delay, "
        f"no load torque) and on the hardware model, over the same {gap.n_scenarios} "
        "scenarios (same leakage, friction and Δf; aggregated as "
        f"<code>{html.escape(gap.aggregate)}</code>). The transfer loss is X = aggregate RMS "
        "error of the ideal-tuned gains on the hardware model / the same on the ideal loop; "
        "the ratio to the hardware-tuned gains on the hardware model is what tuning on the "
        "hardware model buys back."
    )
