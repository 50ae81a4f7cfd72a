"""The transfer gap of a study with deployment effects (SPEC §10): ideal loop against hardware.

Two fronts per controller, every point of each re-simulated on both loops over the study's
scenarios (common random numbers; the ideal loop is :meth:`Study.without_effects` on
:meth:`ScenarioSet.without_effects`, so leakage, friction and Δf are the same):

- the hardware-tuned front: the study's own feasible Pareto front (tuned on the hardware
  model);
- the ideal-tuned front: the ideal twin's (the same study tuned with every effect off, stored
  in ``<results>/ideal/`` by ``ehstune tune``).

The fronts are compared at matched high-frequency power (:data:`MATCH_METRIC`), not at one
chosen point each (two knees of separately normalised fronts compare mostly where each knee
fell): on each loop, the lowest aggregate RMS error each front reaches among its points whose
aggregate ``hf_power`` is at or below a common budget. The budgets of a loop
(:func:`budgets`): the tightest both fronts meet (the larger of their smallest ``hf_power``),
the geometric middle between it and the smaller of their largest ``hf_power``, and none. A
point that diverges in a scenario has +inf aggregates and is never the best.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..analysis.flowbudget import counted
from ..errors import EhstuneError
from ..sim.metrics import METRIC_NAMES, aggregate
from ..sim.scenarios import ScenarioSet
from ..sim.simulation import run_batch
from ..study import Study
from ..tune import pareto
from ..tune.recommended import trial_gains, trial_row_governor
from ..tune.results import BASELINE_STATE, IDEAL_DIR, Results, load_results
from .fmt import fmt, times
from .style import label

#: The metric the fronts are compared in, and the metric they are matched at.
LOSS_METRIC, MATCH_METRIC = "rms_error_deg", "hf_power"
#: The two loops, in the order the report shows them.
LOOPS: tuple[str, ...] = ("hardware", "ideal")
LOOP_TEXT = {"hardware": "hardware model", "ideal": "ideal loop"}
_J = {m: k for k, m in enumerate(METRIC_NAMES)}


@dataclass(frozen=True)
class BestPoint:
    """The point of a front a budget selects: its trial and aggregates on that loop."""

    trial: int
    rms_error_deg: float
    hf_power: float
    saturation: float


@dataclass(frozen=True)
class FrontOnLoops:
    """Every point of one front on both loops: ``trials`` (n,), and per loop the aggregate
    metrics (n, M) in METRIC_NAMES order (+inf where a scenario diverged) and the number of
    diverged scenarios (n,)."""

    trials: tuple[int, ...]
    metrics: Mapping[str, np.ndarray]
    diverged: Mapping[str, np.ndarray]

    def _ok(self, loop: str) -> np.ndarray:
        m = self.metrics[loop]
        return np.isfinite(m[:, _J[LOSS_METRIC]]) & np.isfinite(m[:, _J[MATCH_METRIC]])

    def match_range(self, loop: str) -> tuple[float, float]:
        """Smallest and largest ``hf_power`` of its finite points on ``loop`` (NaN: none)."""
        hf = self.metrics[loop][self._ok(loop), _J[MATCH_METRIC]]
        return (float(hf.min()), float(hf.max())) if hf.size else (math.nan, math.nan)

    def best_within(self, loop: str, budget: float) -> BestPoint | None:
        """The lowest-RMS point with ``hf_power`` ≤ ``budget`` on ``loop`` (ties: the lower
        ``hf_power``, then the earlier point); None when no finite point is within it."""
        m = self.metrics[loop]
        ok = self._ok(loop) & (m[:, _J[MATCH_METRIC]] <= budget)
        if not ok.any():
            return None
        idx = np.flatnonzero(ok)
        k = int(idx[np.lexsort((idx, m[idx, _J[MATCH_METRIC]], m[idx, _J[LOSS_METRIC]]))[0]])
        row = m[k]
        return BestPoint(
            self.trials[k],
            float(row[_J[LOSS_METRIC]]),
            float(row[_J[MATCH_METRIC]]),
            float(row[_J["saturation"]]),
        )


@dataclass(frozen=True)
class Matched:
    """Both fronts at one ``hf_power`` budget on one loop (``kind``: which budget)."""

    loop: str
    kind: str  # "tightest common" | "middle" | "no budget"
    budget: float  # hf_power ≤ budget [V²]; inf for none
    hardware_tuned: BestPoint | None
    ideal_tuned: BestPoint | None

    @property
    def ratio(self) -> float:
        """Ideal-tuned RMS / hardware-tuned RMS at this budget (> 1: the hardware-tuned
        front tracks better); NaN when either is missing."""
        if self.hardware_tuned is None or self.ideal_tuned is None:
            return math.nan
        return _ratio(self.ideal_tuned.rms_error_deg, self.hardware_tuned.rms_error_deg)


def budgets(a: FrontOnLoops, b: FrontOnLoops, loop: str) -> list[tuple[str, float]]:
    """The common ``hf_power`` budgets of fronts ``a`` and ``b`` on ``loop`` (module
    docstring); empty when either front has no finite point there."""
    (lo_a, hi_a), (lo_b, hi_b) = a.match_range(loop), b.match_range(loop)
    if math.isnan(lo_a) or math.isnan(lo_b):
        return []
    tight, top = max(lo_a, lo_b), min(hi_a, hi_b)
    out = [("tightest common", tight)]
    if top > tight:
        mid = math.sqrt(tight * top) if tight > 0.0 else 0.5 * (tight + top)
        out.append(("middle", mid))
    return [*out, ("no budget", math.inf)]


def match(a: FrontOnLoops, b: FrontOnLoops) -> tuple[Matched, ...]:
    """Hardware-tuned front ``a`` and ideal-tuned front ``b`` at every budget of each loop."""
    return tuple(
        Matched(loop, kind, x, a.best_within(loop, x), b.best_within(loop, x))
        for loop in LOOPS
        for kind, x in budgets(a, b, loop)
    )


@dataclass(frozen=True)
class TransferRow:
    """A controller's hardware-tuned front and its ideal twin's, both on both loops."""

    controller: str
    hardware_front: FrontOnLoops | None
    ideal_front: FrontOnLoops | None
    matched: tuple[Matched, ...] = ()
    note: str = ""  # why the ideal-tuned front is missing

    def at(self, loop: str, kind: str) -> Matched | None:
        """The comparison on ``loop`` at the budget of ``kind`` (None if there is none)."""
        return next((m for m in self.matched if m.loop == loop and m.kind == kind), None)

    def headline(self) -> Matched | None:
        """The comparison the statement gives: hardware model, middle budget (else the
        tightest common one)."""
        return self.at("hardware", "middle") or self.at("hardware", "tightest common")


@dataclass(frozen=True)
class TransferGap:
    """The transfer gap of every re-simulated controller (report order)."""

    aggregate: str
    n_scenarios: int
    rows: dict[str, TransferRow]
    twin: Path | None  # the ideal twin's results directory, if it was read
    notes: tuple[str, ...]

    def statement(self, controller: str) -> str:
        """One line on the two fronts at matched hf_power on the hardware model."""
        r = self.rows[controller]
        name, agg = label(controller), self.aggregate
        hw = r.hardware_front
        if hw is None:
            return f"{name}: no feasible front to simulate."
        if r.ideal_front is None:
            best = {loop: hw.best_within(loop, math.inf) for loop in LOOPS}
            return (
                f"{name}: its front (tuned on the hardware model, {len(hw.trials)} points) "
                f"reaches {_rms(best['hardware'])} RMS at best on the hardware model and "
                f"{_rms(best['ideal'])} on the ideal loop ({agg}); no ideal-tuned front to "
                f"compare ({r.note})."
            )
        m = r.headline()
        if m is None:
            return f"{name}: no point of the two fronts stays finite on the hardware model."
        k = m.ratio
        how = (
            f"the hardware-tuned front tracks {times(k)} better"
            if k >= 1.05
            else f"the ideal-tuned front tracks {times(1.0 / k)} better"
            if 0.0 < k <= 1 / 1.05
            else "both fronts track alike"
            if math.isfinite(k)
            else "no comparison"
        )
        out = (
            f"{name} at hf_power ≤ {fmt(m.budget, 'V^2')} ({m.kind} budget) on the hardware "
            f"model: {how} ({_rms(m.hardware_tuned)} against the ideal twin's "
            f"{_rms(m.ideal_tuned)} RMS, {agg})"
        )
        ideal = r.at("ideal", m.kind)
        if ideal is not None:
            out += (
                f"; on the ideal loop at hf_power ≤ {fmt(ideal.budget, 'V^2')}: "
                f"{_rms(ideal.hardware_tuned)} against {_rms(ideal.ideal_tuned)}"
            )
        return out + "."


def _ratio(a: float, b: float) -> float:
    if not (math.isfinite(b) and b > 0.0) or math.isnan(a):
        return math.nan
    return a / b


def _rms(p: BestPoint | None) -> str:
    return "—" if p is None else fmt(p.rms_error_deg, "deg")


def front_trials(res: Results, controller: str) -> list[int]:
    """Trial numbers of ``controller``'s feasible Pareto front in ``res`` (as the report's)."""
    rows = res.controller_trials(controller)
    t = rows[rows["state"] != BASELINE_STATE] if len(rows) else rows
    if t.empty:
        return []
    fr = pareto.front(t, list(res.study.objectives.names))
    return [int(n) for n in fr["trial"]]


def simulate_front(
    res: Results, controller: str, trials: list[int], study: Study, scen: ScenarioSet
) -> tuple[np.ndarray, np.ndarray]:
    """Trials ``trials`` of ``controller`` in ``res`` (each behind its trial's governor) on
    ``study``'s loop over ``scen``, in one batch: aggregates (n, M) over the scenarios its
    objectives count (:func:`ehstune.analysis.flowbudget.counted`) and diverged counts (n,)."""
    gains = [trial_gains(res, controller, n)[1] for n in trials]
    govs = [trial_row_governor(res, controller, n) for n in trials]
    b = run_batch(
        study.plant, gains, scen, study.simulation, study.reference, sensors=study.sensors,
        hf_cutoff_hz=study.objectives.hf_cutoff_hz, governor=govs,
    )  # fmt: skip
    spec, keep = study.objectives.aggregate, counted(study, scen)  # the objective's scenarios
    m = b.metrics if keep is None else b.metrics[:, keep]
    agg = np.array([aggregate(m[k].T, spec) for k in range(len(trials))], dtype=float)
    return agg.reshape(len(trials), len(METRIC_NAMES)), b.diverged.sum(axis=1)


def front_on_loops(
    res: Results, controller: str, loops: Mapping[str, tuple[Study, ScenarioSet]]
) -> FrontOnLoops | None:
    """``controller``'s front in ``res`` re-simulated on every loop of ``loops`` (None when
    the front is empty)."""
    trials = front_trials(res, controller)
    if not trials:
        return None
    sims = {k: simulate_front(res, controller, trials, st, sc) for k, (st, sc) in loops.items()}
    return FrontOnLoops(
        tuple(trials), {k: v[0] for k, v in sims.items()}, {k: v[1] for k, v in sims.items()}
    )


def _twin(res: Results, ideal_scen: ScenarioSet) -> tuple[Results | None, str]:
    """The ideal twin's results, or None and why not."""
    p = res.path / IDEAL_DIR
    if not (p / "study.json").is_file():
        return None, (
            "no ideal twin in the results: tune with [report] transfer = true to get one"
            if res.study.report.transfer is False
            else "no ideal twin in the results: re-run `ehstune tune` to tune it"
        )
    try:
        twin = load_results(p)
    except EhstuneError as err:
        return None, f"the ideal twin's results cannot be read: {err}"
    if twin.scenarios.digest() != ideal_scen.digest():
        return None, "the ideal twin was tuned on other scenarios than this study's"
    return twin, ""


def transfer_gap(res: Results, controllers: list[str]) -> TransferGap:
    """Both fronts of each of ``controllers`` (the re-simulated ones, report order) on both
    loops, and their comparison at matched ``hf_power``."""
    st = res.study
    loops = {
        "hardware": (st, res.scenarios),
        "ideal": (st.without_effects(), res.scenarios.without_effects()),
    }
    twin, why = _twin(res, loops["ideal"][1])
    rows = {}
    for c in controllers:
        hw = front_on_loops(res, c, loops)
        ideal, note = None, why
        if twin is not None:
            try:
                ideal = front_on_loops(twin, c, loops)
            except EhstuneError as err:
                note = f"the ideal twin's front cannot be simulated: {err}"
            if ideal is None and not note:
                note = "the ideal twin has no feasible front"
        matched = match(hw, ideal) if hw is not None and ideal is not None else ()
        rows[c] = TransferRow(c, hw, ideal, matched, note if ideal is None else "")
    notes = (why,) if why else ()
    return TransferGap(
        st.objectives.aggregate, len(res.scenarios), rows, twin.path if twin else None, notes
    )
