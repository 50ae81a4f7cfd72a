"""Re-simulations of a report's recommended points (per-scenario metrics and traces).

The simulations a report runs go through :func:`simulate_batch` (and the traces through
``run_batch`` directly): each recommended gain set over the study's scenario set (common
random numbers, for the paired comparison and a consistency check against the stored
aggregates), then traces on the paper's case and on each controller's worst scenario: every
sample is recorded and reduced to what the figure draws (full rate, or a min/max envelope per
bin, :mod:`ehstune.report.envelope`), never decimated. The transfer gap
(:mod:`ehstune.report.transfer`) runs the same on the study's ideal loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from ..analysis.flowbudget import counted
from ..controllers import Gains
from ..sim.governor import OFF, Governor
from ..sim.metrics import METRIC_NAMES, aggregate
from ..sim.phases import PhaseMetrics
from ..sim.scenarios import PAPER_CASE, ScenarioSet, Uncertainty, sample_scenarios
from ..sim.simulation import BatchResult, run_batch, trace_frame
from ..sim.trace import study_trace
from ..study import Study
from ..tune.recommended import trial_governor
from ..tune.results import Results
from .envelope import Envelope, response_view
from .style import label


@dataclass(frozen=True)
class TraceCase:
    """One scenario simulated for the time-domain figures, for every recommended controller."""

    key: str  # file stem, e.g. "paper_case", "worst_<controller>"
    label: str  # human title
    scenario: dict[str, Any]  # ScenarioSet.record
    traces: dict[str, Envelope]  # controller → what its figure draws (full rate or min/max)
    metrics: dict[str, dict[str, float]]  # controller → metric → value on this scenario
    phases: dict[str, PhaseMetrics] = field(default_factory=dict)  # controller → its phases
    #: controller → metric → value with the same gains and the governor off (governed only)
    ungoverned: dict[str, dict[str, float]] = field(default_factory=dict)


@dataclass(frozen=True)
class Resimulation:
    """Recommended points re-simulated over the study's scenario set (common random numbers)."""

    metrics: dict[str, np.ndarray]  # controller → (S, 5) in METRIC_NAMES order
    diverged: dict[str, np.ndarray]  # controller → (S,)
    stored: dict[str, dict[str, float]]  # controller → metric → aggregate stored by tuning
    recomputed: dict[str, dict[str, float]]  # controller → metric → aggregate re-simulated
    worst: dict[str, int]  # controller → scenario index of its worst ``worst_metric``
    worst_metric: str
    cases: list[TraceCase]
    #: controller → metrics by δ_f and load phase over the set (ehstune.sim.phases)
    phases: dict[str, PhaseMetrics] = field(default_factory=dict)
    #: controller → (S, M) metrics of the same gains with the governor off (governed only)
    ungoverned: dict[str, np.ndarray] = field(default_factory=dict)


def _labels(names: list[str]) -> str:
    return ", ".join(label(c) for c in names)


def paper_case_index(scenarios: ScenarioSet) -> int | None:
    """Index of the paper's case (SPEC §1) in ``scenarios``: source "paper" or equal fields."""
    for i, s in enumerate(scenarios.source):
        if s == "paper":
            return i
    target = np.array(
        [
            PAPER_CASE.leakage_scale,
            PAPER_CASE.friction,
            PAPER_CASE.delta_f_before,
            PAPER_CASE.delta_f_after,
            math.inf if PAPER_CASE.switch_time is None else PAPER_CASE.switch_time,
        ]
    )
    for i in range(len(scenarios)):
        got = np.array(
            [
                scenarios.leakage_scale[i],
                scenarios.friction[i],
                scenarios.delta_f_before[i],
                scenarios.delta_f_after[i],
                scenarios.switch_time[i],
            ]
        )
        if np.allclose(got, target) and not np.any(scenarios.relative[i]):
            return i
    return None


def simulate_batch(
    study: Study,
    g: Gains,
    scen: ScenarioSet,
    phases: bool = False,
    governor: Governor | None = None,
) -> BatchResult:
    """One gain set over ``scen`` with the study's plant, sensors and grid (``phases``: with
    the metrics by phase) behind ``governor`` (a stored trial's, :func:`trial_governor`;
    default the study's ``[governor]``)."""
    gov = study.governor if governor is None else governor
    return run_batch(
        study.plant, [g], scen, study.simulation, study.reference,
        sensors=study.sensors, hf_cutoff_hz=study.objectives.hf_cutoff_hz, phases=phases,
        governor=gov,
    )  # fmt: skip


