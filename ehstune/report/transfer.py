"""The transfer gap of a study with deployment effects (SPEC §10): ideal loop against hardware.

For each controller two gain sets are simulated on both loops, over the study's scenarios
(common random numbers; the ideal loop is :meth:`Study.without_effects` on
:meth:`ScenarioSet.without_effects`, so leakage, friction and Δf are the same):

- the recommended point (tuned on the hardware model, the study itself);
- the ideal twin's recommended point (the same study tuned with every effect off, stored in
  ``<results>/ideal/`` by ``ehstune tune``; same decision rule).

The transfer loss of a controller is ``X = RMS_hw(ideal-tuned) / RMS_ideal(ideal-tuned)``:
how much worse its ideal-tuned gains track on the hardware model than the ideal loop
promised; ``RMS_hw(ideal-tuned) / RMS_hw(hardware-tuned)`` is what tuning on the hardware
model buys back. RMS is the study's aggregate of ``rms_error_deg`` over its scenarios.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..controllers import Gains
from ..errors import EhstuneError
from ..sim.governor import Governor
from ..sim.metrics import METRIC_NAMES, aggregate
from ..sim.scenarios import ScenarioSet
from ..study import Study
from ..tune.recommended import trial_gains, trial_row_governor
from ..tune.results import IDEAL_DIR, Results, load_results
from .fmt import fmt, times
from .resim import Resimulation, simulate_set
from .style import label

#: The metric the transfer loss is stated in.
LOSS_METRIC = "rms_error_deg"


@dataclass(frozen=True)
class LoopMetrics:
    """One gain set on one loop: aggregate metrics (METRIC_NAMES; +inf when a scenario
    diverged) and the number of diverged scenarios."""

    metrics: dict[str, float]
    diverged: int


@dataclass(frozen=True)
class TransferPoint:
    """One gain set (``trial`` of its study) on the ideal loop and on the hardware model."""

    trial: int
    gains: dict[str, float]
    ideal: LoopMetrics
    hardware: LoopMetrics

    @property
    def loss(self) -> float:
        """RMS on the hardware model / RMS on the ideal loop (NaN when undefined)."""
        return _ratio(self.hardware.metrics[LOSS_METRIC], self.ideal.metrics[LOSS_METRIC])


@dataclass(frozen=True)
class TransferRow:
    """A controller's recommended point and its ideal twin's, both on both loops."""

    controller: str
    tuned_hardware: TransferPoint | None
    tuned_ideal: TransferPoint | None
    note: str = ""  # why the ideal-tuned point is missing

    @property
    def loss(self) -> float:
        """The transfer loss X of the module docstring (NaN without the ideal-tuned point)."""
        return self.tuned_ideal.loss if self.tuned_ideal is not None else math.nan

    @property
    def gap_to_hardware_tuned(self) -> float:
        """RMS_hw(ideal-tuned) / RMS_hw(hardware-tuned): what tuning on the hardware buys."""
        if self.tuned_ideal is None or self.tuned_hardware is None:
            return math.nan
        return _ratio(
            self.tuned_ideal.hardware.metrics[LOSS_METRIC],
            self.tuned_hardware.hardware.metrics[LOSS_METRIC],
        )


@dataclass(frozen=True)
class TransferGap:
    """The transfer gap of every re-simulated controller (report order)."""

    aggregate: str
    n_scenarios: int
    rows: dict[str, TransferRow]
    twin: Path | None  # the ideal twin's results directory, if it was read
    notes: tuple[str, ...]

    def statement(self, controller: str) -> str:
        """One line: "STABC tuned on the ideal loop loses 23× on the hardware model …"."""
        r = self.rows[controller]
        name, agg = label(controller), self.aggregate
        hw = r.tuned_hardware
        if r.tuned_ideal is None:
            if hw is None:
                return f"{name}: no recommended point to simulate."
            return (
                f"{name}: its recommended point (tuned on the hardware model) reaches "
                f"{_rms(hw.hardware)} RMS on the hardware model and {_rms(hw.ideal)} on the "
                f"ideal loop ({agg}); no ideal-tuned gains to compare ({r.note})."
            )
        ti = r.tuned_ideal
        x = ti.loss
        verb = f"loses {times(x)}" if x >= 1.0 else f"changes by {fmt(x)}×"
        if math.isinf(ti.hardware.metrics[LOSS_METRIC]):
            verb = f"diverges in {ti.hardware.diverged} of {self.n_scenarios} scenarios"
        out = (
            f"{name} tuned on the ideal loop {verb} on the hardware model "
            f"({_rms(ti.ideal)} → {_rms(ti.hardware)} RMS, {agg})"
        )
        if hw is not None:
            g = r.gap_to_hardware_tuned
            out += f"; gains tuned on the hardware model reach {_rms(hw.hardware)}" + (
                f" ({times(g)} better)" if math.isfinite(g) and g >= 1.05 else ""
            )
        return out + "."


def _ratio(a: float, b: float) -> float:
    if not (math.isfinite(b) and b > 0.0) or math.isnan(a):
        return math.nan
    return a / b


def _rms(m: LoopMetrics) -> str:
    return fmt(m.metrics[LOSS_METRIC], "deg")


def _loop(
    study: Study, g: Gains, scen: ScenarioSet, governor: Governor | None = None
) -> LoopMetrics:
    metrics, diverged = simulate_set(study, g, scen, governor)
    return _summary(metrics, diverged, study.objectives.aggregate)


def _summary(metrics: np.ndarray, diverged: np.ndarray, spec: str) -> LoopMetrics:
    agg = aggregate(metrics.T, spec)
    return LoopMetrics({m: float(agg[k]) for k, m in enumerate(METRIC_NAMES)}, int(diverged.sum()))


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


def transfer_gap(
    res: Results, recs: dict[str, Gains], trials: dict[str, int], resim: Resimulation | None
) -> TransferGap:
    """Both directions of the transfer gap for the controllers of ``recs`` (their
    recommended gains, trial numbers in ``trials``; ``resim`` holds them on the hardware
    model already)."""
    st = res.study
    ideal, ideal_scen = st.without_effects(), res.scenarios.without_effects()
    twin, why = _twin(res, ideal_scen)
    spec = st.objectives.aggregate
    rows = {}
    for c, g in recs.items():
        gov = trial_row_governor(res, c, trials[c])  # each point behind its trial's governor
        hw_on_hw = (
            _summary(resim.metrics[c], resim.diverged[c], spec)
            if resim is not None and c in resim.metrics
            else _loop(st, g, res.scenarios, gov)
        )
        tuned_hw = TransferPoint(trials[c], g.to_dict(), _loop(ideal, g, ideal_scen, gov), hw_on_hw)
        tuned_ideal, note = None, why
        if twin is not None:
            try:
                n, gi = trial_gains(twin, c)
            except EhstuneError as err:
                note = f"the ideal twin has no recommended point: {err}"
            else:
                gi_gov = trial_row_governor(twin, c, n)
                tuned_ideal = TransferPoint(
                    n,
                    gi.to_dict(),
                    _loop(ideal, gi, ideal_scen, gi_gov),
                    _loop(st, gi, res.scenarios, gi_gov),
                )
        rows[c] = TransferRow(c, tuned_hw, tuned_ideal, note if tuned_ideal is None else "")
    notes = (why,) if why else ()
    return TransferGap(spec, len(res.scenarios), rows, twin.path if twin else None, notes)
