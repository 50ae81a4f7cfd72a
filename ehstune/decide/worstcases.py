"""Per-requirement worst-case search of a candidate inside the uncertainty box (issue 21).

For each metric with a limit (``[requirements.limits]``, metrics only: the rail-reversal rate
is measured, not searched) and the minimised metric, :func:`search_worst` runs ``ehstune
worst``'s search (:mod:`ehstune.analysis.worst`: scipy's differential evolution over the
study's factor box, a Latin-hypercube initial population of ``worst_popsize`` per free factor,
``worst_maxiter`` generations, one vectorised ``run_batch`` call per generation) with that
metric as its objective. Two differences from ``ehstune worst``: the initial population also
holds the candidate's worst validation scenario for the metric (when inside the box), so the
result is at least as bad as that scenario and a search that cannot beat it adds nothing; and
with ``untrackable = "exclude"`` a point of the box whose flow ratio is above 1 scores −1 (below
every metric), so that the search looks for the worst scenario the requirements count. The
search seed is derived from the validation seed, the candidate and the metric
(:func:`ehstune.decide.validation.search_seed`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.optimize import differential_evolution
from scipy.stats import qmc

from ..analysis.flowbudget import flow_ratios
from ..analysis.worst import DIVERGED_VALUE
from ..controllers import Gains
from ..requirements import Requirements, ValidationConfig
from ..sim.governor import Governor
from ..sim.metrics import METRIC_NAMES
from ..sim.scenarios import ScenarioSet
from ..sim.simulation import run_batch
from ..study import Study
from .valset import study_box


def search_metrics(req: Requirements) -> tuple[str, ...]:
    """The metrics searched for each top candidate, in METRIC_NAMES order: the limited ones
    and the minimised one."""
    want = set(req.limits or {}) | ({req.minimise} if req.minimise else set())
    return tuple(m for m in METRIC_NAMES if m in want)


def search_worst(
    study: Study,
    gains: Gains,
    governor: Governor,
    metric: str,
    start: ScenarioSet,
    start_value: float,
    cfg: ValidationConfig,
    seed: int,
    exclude_untrackable: bool,
) -> tuple[dict[str, Any], bool, int]:
    """(record of the worst scenario found, whether nothing beat ``start`` (one scenario, where
    ``metric`` is ``start_value``), closed loops simulated) of one search for ``metric``."""
    box = study_box(study)
    if len(box) == 0:
        return start.record(0), True, 0
    col = METRIC_NAMES.index(metric)
    n_eval = 0

    def values(s: ScenarioSet) -> np.ndarray:
        nonlocal n_eval
        n_eval += len(s)
        b = run_batch(
            study.plant, [gains], s, study.simulation, study.reference, sensors=study.sensors,
            hf_cutoff_hz=study.objectives.hf_cutoff_hz, governor=governor,
        )  # fmt: skip
        v = np.minimum(np.nan_to_num(b.metrics[0][:, col], nan=np.inf), DIVERGED_VALUE)
        if exclude_untrackable:
            v = np.where(flow_ratios(study, s) > 1.0, -1.0, v)
        return v

    def points(x: np.ndarray) -> ScenarioSet:  # (P, D) -> scenarios (the ideal loop: no effects)
        s = box.scenarios(x, "worst")
        return s if study.simulation.effects else s.without_effects()

    def negative(x: np.ndarray) -> np.ndarray:  # x: (D, P) -> (P,), minimised by DE
        return -values(points(np.asarray(x).T))

    rng = np.random.default_rng(seed)
    lo, hi = np.array(box.bounds).T
    n_init = max(5, cfg.worst_popsize * len(box))
    init = qmc.scale(qmc.LatinHypercube(len(box), seed=rng).random(n_init), lo, hi)
    pts, inside = box.points(start)
    if inside.any():
        init = np.vstack([init, pts[inside]])
    out = differential_evolution(
        negative, list(box.bounds), maxiter=cfg.worst_maxiter, init=init, rng=rng,
        vectorized=True, updating="deferred", polish=False, tol=1e-4,
    )  # fmt: skip
    best = -float(out.fun)
    if not best > min(start_value, DIVERGED_VALUE):
        return start.record(0), True, n_eval
    return points(np.asarray(out.x)[None, :]).record(0), False, n_eval
