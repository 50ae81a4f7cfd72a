"""Batch evaluation of candidate gain sets: one kernel call, then objectives and constraints.

This is the bridge between the simulator and the optimizer. It knows nothing of optuna:
given G gain sets of one controller it returns G :class:`Evaluation` records with the
aggregated metrics, the study's objective values, every stability margin and the optuna-style
constraint values (≤ 0 feasible).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

from ..analysis.flowbudget import counted
from ..analysis.stability import (
    PerturbationBounds,
    check_all,
    constraint_names,
    constraints_from_checks,
    prepare_checks,
)
from ..controllers import Gains
from ..sim.governor import Governor
from ..sim.metrics import METRIC_NAMES, aggregate
from ..sim.scenarios import ScenarioSet
from ..sim.simulation import run_batch
from ..study import Study
from .clock import Clock

#: A diverged trial's unclipped peak command is told as at least this multiple of u_max.
DIVERGED_PEAK_FACTOR = 100.0


def metric_ceilings(study: Study) -> dict[str, float]:
    """Per metric, the finite stand-in for a run that diverged (SI, degrees for angles): the
    ``values`` of a diverged :class:`Evaluation` (the paper baseline's record keeps them; a
    tuning trial that diverged is stored PRUNED, without values: :func:`.records.told_state`).

    A huge stand-in (it was 1e12) squashes every plot, so a diverged evaluation gets a bound of
    each metric over runs that did not diverge: such a
    run keeps |θ| < θ_lim, so |e| = |θd − θ| < A + θ_lim; the applied command lies in ±u_max,
    so its sample-to-sample increment is at most 2·u_max, and so is the high-pass of SPEC §11
    (y = u − z with z a unit-gain low-pass of u that starts at u_0, so |z| ≤ u_max);
    saturation is a fraction. The unclipped peak command and the spool travel of a dynamic
    valve have no such bound and are told as ``DIVERGED_PEAK_FACTOR`` times u_max and
    2·u_max/Ts (the ideal valve's bound). The ``divergence`` constraint (+1) keeps the trial
    infeasible whatever its values.
    """
    err = math.degrees(study.reference.amplitude + study.plant.theta_limit)
    u_max = study.plant.u_max
    return {
        "rms_error_deg": err,
        "max_error_deg": err,
        "chattering": (2.0 * u_max) ** 2,
        "hf_power": (2.0 * u_max) ** 2,
        "travel": DIVERGED_PEAK_FACTOR * 2.0 * u_max / study.simulation.sample_time,
        "saturation": 1.0,
        "peak_command_V": DIVERGED_PEAK_FACTOR * u_max,
    }


def diverged_values(study: Study, finite: Mapping[str, float] | None = None) -> list[float]:
    """The objective values told for a diverged (or unevaluable) trial: for each objective the
    larger of its :func:`metric_ceilings` value and ``finite[name]`` (the worst value over the
    scenarios that did not diverge), so the trial is never told better than what it showed."""
    ceil = metric_ceilings(study)
    extra = finite or {}
    return [max(ceil[n], extra.get(n, -math.inf)) for n in study.objectives.names]


def constraint_keys(study: Study, controller: str) -> list[str]:
    """Names of a trial's constraints in the order :func:`evaluate_batch` stores them."""
    return [*constraint_names(controller, study.stability.constraint), "divergence"]


class Evaluation(NamedTuple):
    """The outcome of one gain set over the scenario set."""

    metrics: dict[str, float]  # metric → aggregate over counted scenarios (+inf: diverged)
    values: list[float]  # the study's objectives, finite (diverged_values when diverged)
    constraints: dict[str, float]  # name → value, ≤ 0 feasible; includes "divergence"
    margins: dict[str, float]  # check name → margin (positive when it holds)
    feasible: bool
    diverged: bool
    reason: str  # "" when feasible
    duration_s: float  # this gain set's share of the batch wall time


def _reason(diverged: bool, n_div: int, n_s: int, names: Sequence[str], cons: list[float]) -> str:
    parts = [f"diverged in {n_div}/{n_s} scenarios"] if diverged else []
    parts += [
        f"{n} constraint violated ({c:+.3g})" for n, c in zip(names, cons, strict=True) if c > 0
    ]
    return "; ".join(parts)


def evaluate_batch(
    study: Study,
    controller: str,
    gains: Sequence[Gains],
    scenarios: ScenarioSet,
    bounds: PerturbationBounds,
    governors: Sequence[Governor] | None = None,
    clock: Clock | None = None,
) -> list[Evaluation]:
    """Simulate every gain set against every scenario in one kernel call and score them;
    ``governors``: the reference governor of each gain set (none: the study's); ``clock``
    receives the time of the simulations and of the stability checks.

    The metrics and objectives aggregate over the scenarios that count
    (:func:`ehstune.analysis.flowbudget.counted`: all of them unless ``[objectives]
    untrackable = "exclude"``); divergence is judged on every scenario."""
    if not gains:
        return []
    mode = study.stability.constraint
    load: list[float] = []  # wall, CPU [s] of loading the compiled loop

    def loaded(wall: float, cpu: float) -> None:
        load.extend((wall, cpu))

    t0, c0 = time.perf_counter(), time.process_time()
    res = run_batch(
        study.plant, gains, scenarios, study.simulation, study.reference,
        sensors=study.sensors, hf_cutoff_hz=study.objectives.hf_cutoff_hz,
        governor=study.governor if governors is None else governors, on_load=loaded,
    )  # fmt: skip
    t_sim, c_sim = time.perf_counter() - t0, time.process_time() - c0
    if load:  # the run itself is the rest of the call
        t_sim, c_sim = t_sim - load[0], c_sim - load[1]
    t1, c1 = time.perf_counter(), time.process_time()
    if prepare_checks(controller):  # built now, once per process: cvxpy and the LMI problem
        loaded(time.perf_counter() - t1, time.process_time() - c1)
    t1, c1 = time.perf_counter(), time.process_time()
    share = t_sim / len(gains)
    keep = counted(study, scenarios)  # None: every scenario counts
    kept = res.metrics if keep is None else res.metrics[:, keep]
    agg = aggregate(np.moveaxis(kept, 2, 1), study.objectives.aggregate)  # (G, 5)
    out = []
    for i, g in enumerate(gains):
        checks = check_all(controller, g, bounds)
        margins = {k: float(c.margin) for k, c in checks.items()}
        cons = [float(c) for c in constraints_from_checks(controller, checks, mode)]
        n_div = int(res.diverged[i].sum())
        diverged = n_div > 0
        names = constraint_names(controller, mode)
        div = 1.0 if diverged else -1.0
        cons_all = dict(zip(constraint_keys(study, controller), [*cons, div], strict=True))
        metrics = {n: float(agg[i, j]) for j, n in enumerate(METRIC_NAMES)}
        values = [metrics[n] for n in study.objectives.names]
        if diverged or not all(math.isfinite(v) for v in values):
            fin = ~res.diverged[i] if keep is None else keep & ~res.diverged[i]
            ok = res.metrics[i, fin]  # (S_ok, 5): the counted scenarios that finished
            worst = dict(zip(METRIC_NAMES, ok.max(axis=0), strict=True)) if len(ok) else {}
            values = diverged_values(study, {k: float(v) for k, v in worst.items()})
        feasible = all(c <= 0.0 for c in cons_all.values())
        reason = _reason(diverged, n_div, len(scenarios), names, cons)
        out.append(
            Evaluation(metrics, values, cons_all, margins, feasible, diverged, reason, share)
        )
    if clock is not None:
        clock.add("simulation", t_sim, c_sim)
        clock.add("checks", time.perf_counter() - t1, time.process_time() - c1)
        clock.add("startup", sum(load[::2]), sum(load[1::2]))
    return out
