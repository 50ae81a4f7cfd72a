"""The numbers behind a report's decision, measured on the results directory.

**The decision** is the validated one of :mod:`ehstune.decide` (every front point of every
controller re-simulated on a validation set the tuner never saw; the rule of
:mod:`ehstune.decide.choose`): read from ``decision.json`` when it is current, else computed
through :func:`ehstune.decide.run.decide` and written there (with ``validation.parquet``), as
``ehstune decide`` would. A report without re-simulation only reads it.

**The recommended point of each front** (the ``[report]`` rule, ``knee`` by default) stays as a
description of each front, not the decision. For each controller with a recommended point: that
point as a :class:`~ehstune.report.decision.Candidate`, its first objective on every scenario
of the study's set (from the report's re-simulation) and its rail-to-rail reversal rate, from
one full-rate run on the scenario of the set where it saturates most. A recommended point that
is not deployable gets a deployable alternative when its front has one: the front points below
the saturation limit, by increasing first objective, up to :data:`MAX_ALTERNATIVES` of them
(simulated in one call), the first that also passes the reversal limit. Then the rules of
:mod:`~ehstune.report.decision` choose, and :mod:`~ehstune.report.robustness` adds the worst
case, the target share and the certificate counts of the choice.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd

from ..controllers import Gains
from ..decide.choose import Decision as DeployDecision
from ..fileio import FileWriteError
from ..sim.governor import Governor
from ..sim.metrics import METRIC_NAMES
from ..sim.simulation import run_batch, trace_frame
from ..tune.pareto import PairedTest, paired_test
from ..tune.recommended import trial_governor
from .data import ReportData, _gains_of, gain_columns
from .decision import Candidate, Choice, Thresholds, decide, rail_rates
from .robustness import (
    CertificateCount,
    TargetShare,
    WorstCase,
    certificate_counts,
    read_worst,
    target_share,
    worst_case,
)
from .statistics import Comparison

#: Front points simulated when looking for a deployable alternative to a recommended point.
MAX_ALTERNATIVES = 4


@dataclass(frozen=True)
class Decision:
    """The decision section's content: the rules' choice and how far to trust it.

    ``worst`` and ``set_worst`` are keyed by controller (of the deployable candidates and the
    chosen one); ``set_worst`` is the first objective's worst over the study's set (inf:
    diverged, NaN: not simulated).
    """

    thresholds: Thresholds
    candidates: tuple[Candidate, ...]  # recommended points, in the report's order
    alternatives: dict[str, Candidate | None]  # controller → deployable alternative (or None)
    choice: Choice
    worst: dict[str, WorstCase]
    set_worst: dict[str, float]
    target: TargetShare | None
    certificates: dict[str, CertificateCount]
    gains: dict[str, Gains]  # controller → gains of its final candidate
    #: controller → the reference governor of its final candidate's trial (off: none runs)
    governors: dict[str, Governor] = field(default_factory=dict)
    #: the validated decision (:mod:`ehstune.decide`), None when not available (``note``)
    validated: DeployDecision | None = None
    #: where ``validated`` comes from ("decision.json" | "computed") or why there is none
    validated_note: str = ""


def validated_decision(
    d: ReportData, compute: bool, worst: bool
) -> tuple[DeployDecision | None, str]:
    """The validated decision of ``d``'s directory and where it comes from (module docstring);
    (None, why) when it is not available."""
    from ..decide.run import NoCandidates, current_decision, decide
    from ..tune.resultsfiles import UnreadableFile

    bad = ""
    try:
        # with the worst cases: only a decision made with the searches; without them, any
        # current one (the searches cost nothing once done), else one computed without
        dec = current_decision(d.path, searches=True if worst else None)
    except UnreadableFile as err:
        dec, bad = None, f"unreadable: {err}"
    if dec is not None:
        return dec, "decision.json"
    if not compute:
        return None, bad or "no current decision.json (run `ehstune decide`)"
    try:
        try:
            return decide(d.path, worst=worst, write=True), "computed"
        except FileWriteError:  # a results directory the report may not write into
            return decide(d.path, worst=worst, write=False), "computed (not written)"
    except NoCandidates as err:
        return None, str(err)


def _worst_of(v: np.ndarray) -> float:
    if v.size == 0:
        return math.nan
    return float(np.max(np.where(np.isnan(v), np.inf, v)))


def _candidate(
    d: ReportData, c: str, row: pd.Series, role: str, per_scen: np.ndarray | None
) -> Candidate:
    return Candidate(
        controller=c,
        trial=int(row["trial"]),
        role=role,
        gains={n: float(row[n]) for n in gain_columns(row)},
        objectives={m: float(row[m]) for m in d.objectives},
        saturation=float(row["saturation"]),
        per_scenario=np.zeros(0) if per_scen is None else per_scen,
    )


def _measured(
    d: ReportData, cand: Candidate, gains: Gains, metrics: np.ndarray, gov: Governor
) -> Candidate:
    """``cand`` (behind its trial's governor ``gov``) with its rail rates on the most
    saturated scenario; ``metrics`` (S, 5)."""
    st = d.study
    i = int(np.argmax(np.nan_to_num(metrics[:, METRIC_NAMES.index("saturation")], nan=1.0)))
    b = run_batch(st.plant, [gains], d.scenarios.subset([i]), st.simulation, st.reference,
                  [(0, 0)], 1, sensors=st.sensors, hf_cutoff_hz=st.objectives.hf_cutoff_hz,
                  governor=gov)  # fmt: skip
    tr = trace_frame(b.traces[0])
    u = tr["u"].to_numpy()[tr["t"].to_numpy() >= st.simulation.t_skip - 1e-12]
    rail, sign = rail_rates(u, st.simulation.sample_time, st.plant.u_max)
    j = METRIC_NAMES.index(d.objectives[0])
    return replace(cand, rail_reversal_hz=rail, sign_change_hz=sign, measured_on=f"scenario {i}",
                   per_scenario=metrics[:, j])  # fmt: skip


def _alternative(
    d: ReportData, c: str, thr: Thresholds, skip: int
) -> tuple[Candidate, Gains, Governor] | None:
    """The deployable alternative of controller ``c`` (see the module docstring)."""
    fr = d.controllers[c].front
    fr = fr[(fr["trial"] != skip) & (fr["saturation"].astype(float) < thr.max_saturation)]
    fr = fr.sort_values(d.objectives).iloc[:MAX_ALTERNATIVES]
    rows: list[tuple[pd.Series, Gains]] = []
    for _, r in fr.iterrows():
        g = _gains_of(r, c, d.study.options(c))
        if g is not None:
            rows.append((r, g))
    if not rows:
        return None
    st = d.study
    govs = [trial_governor(st, r) for r, _ in rows]
    b = run_batch(
        st.plant, [g for _, g in rows], d.scenarios, st.simulation, st.reference,
        sensors=st.sensors, hf_cutoff_hz=st.objectives.hf_cutoff_hz, governor=govs,
    )  # fmt: skip
    for k, (r, g) in enumerate(rows):
        cand = _measured(d, _candidate(d, c, r, "alternative", None), g, b.metrics[k], govs[k])
        if cand.deployable(thr):
            return cand, g, govs[k]
    return None


def _paired(d: ReportData, cands: list[Candidate]) -> dict[tuple[str, str], PairedTest]:
    out = {}
    for i, x in enumerate(cands):
        for y in cands[i + 1 :]:
            if x.per_scenario.size and y.per_scenario.size:
                t = paired_test(d.objectives[0], x.per_scenario, y.per_scenario)
                out[(x.controller, y.controller)] = t
    return out


def _deployed_gains(d: ReportData, dec: DeployDecision) -> tuple[Gains, Governor] | None:
    """The gains and governor of the validated decision's point (None: nothing deployed or
    no such controller here)."""
    from ..controllers import REGISTRY, get

    if dec.controller is None or dec.controller not in REGISTRY or not dec.gains:
        return None
    try:
        g = get(dec.controller).make_gains(dec.gains, d.study.options(dec.controller))
        gov = d.study.governor
        if gov.on and dec.governor:
            gov = gov.with_params(dec.governor)
    except (ValueError, TypeError):
        return None
    return g, gov


def make_decision(d: ReportData, s: Comparison, compute_worst: bool = True) -> Decision:
    """The validated decision (computed when missing and ``d`` was re-simulated), then every
    front's recommended point measured under the ``[report]`` rules as a description; the
    box search of the old rule's choice runs only when there is no validated decision."""
    validated, vnote = validated_decision(d, d.resim is not None, compute_worst)
    if validated is not None:
        compute_worst = False  # the validated numbers hold the box's worst cases
    thr = Thresholds.of(d.study.report)
    sim = d.resim.metrics if d.resim is not None else {}
    recs, finals, gains, alts = [], [], {}, {}
    govs: dict[str, Governor] = {}  # controller → the governor of its final candidate's trial
    for c, r in d.controllers.items():
        if r.recommended is None:
            continue
        cand = _candidate(d, c, r.recommended, "recommended", None)
        g = _gains_of(r.recommended, c, d.study.options(c))
        gov = trial_governor(d.study, r.recommended)
        if g is not None and c in sim:
            cand = _measured(d, cand, g, sim[c], gov)
        recs.append(cand)
        final, final_g = cand, g
        if g is not None and c in sim and not cand.deployable(thr):
            alt = _alternative(d, c, thr, cand.trial)
            alts[c] = alt[0] if alt else None
            if alt is not None:
                final, final_g, gov = alt
        finals.append(final)
        if final_g is not None:
            gains[c], govs[c] = final_g, gov
    ctrl = list(d.controllers)
    front_better = {
        (i, j): s.better_on_both(i, j)
        for i in ctrl
        for j in ctrl
        if i != j and len(d.controllers[i].front) and len(d.controllers[j].front)
    }
    choice = decide(finals, d.objectives, thr, _paired(d, finals), front_better)
    worst, set_worst = {}, {}
    for cand in choice.deployable:
        c = cand.controller
        set_worst[c] = _worst_of(cand.per_scenario)
        if c in gains:
            chosen = choice.chosen is not None and choice.chosen.controller == c
            worst[c] = (
                worst_case(
                    d, c, cand.trial, gains[c], compute_worst and d.resim is not None, govs[c]
                )
                if chosen
                else read_worst(d, c, cand.trial, gains[c], govs[c])
            )
    target = None
    deployed = _deployed_gains(d, validated) if validated is not None else None
    if deployed is not None and d.resim is not None:
        target = target_share(d, *deployed)
    elif validated is None and choice.chosen is not None and d.resim is not None:
        c = choice.chosen.controller
        if c in gains:
            target = target_share(d, gains[c], govs[c])
    return Decision(
        thresholds=thr,
        candidates=tuple(recs),
        alternatives=alts,
        choice=choice,
        worst=worst,
        set_worst=set_worst,
        target=target,
        certificates=certificate_counts(d),
        gains=gains,
        governors=govs,
        validated=validated,
        validated_note=vnote,
    )
