"""The numbers that compare the controllers of a report (computed here, drawn elsewhere).

:func:`compare` turns a :class:`~ehstune.report.data.ReportData` into a frozen
:class:`Comparison`:

- the hypervolume of every front (pymoo's ``HV``) on one normalisation over the union of all
  fronts, reference point :data:`~ehstune.tune.pareto.HV_REFERENCE` in each objective;
- the dominance matrix: entry (i, j) is the share of j's front dominated by i's front
  (NaN on the diagonal and where j's front is empty);
- the best controller: among those with a recommended point, the lowest stored aggregate of the
  first objective at that point (then of the next objectives, then the report's order);
- the pairs compared: the best controller with every other one that has a recommended point,
  each pair written (x, y) with x before y in the report's order, so that two controllers give
  the single pair of the earlier report; for the pairs of re-simulated controllers, one
  Wilcoxon signed-rank test per metric over the scenarios
  (:func:`~ehstune.tune.pareto.paired_test`, counts of x < y) when the set has at least
  :data:`MIN_PAIRED_SCENARIOS` scenarios (with fewer, the smallest two-sided p the exact test
  can give is 2/2^n ≥ 0.0625: no test is shown, :func:`paired_unavailable` says why);
- per pair, the chattering ratio y/x at equal RMS error (when both are objectives).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from ..sim.metrics import METRIC_NAMES
from ..tune import pareto
from .data import ReportData

Pair = tuple[str, str]

#: Fewest scenarios a paired test is computed and shown over: with n ≤ 5 the exact two-sided
#: Wilcoxon signed-rank test cannot reach p < 0.05 (its smallest p is 2/2^n).
MIN_PAIRED_SCENARIOS = 6

#: The decision rule of :func:`best_controller`, as the report states it.
BEST_RULE = "lowest {objective} at its recommended point"


@dataclass(frozen=True)
class Comparison:
    """Indicators of every controller's front and the paired tests against the best one.

    ``hypervolume`` is indexed by controller; ``dominance`` has the dominating controller as
    index and the dominated one as column; ``paired`` maps a pair (x, y) to one test per metric
    of ``METRIC_NAMES`` (differences x − y); ``chatter_ratio`` maps it to y's chattering over
    x's at equal RMS error (NaN where undefined).
    """

    controllers: tuple[str, ...]
    normalisation: pareto.Normalisation | None
    hypervolume: pd.Series
    dominance: pd.DataFrame
    best: str | None
    best_rule: str
    pairs: tuple[Pair, ...]
    paired: Mapping[Pair, tuple[pareto.PairedTest, ...]]
    chatter_ratio: Mapping[Pair, float]
    #: why no paired test is shown ("" when the set is large enough), :func:`paired_unavailable`
    paired_note: str = ""

    def share(self, by: str, of: str) -> float:
        """Share of ``of``'s front dominated by ``by``'s front."""
        return float(self.dominance.loc[by, of])  # type: ignore[arg-type]

    def better_on_both(self, i: str, j: str) -> bool:
        """i's front dominates more of j's than j's of i's, and its hypervolume is larger."""
        hv = self.hypervolume
        return bool(self.share(i, j) > self.share(j, i) and hv[i] > hv[j])


def hypervolumes(
    fronts: Mapping[str, np.ndarray],
) -> tuple[pareto.Normalisation | None, pd.Series]:
    """Common normalisation of the (n_i, m) fronts and each front's hypervolume (0 if empty)."""
    got = [f for f in fronts.values() if len(f)]
    if not got:
        return None, pd.Series(math.nan, index=list(fronts), dtype=float)
    norm = pareto.Normalisation.of(*got)
    hv = {c: pareto.hypervolume(f, norm) for c, f in fronts.items()}
    return norm, pd.Series(hv, index=list(fronts), dtype=float)


