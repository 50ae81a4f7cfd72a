"""Pareto fronts of stored trials and the numbers a report compares them with.

Pure data, no drawing: feasible non-dominated fronts (pymoo's non-dominated sorting),
hypervolume (pymoo's ``HV``) against one common normalisation, the share of one front
dominated by the other, the recommended point per the ``[report]`` decision rule, the chattering
ratio at equal RMS error, and the paired Wilcoxon signed-rank comparison (scipy).

All objectives are minimised. Objective matrices ``F`` have shape (n_points, n_objectives)
in the units of the metric names (``rms_error_deg`` in degrees, ``chattering`` in V², ...).

Decision rules (``ReportConfig.decision``), all applied to the feasible front of one controller
after normalising each objective to [0, 1] by that front's ideal and nadir point
(an objective that is constant on the front maps to 0):

- ``knee``: the point nearest the ideal point (Euclidean distance in the normalised objectives,
  i.e. compromise programming with p = 2). The "maximum distance below the hyperplane through
  the extreme points" knee (Das 1999) was tried first and rejected: with three objectives the
  extreme points of real fronts are nearly collinear (the minimum-error point is also the
  maximum-chattering and maximum-saturation point), the plane's normal gets mixed signs, and it
  picked that extreme point itself.
- ``high_tradeoff``: pymoo's ``HighTradeoffPoints`` (largest least-gain-per-unit-sacrifice
  outliers); among several outliers the one closest to the ideal point; when pymoo finds none
  (fronts of < 3 points, no outlier) the knee.
- ``pseudo_weights``: pymoo's ``PseudoWeights`` with the configured weights normalised to sum 1
  (equal weights when none are given).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from pymoo.indicators.hv import HV
from pymoo.util.nds.non_dominated_sorting import NonDominatedSorting
from scipy import stats

from ..errors import ConfigError, EhstuneError

if TYPE_CHECKING:
    from ..study import ReportConfig

#: Reference point of the hypervolume in normalised objective space (ideal = 0, nadir = 1).
HV_REFERENCE: float = 1.1


class NoFeasibleTrial(EhstuneError):
    """A controller has no feasible, completed trial with finite objectives."""


def feasible_trials(trials: pd.DataFrame, objectives: list[str]) -> pd.DataFrame:
    """Rows that are COMPLETE, feasible, not diverged and have finite objectives."""
    if trials.empty:
        return trials
    ok = (trials["state"] == "COMPLETE") & trials["feasible"].astype(bool)
    ok &= ~trials["diverged"].astype(bool)
    vals = trials[objectives].to_numpy(dtype=float)
    ok &= np.isfinite(vals).all(axis=1)
    return trials[ok.to_numpy()]


def non_dominated(F: np.ndarray) -> np.ndarray:
    """Indices (sorted) of the non-dominated rows of ``F`` (n, m); duplicates are all kept."""
    F = np.asarray(F, dtype=float)
    if F.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    if F.shape[0] == 1:
        return np.zeros(1, dtype=np.int64)
    idx = NonDominatedSorting().do(F, only_non_dominated_front=True)
    return np.sort(np.asarray(idx, dtype=np.int64))


def front(trials: pd.DataFrame, objectives: list[str]) -> pd.DataFrame:
    """The feasible Pareto front of one controller's trials, sorted by the first objective."""
    feas = feasible_trials(trials, objectives)
    if feas.empty:
        return feas
    idx = non_dominated(feas[objectives].to_numpy(dtype=float))
    return feas.iloc[idx].sort_values(objectives[0], kind="stable")


@dataclass(frozen=True)
class Normalisation:
    """Affine map f ↦ (f − ideal)/(nadir − ideal) per objective; span 0 maps to 0."""

    ideal: np.ndarray  # (m,)
    nadir: np.ndarray  # (m,)

    @classmethod
    def of(cls, *fronts: np.ndarray) -> Normalisation:
        """Ideal and nadir over the union of the given (n_i, m) fronts (empty ones ignored)."""
        rows = [np.asarray(f, dtype=float) for f in fronts if len(f)]
        if not rows:
            raise ValueError("no points to normalise")
        allf = np.vstack(rows)
        return cls(allf.min(axis=0), allf.max(axis=0))

    def apply(self, F: np.ndarray) -> np.ndarray:
        span = self.nadir - self.ideal
        safe = np.where(span > 0.0, span, 1.0)
        return np.where(span > 0.0, (np.asarray(F, dtype=float) - self.ideal) / safe, 0.0)


