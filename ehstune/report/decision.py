"""The decision rules of a report: which point is deployable, and whether one controller is
clearly better than the others.

Pure functions of numbers (no simulation, no files), so that the rules can be tested on
made-up values; :mod:`ehstune.report.evidence` measures the numbers for a results directory.

- **Deployable**: a point that saturates the valve on ``max_saturation`` or more of the samples
  (the study's aggregate over its scenarios), or reverses it rail to rail (|Δu| ≥ 1.8·u_max
  between two samples) more than ``max_rail_reversal_hz`` times per second, is not deployable.
- **Chosen**: among the deployable candidates, the lowest stored aggregate of the first
  objective (then of the next ones, then the report's order).
- **Clearly better**: the chosen candidate ``a`` is clearly better than another deployable
  candidate ``b`` when (1) no objective of ``a`` is higher than ``b``'s by more than the
  relative ``tie_tolerance`` and at least one is lower by more than it, (2) the paired test of
  the first objective over the scenarios is not significant in ``b``'s favour, and (3) that
  paired test is significant in ``a``'s favour (two-sided Wilcoxon, p < ``ALPHA``) or ``a``'s
  front is better than ``b``'s on both front indicators. Anything else is "no clear winner",
  and the reasons say which of (1)–(3) failed and what the trade-off is.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..sim.metrics import METRICS
from ..study import ReportConfig
from ..tune.pareto import PairedTest
from .fmt import fmt, fmt_p, pct
from .statistics import MIN_PAIRED_SCENARIOS, paired_unavailable
from .style import label

#: Significance level of the paired test in the decision.
ALPHA = 0.05
#: A rail-to-rail reversal: the applied command moves by at least this share of 2·u_max.
RAIL_SHARE = 0.9


@dataclass(frozen=True)
class Thresholds:
    """The ``[report]`` limits of the decision (see the module docstring)."""

    max_saturation: float = 0.5  # share of samples
    max_rail_reversal_hz: float = 100.0  # rail-to-rail reversals per second
    tie_tolerance: float = 0.05  # relative

    @classmethod
    def of(cls, cfg: ReportConfig) -> Thresholds:
        return cls(cfg.max_saturation, cfg.max_rail_reversal_hz, cfg.tie_tolerance)


@dataclass(frozen=True)
class Candidate:
    """One controller's point considered for deployment.

    ``objectives``: stored aggregates of the study's objectives (in its units); ``saturation``:
    stored aggregate share of saturated samples; ``rail_reversal_hz`` / ``sign_change_hz``:
    full-rate counts per second on the scenario ``measured_on`` (NaN when not simulated);
    ``per_scenario``: (S,) first objective over the study's set (empty when not simulated).
    """

    controller: str
    trial: int
    role: str  # "recommended" | "alternative"
    gains: Mapping[str, float]
    objectives: Mapping[str, float]
    saturation: float
    rail_reversal_hz: float = math.nan
    sign_change_hz: float = math.nan
    measured_on: str = ""
    per_scenario: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def problems(self, thr: Thresholds) -> list[str]:
        """Why the point is not deployable, each with the number that shows it (empty: it is)."""
        out = []
        if not self.saturation < thr.max_saturation:
            out.append(
                f"saturated on {pct(self.saturation)} of samples (limit {pct(thr.max_saturation)})"
            )
        if self.rail_reversal_hz > thr.max_rail_reversal_hz:
            out.append(
                f"{fmt(self.rail_reversal_hz)} rail-to-rail reversals per second"
                f"{' on ' + self.measured_on if self.measured_on else ''} "
                f"(limit {fmt(thr.max_rail_reversal_hz)}/s)"
            )
        return out

    def deployable(self, thr: Thresholds) -> bool:
        return not self.problems(thr)

    @property
    def name(self) -> str:
        return f"{label(self.controller)} trial {self.trial}"


@dataclass(frozen=True)
class Choice:
    """The decision: the chosen candidate (None if none is deployable), whether it is clearly
    better than every other deployable candidate, and the reasons in plain sentences."""

    chosen: Candidate | None
    clear: bool
    reasons: tuple[str, ...]
    tradeoffs: tuple[str, ...]
    deployable: tuple[Candidate, ...]
    rejected: tuple[Candidate, ...]


def rail_rates(u: np.ndarray, dt: float, u_max: float) -> tuple[float, float]:
    """(rail-to-rail reversals, sign changes) per second of the applied command ``u`` (N,) [V]
    sampled every ``dt`` [s]; a rail-to-rail reversal is |Δu| ≥ 1.8·u_max in one sample."""
    u = np.asarray(u, dtype=np.float64)
    if u.size < 2:
        return math.nan, math.nan
    span = (u.size - 1) * dt
    rail = int(np.count_nonzero(np.abs(np.diff(u)) >= 2.0 * RAIL_SHARE * u_max))
    sign = int(np.count_nonzero(u[1:] * u[:-1] < 0.0))
    return rail / span, sign / span


def _cmp(x: float, y: float, tol: float) -> int:
    """−1 if x is lower than y by more than ``tol`` (relative to the larger), +1 if higher, 0."""
    if not (math.isfinite(x) and math.isfinite(y)):
        if math.isfinite(x) != math.isfinite(y):
            return -1 if math.isfinite(x) else 1
        return 0
    scale = max(abs(x), abs(y))
    if scale == 0.0 or abs(x - y) <= tol * scale:
        return 0
    return -1 if x < y else 1


def lexicographic_best(cands: Sequence[Candidate], objectives: Sequence[str]) -> Candidate:
    """The candidate with the lowest objectives, in order (ties: the earlier one)."""

    def key(k: int) -> tuple[float, ...]:
        c = cands[k]
        return (*(np.nan_to_num(c.objectives[m], nan=math.inf) for m in objectives), k)

    return cands[min(range(len(cands)), key=key)]


def _values(c: Candidate, m: str) -> str:
    unit = METRICS[m][0] if m in METRICS else ""
    return fmt(float(c.objectives[m]), unit)


def tradeoff(a: Candidate, b: Candidate, objectives: Sequence[str], tol: float) -> str:
    """Where each of two candidates is lower by more than ``tol`` (empty if nowhere)."""
    lower_a = [m for m in objectives if _cmp(a.objectives[m], b.objectives[m], tol) < 0]
    lower_b = [m for m in objectives if _cmp(a.objectives[m], b.objectives[m], tol) > 0]
    if not (lower_a and lower_b):
        return ""

    def side(c: Candidate, o: Candidate, ms: list[str]) -> str:
        vals = ", ".join(f"{m} {_values(c, m)} vs {_values(o, m)}" for m in ms)
        return f"{label(c.controller)} is lower on {vals}"

    return f"{side(a, b, lower_a)}; {side(b, a, lower_b)}"


def _paired_favours(t: PairedTest | None, a_first: bool) -> int:
    """+1 if the test favours a significantly, −1 if it favours b, 0 otherwise."""
    if t is None or t.n < MIN_PAIRED_SCENARIOS or not t.p_value < ALPHA:
        return 0
    a_lower = t.median_diff < 0 if a_first else t.median_diff > 0
    return 1 if a_lower else -1


def _paired_text(t: PairedTest | None, pair: tuple[str, str]) -> str:
    if t is None:
        return "no paired test (not re-simulated)"
    if t.n < MIN_PAIRED_SCENARIOS:
        return paired_unavailable(t.n + t.n_excluded, t.n)
    x = label(pair[0])
    s = (
        f"paired {t.metric} over {t.n} scenarios: {x} lower in {t.wins}, higher in {t.losses} "
        f"(Wilcoxon {fmt_p(t.p_value)}"
    )
    return s + ")"


def decide(
    cands: Sequence[Candidate],
    objectives: Sequence[str],
    thr: Thresholds,
    paired: Mapping[tuple[str, str], PairedTest],
    front_better: Mapping[tuple[str, str], bool],
) -> Choice:
    """Apply the rules of the module docstring.

    ``cands`` holds at most one candidate per controller, in the report's order; ``paired``
    maps (x, y) (x before y in that order) to the paired test of the first objective;
    ``front_better[(i, j)]`` says whether i's front is better than j's on both indicators.
    """
    ok = tuple(c for c in cands if c.deployable(thr))
    bad = tuple(c for c in cands if not c.deployable(thr))
    if not ok:
        none = "no candidate is deployable" if cands else "no controller has a recommended point"
        return Choice(None, False, (none,), (), ok, bad)
    a = lexicographic_best(ok, objectives)
    order = [c.controller for c in cands]
    reasons: list[str] = []
    trades: list[str] = []
    clear = True
    for b in ok:
        if b is a:
            continue
        a_first = order.index(a.controller) < order.index(b.controller)
        pair = (a.controller, b.controller) if a_first else (b.controller, a.controller)
        t = paired.get(pair)
        la, lb = label(a.controller), label(b.controller)
        cmp = [_cmp(a.objectives[m], b.objectives[m], thr.tie_tolerance) for m in objectives]
        dominates = all(k <= 0 for k in cmp) and any(k < 0 for k in cmp)
        fav = _paired_favours(t, a_first)
        fronts = bool(front_better.get((a.controller, b.controller), False))
        tr = tradeoff(a, b, objectives, thr.tie_tolerance)
        if tr:
            trades.append(tr)
        ptxt = _paired_text(t, pair)
        if dominates and fav >= 0 and (fav > 0 or fronts):
            support = ptxt if fav > 0 else f"{la}'s front is better on both indicators"
            reasons.append(
                f"{la} is clearly better than {lb}: no objective higher by more than "
                f"{pct(thr.tie_tolerance)} at the recommended points, at least one lower; "
                f"{support}."
            )
            continue
        clear = False
        why: list[str] = []
        if not dominates:
            why.append(
                "the points trade objectives"
                if tr
                else f"their objectives are within "
                f"{pct(thr.tie_tolerance)} of each other or trade off below that tolerance"
            )
        if fav < 0:
            why.append(f"the paired test favours {lb}: {ptxt}")
        elif t is not None and t.n < MIN_PAIRED_SCENARIOS:
            why.append(f"no paired test: {ptxt}")
        elif fav == 0:
            why.append(f"the paired test is not significant: {ptxt}")
        if not fronts:
            rev = bool(front_better.get((b.controller, a.controller), False))
            why.append(
                f"{lb}'s front is better on both indicators"
                if rev
                else "neither front is better on both indicators"
            )
        reasons.append(f"{la} is not clearly better than {lb}: " + "; ".join(why) + ".")
    return Choice(a, clear, tuple(reasons), tuple(trades), ok, bad)