def dominance_matrix(fronts: Mapping[str, np.ndarray]) -> pd.DataFrame:
    """Entry (i, j): share of front j dominated by front i; NaN on the diagonal."""
    names = list(fronts)
    out = pd.DataFrame(math.nan, index=names, columns=names, dtype=float)
    for i in names:
        for j in names:
            if i != j:
                out.loc[i, j] = pareto.dominated_share(fronts[i], fronts[j])
    out.index.name, out.columns.name = "dominating", "dominated"
    return out


def best_controller(recommended: Mapping[str, np.ndarray]) -> str | None:
    """The controller whose recommended objective vector is lexicographically lowest.

    ``recommended`` maps controller → (m,) stored objectives, in the report's order (which
    breaks exact ties); None when it is empty.
    """
    if not recommended:
        return None
    names = list(recommended)
    keys = [(*np.nan_to_num(recommended[c], nan=math.inf), k) for k, c in enumerate(names)]
    return names[min(range(len(names)), key=lambda k: keys[k])]


def comparison_pairs(order: Sequence[str], best: str | None) -> tuple[Pair, ...]:
    """(x, y) for the best controller and each other one of ``order``; x precedes y in it."""
    if best is None or best not in order:
        return ()
    ib = list(order).index(best)
    return tuple((c, best) if k < ib else (best, c) for k, c in enumerate(order) if c != best)


def paired_unavailable(n_scenarios: int, n_finite: int | None = None) -> str:
    """Why no paired test is shown over ``n_scenarios`` (``n_finite`` of them finite for both
    points), or "" when there are enough (:data:`MIN_PAIRED_SCENARIOS`)."""
    n = n_scenarios if n_finite is None else min(n_finite, n_scenarios)
    if n >= MIN_PAIRED_SCENARIOS:
        return ""
    out = f"paired test needs ≥ {MIN_PAIRED_SCENARIOS} scenarios; this set has {n_scenarios}"
    return out if n == n_scenarios else f"{out} ({n} finite for both points)"


def paired_tests(
    metrics: Mapping[str, np.ndarray], pairs: Sequence[Pair]
) -> dict[Pair, tuple[pareto.PairedTest, ...]]:
    """Per pair (x, y), one paired test per metric of the (S, n_metrics) per-scenario metrics."""
    return {
        (x, y): tuple(
            pareto.paired_test(m, metrics[x][:, k], metrics[y][:, k])
            for k, m in enumerate(METRIC_NAMES)
        )
        for x, y in pairs
    }


def compare(d: ReportData) -> Comparison:
    """The :class:`Comparison` of every controller in ``d`` (see the module docstring)."""
    objs = d.objectives
    fronts = {c: r.front[objs].to_numpy(float) for c, r in d.controllers.items()}
    norm, hv = hypervolumes(fronts)
    rec = {
        c: r.recommended[objs].to_numpy(float)
        for c, r in d.controllers.items()
        if r.recommended is not None
    }
    best = best_controller(rec)
    pairs = comparison_pairs(list(rec), best)
    sim = d.resim.metrics if d.resim is not None else {}
    note = paired_unavailable(len(d.scenarios))
    simulated = [(x, y) for x, y in pairs if x in sim and y in sim] if not note else []
    paired = paired_tests(sim, simulated)
    ratio: dict[Pair, float] = {}
    if {"rms_error_deg", "chattering"} <= set(objs):
        cols = ["rms_error_deg", "chattering"]
        for x, y in pairs:
            fx, fy = (d.controllers[k].front[cols].to_numpy(float) for k in (x, y))
            ratio[(x, y)] = pareto.ratio_at_equal_x(fx, fy)
    return Comparison(
        controllers=tuple(d.controllers),
        normalisation=norm,
        hypervolume=hv,
        dominance=dominance_matrix(fronts),
        best=best,
        best_rule=BEST_RULE.format(objective=objs[0]),
        pairs=pairs,
        paired=paired,
        chatter_ratio=ratio,
        paired_note=note,
    )