def hypervolume(F: np.ndarray, norm: Normalisation, ref: float = HV_REFERENCE) -> float:
    """Hypervolume of ``F`` (n, m) after ``norm``, against the point (ref, …, ref); pymoo ``HV``.

    Points outside the reference box contribute nothing; an empty front has volume 0.
    """
    if len(F) == 0:
        return 0.0
    Fn = norm.apply(F)
    return float(HV(ref_point=np.full(Fn.shape[1], ref)).do(Fn))


def dominates(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise Pareto dominance: out[i, j] is True when a[i] dominates b[j] (minimisation)."""
    a3 = np.asarray(a, dtype=float)[:, None, :]
    b3 = np.asarray(b, dtype=float)[None, :, :]
    return np.all(a3 <= b3, axis=2) & np.any(a3 < b3, axis=2)


def dominated_share(by: np.ndarray, of: np.ndarray) -> float:
    """Share in [0, 1] of the points of front ``of`` dominated by at least one point of ``by``.

    NaN when ``of`` is empty; 0 when ``by`` is empty.
    """
    if len(of) == 0:
        return math.nan
    if len(by) == 0:
        return 0.0
    return float(dominates(by, of).any(axis=0).mean())


def _front_normalised(F: np.ndarray) -> np.ndarray:
    return Normalisation.of(F).apply(F)


def knee_index(F: np.ndarray) -> int:
    """Index of the knee of front ``F`` (n, m): nearest the ideal point after normalisation.

    Each objective is mapped to [0, 1] over the front; ties go to the smaller normalised sum,
    then to the lower index.
    """
    Fn = _front_normalised(F)
    dist = np.linalg.norm(Fn, axis=1)
    order = np.lexsort((np.arange(len(Fn)), Fn.sum(axis=1), np.round(dist, 12)))
    return int(order[0])


def choose(F: np.ndarray, config: ReportConfig) -> tuple[int, str]:
    """Index into front ``F`` (n, m) of the recommended point and a note on the rule used."""
    F = np.asarray(F, dtype=float)
    n, m = F.shape
    if n == 0:
        raise NoFeasibleTrial("the front is empty")
    if n == 1:
        return 0, "the only point of the front"
    Fn = _front_normalised(F)
    if config.decision == "pseudo_weights":
        weights = np.ones(m) if config.weights is None else np.asarray(config.weights, float)
        if weights.shape != (m,):
            raise ConfigError(
                "report.weights", f"needs one weight per objective ({m}), got {weights.size}"
            )
        if weights.sum() <= 0.0:
            raise ConfigError("report.weights", "at least one weight must be positive")
        note = "pymoo PseudoWeights, weights " + ", ".join(
            f"{w:.3g}" for w in weights / weights.sum()
        )
        # An objective constant on the front has no pseudo-weight (0/0): drop it and its weight.
        keep = Fn.max(axis=0) > Fn.min(axis=0)
        if not (weights[keep] > 0.0).any():
            return knee_index(F), "knee (the weighted objectives are constant on the front)"
        with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
            warnings.simplefilter("ignore", DeprecationWarning)  # pymoo imports scipy's ckdtree
            from pymoo.mcdm.pseudo_weights import PseudoWeights

            w = weights[keep] / weights[keep].sum()
            i = int(PseudoWeights(w).do(Fn[:, keep]))
        return i, note
    if config.decision == "high_tradeoff" and m >= 2 and n >= 3:
        with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
            # pymoo calls warnings.filterwarnings("ignore") inside; catch_warnings restores it.
            warnings.filterwarnings("ignore", category=DeprecationWarning)  # scipy's ckdtree
            from pymoo.mcdm.high_tradeoff import HighTradeoffPoints

            found = HighTradeoffPoints().do(Fn)
        if found is not None and len(np.atleast_1d(found)) > 0:
            cand = np.atleast_1d(np.asarray(found, dtype=np.int64))
            best = cand[np.argmin(np.linalg.norm(Fn[cand], axis=1))]
            return int(best), "pymoo HighTradeoffPoints"
        return knee_index(F), "knee (pymoo HighTradeoffPoints found no trade-off outlier)"
    if config.decision == "high_tradeoff":
        return knee_index(F), "knee (front too small for HighTradeoffPoints)"
    return knee_index(F), "knee: nearest the ideal point (objectives normalised over the front)"


def recommend(trials: pd.DataFrame, objectives: list[str], config: ReportConfig) -> int:
    """Optuna trial number of the recommended feasible trial among one controller's trials.

    The rule is ``config.decision`` (see the module docstring), applied to the feasible front.
    Raises :class:`NoFeasibleTrial` when no trial is feasible.
    """
    fr = front(trials, objectives)
    if fr.empty:
        raise NoFeasibleTrial("no feasible completed trial with finite objectives")
    i, _ = choose(fr[objectives].to_numpy(dtype=float), config)
    return int(fr["trial"].iloc[i])


def attainment(F: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Best (smallest) second coordinate reachable with first coordinate ≤ x.

    ``F`` (n, 2) are points (x_i, y_i); returns shape (len(x),), +inf where no x_i ≤ x.
    """
    F = np.asarray(F, dtype=float)
    order = np.argsort(F[:, 0], kind="stable")
    xs, ys = F[order, 0], np.minimum.accumulate(F[order, 1])
    pos = np.searchsorted(xs, np.asarray(x, dtype=float), side="right") - 1
    return np.where(pos >= 0, ys[np.clip(pos, 0, None)], np.inf)


def ratio_at_equal_x(a: np.ndarray, b: np.ndarray, n_grid: int = 64) -> float:
    """Geometric-mean ratio y_b(x)/y_a(x) of the attainment curves over their common x range.

    ``a``, ``b`` (n, 2) points (x, y) with y > 0, e.g. (RMS error, chattering). The common range
    is [max(min x_a, min x_b), max(max x_a, max x_b)], sampled on ``n_grid`` points (log-spaced
    when x > 0). NaN when a front is empty or a y is not positive.
    """
    if len(a) == 0 or len(b) == 0:
        return math.nan
    a, b = np.asarray(a, float), np.asarray(b, float)
    if np.any(a[:, 1] <= 0.0) or np.any(b[:, 1] <= 0.0):
        return math.nan
    lo = max(a[:, 0].min(), b[:, 0].min())
    hi = max(a[:, 0].max(), b[:, 0].max())
    if hi <= lo:
        x = np.array([lo])
    elif lo > 0.0:
        x = np.geomspace(lo, hi, n_grid)
    else:
        x = np.linspace(lo, hi, n_grid)
    r = attainment(b, x) / attainment(a, x)
    return float(np.exp(np.mean(np.log(r))))


@dataclass(frozen=True)
class PairedTest:
    """Paired per-scenario comparison of metric values x (first) against y (second).

    ``median_diff`` is the median of x − y over the ``n`` scenarios where both are finite;
    ``wins`` counts x < y, ``losses`` x > y, ``ties`` x == y; ``p_value`` is the two-sided
    Wilcoxon signed-rank p-value (NaN when every difference is zero or n = 0).
    """

    metric: str
    n: int
    n_excluded: int
    median_diff: float
    median_ratio: float
    wins: int
    losses: int
    ties: int
    p_value: float


def paired_test(metric: str, x: np.ndarray, y: np.ndarray) -> PairedTest:
    """Wilcoxon signed-rank test (scipy, zero differences dropped) of paired samples x, y (S,)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    ok = np.isfinite(x) & np.isfinite(y)
    d = x[ok] - y[ok]
    n = int(ok.sum())
    with np.errstate(divide="ignore", invalid="ignore"):
        ratios = x[ok] / y[ok]
    ratios = ratios[np.isfinite(ratios) & (ratios > 0)]
    p = math.nan
    if n > 0 and np.any(d != 0.0):
        with warnings.catch_warnings():
            # scipy's small-sample / zeros / normal-approximation notices
            warnings.filterwarnings("ignore", category=UserWarning)
            warnings.filterwarnings("ignore", category=RuntimeWarning)
            p = float(stats.wilcoxon(d, zero_method="wilcox").pvalue)
    return PairedTest(
        metric=metric,
        n=n,
        n_excluded=int(len(x) - n),
        median_diff=float(np.median(d)) if n else math.nan,
        median_ratio=float(np.exp(np.median(np.log(ratios)))) if len(ratios) else math.nan,
        wins=int((d < 0).sum()),
        losses=int((d > 0).sum()),
        ties=int((d == 0).sum()),
        p_value=p,
    )
