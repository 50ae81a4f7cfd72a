"""Batch evaluation of candidate gain sets: one kernel call, then objectives and constraints.

This is the bridge between the simulator and the optimizer. It knows nothing of optuna:
given G gain sets of one controller it returns G :class:`Evaluation` records with the
aggregated metrics, the study's objective values, every stability margin and the optuna-style
constraint values (≤ 0 feasible).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from ..analysis.stability import (
    PerturbationBounds,
    check_all,
    constraint_names,
    constraints_from_checks,
)
from ..controllers import Gains
from ..sim.metrics import METRIC_NAMES, aggregate
from ..sim.scenarios import ScenarioSet
from ..sim.simulation import run_batch
from ..study import Study

#: Objective value told to the optimizer for a diverged run (optuna stores no NaN/inf here).
DIVERGED_PENALTY = 1e12


class Evaluation(NamedTuple):
    """The outcome of one gain set over the scenario set."""

    metrics: dict[str, float]  # metric → aggregate over scenarios (+inf when diverged)
    values: list[float]  # the study's objectives, finite (penalty when diverged)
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
) -> list[Evaluation]:
    """Simulate every gain set against every scenario in one kernel call and score them."""
    if not gains:
        return []
    mode = study.stability.constraint
    t0 = time.perf_counter()
    res = run_batch(
        study.plant, gains, scenarios, study.simulation, study.reference,
        sensors=study.sensors, hf_cutoff_hz=study.objectives.hf_cutoff_hz,
    )  # fmt: skip
    share = (time.perf_counter() - t0) / len(gains)
    agg = aggregate(np.moveaxis(res.metrics, 2, 1), study.objectives.aggregate)  # (G, 5)
    out = []
    for i, g in enumerate(gains):
        checks = check_all(controller, g, bounds)
        margins = {k: float(c.margin) for k, c in checks.items()}
        cons = [float(c) for c in constraints_from_checks(controller, checks, mode)]
        n_div = int(res.diverged[i].sum())
        diverged = n_div > 0
        names = constraint_names(controller, mode)
        cons_all = dict(zip(names, cons, strict=True))
        cons_all["divergence"] = 1.0 if diverged else -1.0
        metrics = {n: float(agg[i, j]) for j, n in enumerate(METRIC_NAMES)}
        values = [
            metrics[n] if math.isfinite(metrics[n]) else DIVERGED_PENALTY
            for n in study.objectives.names
        ]
        feasible = all(c <= 0.0 for c in cons_all.values())
        reason = _reason(diverged, n_div, len(scenarios), names, cons)
        out.append(
            Evaluation(metrics, values, cons_all, margins, feasible, diverged, reason, share)
        )
    return out
