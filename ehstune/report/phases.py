"""The recommended points by phase (δ_f switch, load step) and the 0.05° claim per phase.

Data only, from the report's re-simulation (:mod:`ehstune.report.resim`, which asks the
kernel for the phase accumulators of :mod:`ehstune.sim.phases`): a table of each recommended
point's metrics in each phase over the study's set, and the paper's tracking claim checked on
the paper's case phase by phase. The blocks are in :mod:`ehstune.report.phase_blocks`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..sim.metrics import METRICS
from ..sim.phases import PHASE_TEXT, PhaseMetrics
from .data import ReportData
from .fmt import fmt
from .style import label

#: Tracking tolerance the paper's figures suggest [deg] (SPEC §9).
TRACKING_TOL_DEG = 0.05


@dataclass(frozen=True)
class PhaseRow:
    """One recommended point in one phase, over the scenarios of the set that enter it.

    ``values``: metric → the study's aggregate over them (NaN when none enters it, +inf when
    one diverged); ``within``: how many of them keep max |error| ≤ the tolerance."""

    controller: str
    phase: str
    scenarios: int
    values: dict[str, float]
    within: int


@dataclass(frozen=True)
class PhaseCheck:
    """The tracking claim on the paper's case in one phase: controller → max |error| [deg]."""

    phase: str
    t_start: float  # s
    t_end: float  # s
    delta_f: float | None  # δ_f during the phase (None for a load phase)
    max_error_deg: dict[str, float]

    @property
    def within(self) -> list[str]:
        """The controllers whose max |error| stays within the tolerance in this phase."""
        return [c for c, v in self.max_error_deg.items() if v <= TRACKING_TOL_DEG]


@dataclass(frozen=True)
class PhaseReport:
    """The per-phase table of the recommended points and the per-phase claim check."""

    names: tuple[str, ...]  # phases listed (see ehstune.sim.phases)
    metrics: tuple[str, ...]  # metric columns of the table
    aggregate: str
    rows: tuple[PhaseRow, ...]
    paper: tuple[PhaseCheck, ...]  # phases of the paper's case that have samples
    paper_empty: tuple[str, ...]  # phases of the paper's case without samples
    paper_label: str  # where the paper's case comes from


def _metrics(d: ReportData) -> tuple[str, ...]:
    first = ["rms_error_deg", "max_error_deg"]
    return tuple(dict.fromkeys([*first, *d.objectives]))


def _row(c: str, pm: PhaseMetrics, phase: str, metrics: tuple[str, ...], agg: str) -> PhaseRow:
    a = pm.aggregate(agg)[phase]
    vals = {m: a[m] for m in metrics}
    if "max_error_deg" in vals:  # the worst case, whatever the study's aggregate
        vals["max_error_deg"] = pm.aggregate("max")[phase]["max_error_deg"]
    e = pm.metric(phase, "max_error_deg")[pm.samples[:, pm.names.index(phase)] > 0]
    return PhaseRow(c, phase, int(a["scenarios"]), vals, int(np.sum(e <= TRACKING_TOL_DEG)))


def phase_report(d: ReportData) -> PhaseReport | None:
    """The per-phase data of ``d``'s recommended points; None without a re-simulation."""
    rs = d.resim
    if rs is None or not rs.phases:
        return None
    names = next(iter(rs.phases.values())).names
    metrics = _metrics(d)
    rows = tuple(
        _row(c, pm, p, metrics, d.aggregate) for c, pm in rs.phases.items() for p in pm.names
    )
    case = next((k for k in rs.cases if k.key == "paper_case"), None)
    checks: list[PhaseCheck] = []
    empty: list[str] = []
    if case is not None and case.phases:
        first = next(iter(case.phases.values()))
        for j, p in enumerate(first.names):
            if first.samples[0, j] == 0:
                empty.append(p)
                continue
            key = "delta_f_" + p.removeprefix("df_")
            df = float(case.scenario[key]) if p.startswith("df_") else None
            t0, t1 = (float(x) for x in first.windows[0, j])
            maxima = {c: float(pm.metric(p, "max_error_deg")[0]) for c, pm in case.phases.items()}
            checks.append(PhaseCheck(p, t0, t1, df, maxima))
    return PhaseReport(
        names, metrics, d.aggregate, rows, tuple(checks), tuple(empty),
        case.label if case is not None else "",
    )  # fmt: skip


def _who(names: list[str], n: int) -> str:
    if not names:
        return f"no recommended point stays within {TRACKING_TOL_DEG}°"
    if len(names) == n:
        return f"every recommended point stays within {TRACKING_TOL_DEG}°"
    return f"only {', '.join(label(c) for c in names)} stays within {TRACKING_TOL_DEG}°"


def claim_sentence(pr: PhaseReport, whole: dict[str, float]) -> str | None:
    """The paper's tracking claim on its case: over the window (``whole``: controller → max
    |error| [deg]), then phase by phase; None when the paper's case was not simulated."""
    if not whole:
        return None
    n = len(whole)
    vals = ", ".join(f"{label(c)} {fmt(v, 'deg')}" for c, v in whole.items())
    within = [c for c, v in whole.items() if v <= TRACKING_TOL_DEG]
    s = f"On the paper's case the max |error| is {vals}: {_who(within, n)}"
    parts = []
    for k in pr.paper:
        df = "" if k.delta_f is None else f", δ_f {k.delta_f:+.2f}"
        vals = ", ".join(f"{label(c)} {fmt(v, 'deg')}" for c, v in k.max_error_deg.items())
        parts.append(
            f"{PHASE_TEXT[k.phase]} ({k.t_start:g}–{k.t_end:g} s{df}) {vals}: {_who(k.within, n)}"
        )
    if len(pr.paper) > 1:
        s += "; by phase: " + "; ".join(parts)
    if pr.paper_empty:
        s += "; not simulated: " + ", ".join(PHASE_TEXT[p] for p in pr.paper_empty)
        s += " (the boundary lies outside the metric window)"
    return s + "."


def fmt_metric(m: str, v: float) -> str:
    """A table cell of metric ``m`` ('—' for a phase without samples, '∞' diverged)."""
    return fmt(v, METRICS[m][0])