def simulate_set(
    study: Study, g: Gains, scen: ScenarioSet, governor: Governor | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """One gain set over ``scen`` with the study's plant, sensors and grid (behind
    ``governor``, default the study's): per-scenario metrics (S, M) in METRIC_NAMES order and
    diverged (S,)."""
    b = simulate_batch(study, g, scen, governor=governor)
    return b.metrics[0], b.diverged[0]


def resimulate(
    res: Results, recs: dict[str, Gains], rows: dict[str, pd.Series], worst_metric: str
) -> Resimulation:
    """Re-simulate each recommended gain set over the scenario set, then trace the cases.

    ``rows`` are the stored trial rows of the recommended points (for the consistency check,
    and their governor: :func:`ehstune.tune.recommended.trial_governor`).
    """
    st, scen = res.study, res.scenarios
    j = METRIC_NAMES.index(worst_metric)
    metrics, diverged, worst, stored, recomputed, phases = {}, {}, {}, {}, {}, {}
    govs = {c: trial_governor(st, rows[c]) for c in recs}
    keep = counted(st, scen)  # the scenarios the stored values aggregate over
    off = {c: simulate_set(st, g, scen, OFF)[0] for c, g in recs.items() if govs[c].on}
    for c, g in recs.items():
        b = simulate_batch(st, g, scen, phases=True, governor=govs[c])
        metrics[c], diverged[c] = b.metrics[0], b.diverged[0]
        if b.phases:
            phases[c] = b.phases[0]
        worst[c] = int(np.argmax(np.where(np.isnan(metrics[c][:, j]), np.inf, metrics[c][:, j])))
        stored[c] = {m: float(rows[c][m]) for m in METRIC_NAMES if m in rows[c]}
        agg = aggregate(
            (metrics[c] if keep is None else metrics[c][keep]).T, st.objectives.aggregate
        )
        recomputed[c] = {m: float(agg[k]) for k, m in enumerate(METRIC_NAMES)}
    # Scenarios to trace: the paper's case, then each controller's worst one (deduplicated).
    wanted: list[tuple[str, str, ScenarioSet, int]] = []
    ip = paper_case_index(scen)
    worst_of = {i: [c for c, w in worst.items() if w == i] for i in worst.values()}
    if ip is not None:
        also = f"; also the worst of {_labels(worst_of[ip])}" if ip in worst_of else ""
        wanted.append(("paper_case", f"paper's case (scenario {ip}{also})", scen, ip))
    else:
        extra = sample_scenarios(Uncertainty(scenarios=0, paper_case=True), 0)
        late = (
            PAPER_CASE.switch_time is not None and PAPER_CASE.switch_time >= st.simulation.duration
        )
        beyond = (
            f"; its switch lies beyond the {st.simulation.duration:g} s horizon" if late else ""
        )
        wanted.append(("paper_case", f"paper's case (not in the study's set{beyond})", extra, 0))
    for i, names in worst_of.items():
        if i != ip:
            key = "worst_" + "_".join(names)
            wanted.append((key, f"worst scenario of {_labels(names)} (scenario {i})", scen, i))
    cases = []  # every sample is recorded, then reduced to a min/max envelope if long
    for key, title, sset, i in wanted:
        sub = sset.subset([i])
        traces, mets, ph, ung = {}, {}, {}, {}
        for c, g in recs.items():
            b = run_batch(
                st.plant, [g], sub, st.simulation, st.reference, [(0, 0)], 1,
                sensors=st.sensors, hf_cutoff_hz=st.objectives.hf_cutoff_hz, phases=True,
                governor=govs[c],
            )  # fmt: skip
            frame = trace_frame(b.traces[0])
            if govs[c].on:  # θr: the recorder's (the batch kernel does not trace it)
                frame = _with_theta_r(frame, study_trace(st, g, sub, 0, govs[c]).frame)
            traces[c] = response_view(frame)
            mets[c] = {m: float(b.metrics[0, 0, k]) for k, m in enumerate(METRIC_NAMES)}
            if b.phases:
                ph[c] = b.phases[0]
            if govs[c].on:  # a scenario of the set: its row of ``off``; else simulated here
                u = off[c][i] if sset is scen else simulate_set(st, g, sub, OFF)[0][0]
                ung[c] = {m: float(u[k]) for k, m in enumerate(METRIC_NAMES)}
        cases.append(TraceCase(key, title, sub.record(0), traces, mets, ph, ung))
    return Resimulation(
        metrics, diverged, stored, recomputed, worst, worst_metric, cases, phases, off
    )


def _with_theta_r(frame: pd.DataFrame, rec: pd.DataFrame) -> pd.DataFrame:
    """``frame`` (a kernel trace) with the recorder's ``theta_r`` column of the same run (both
    have every sample from t = 0; a diverged run keeps the samples both have)."""
    n = min(len(frame), len(rec))
    out = frame.iloc[:n].copy()
    out["theta_r"] = rec["theta_r"].to_numpy()[:n]
    return out
