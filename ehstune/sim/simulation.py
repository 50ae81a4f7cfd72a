"""Batch simulation API: pack validated configuration into kernel arrays, run, unpack.

``run_batch`` is the vectorised entry point (G gain sets × S scenarios of one controller);
``simulate`` runs a study's scenario set for one gain set and returns a printable result.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import pandas as pd
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    model_serializer,
    model_validator,
)

from ..controllers import ControllerSpec, Gains, get, law_plant
from . import kernel, lawloops
from .governor import NO_EVENTS, Governor, governor_rows, preview
from .memory import batch_bytes, check_memory
from .metrics import METRIC_NAMES, aggregate
from .phases import N_OUT, PhaseMetrics, phase_metrics, phase_table
from .plant import RELATIVE_FIELDS, PlantParams
from .reference import Reference
from .scenarios import ScenarioSet
from .sensors import Sensors

if TYPE_CHECKING:
    from ..study import Study


class Simulation(BaseModel):
    """Time grid of one closed-loop run (SPEC §2), SI units."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    duration: float = Field(10.0, gt=0.0, le=3600.0, allow_inf_nan=False)  # s
    sample_time: float = Field(1e-4, gt=0.0, allow_inf_nan=False)  # s, controller period (ZOH)
    substeps: int = Field(1, ge=1, le=64)  # RK4 steps per sample
    t_skip: float = Field(0.1, ge=0.0, allow_inf_nan=False)  # s, start of the metric window
    # False: the study's ideal loop, every SPEC §10 effect off on the same scenarios (the
    # study turns its [plant] valve and [sensors] off and strips the scenario set's factors)
    effects: bool = True

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler) -> dict[str, object]:
        """``effects = true`` is not written out, so files of earlier studies keep their bytes."""
        d: dict[str, object] = handler(self)
        if d.get("effects") is True:
            del d["effects"]
        return d

    @model_validator(mode="after")
    def _check(self) -> Simulation:
        if not self.sample_time < self.duration:
            raise ValueError("sample_time must be below duration")
        if self.n_steps > 50_000_000:
            raise ValueError("duration / sample_time exceeds 5e7 samples")
        if not self.k_skip < self.n_steps:
            raise ValueError("t_skip must leave at least one sample before duration")
        return self

    @property
    def n_steps(self) -> int:
        """Number of controller samples k = 0 … n−1."""
        return round(self.duration / self.sample_time)

    @property
    def k_skip(self) -> int:
        """First sample index inside the metric window (t_k ≥ t_skip)."""
        return math.ceil(self.t_skip / self.sample_time - 1e-9)


class BatchResult(NamedTuple):
    """Output of :func:`run_batch`.

    ``metrics``: shape (G, S, M) in the order of ``METRIC_NAMES`` (+inf when diverged);
    ``diverged``: (G, S) bool; ``traces``: (n_rec, n_samples, 9) channels of
    ``kernel.TRACE_CHANNELS`` for the requested runs, in the order given; ``phases``: one
    :class:`~ehstune.sim.phases.PhaseMetrics` per gain set (``run_batch(phases=True)``).
    """

    metrics: np.ndarray
    diverged: np.ndarray
    traces: np.ndarray
    phases: tuple[PhaseMetrics, ...] | None = None


def true_plant(plant: PlantParams, scenarios: ScenarioSet) -> tuple[np.ndarray, np.ndarray]:
    """Per-scenario true-plant columns (``kernel.TRUE_COLUMNS``, shape (S, 6)) and θ limits (S,)."""
    rel = {n: scenarios.relative[:, j] for j, n in enumerate(RELATIVE_FIELDS)}
    true_p = np.column_stack(
        [
            plant.I * (1.0 + rel["I"]),
            plant.B * (1.0 + rel["B"]),
            plant.V01 * (1.0 + rel["V0"]),
            plant.V02 * (1.0 + rel["V0"]),
            plant.kt * (1.0 + rel["kt"]),
            plant.beta * (1.0 + rel["beta"]),
        ]
    )
    # SPEC §1 says |θ| ≥ 0.9·V01/A; the chamber that empties first is the smaller one, so
    # min(V01, V02) is used (identical for the symmetric actuator of the paper).
    return true_p, 0.9 * np.minimum(true_p[:, 2], true_p[:, 3]) / plant.A


def scenario_array(scenarios: ScenarioSet) -> np.ndarray:
    """Disturbance columns (``kernel.SCEN_COLUMNS``), shape (S, 5)."""
    return np.column_stack(
        [
            scenarios.leakage_scale,
            scenarios.friction,
            scenarios.delta_f_before,
            scenarios.delta_f_after,
            scenarios.switch_time,
        ]
    ).astype(np.float64)


def effect_array(scenarios: ScenarioSet, plant: PlantParams | None = None) -> np.ndarray:
    """Deployment columns (``effects.EFFECT_COLUMNS``: ω_v = 2π·f_v, ζ, T_L, t_L, d, then
    ``plant``'s spool and rate limits, +inf when not set or without ``plant``), (S, 7)."""
    fx = scenarios.fx
    lims = (plant.valve_limits if plant is not None else None) or (math.inf, math.inf)
    # EFFECT_NAMES and EFFECT_COLUMNS start in the same order; only f_v becomes ω_v
    out = np.empty((fx.shape[0], fx.shape[1] + 2), dtype=np.float64, order="C")
    out[:, : fx.shape[1]] = fx
    out[:, 0] *= 2.0 * math.pi
    out[:, fx.shape[1] :] = lims
    return out


def loop_flags(
    plant: PlantParams, sensors: Sensors, scenarios: ScenarioSet, governor: bool = False
) -> lawloops.LoopFlags:
    """The compile-time switches for a batch: only the effects that are on get compiled in
    (``governor``: a reference governor runs in front of the law)."""
    return lawloops.LoopFlags(
        valve_order=plant.valve_order,
        sensors=sensors.active,
        noise=sensors.noise_mask,
        delay_rows=int(np.max(scenarios.effect("delay_samples"), initial=0.0)),
        load=bool(np.any(scenarios.effect("load_torque") != 0.0)),
        governor=governor,
        valve_limits=plant.valve_limits is not None,
    )


def _spec_of(gains: np.ndarray | Sequence[Gains], controller: str | None) -> ControllerSpec:
    kinds = {g.kind for g in gains} if not isinstance(gains, np.ndarray) else set()
    if len(kinds) > 1:
        raise ValueError(f"gains of one controller per batch, got {sorted(kinds)}")
    name = controller if controller is not None else next(iter(kinds), None)
    if name is None:
        raise ValueError("an array of gain rows needs controller=")
    if kinds and kinds != {name}:
        raise ValueError(f"gains are for {kinds.pop()}, not {name}")
    return get(name)


def run_batch(
    plant: PlantParams,
    gains: np.ndarray | Sequence[Gains],
    scenarios: ScenarioSet,
    sim: Simulation,
    ref: Reference,
    record: Sequence[tuple[int, int]] = (),
    decimation: int = 10,
    controller: str | None = None,
    sensors: Sensors | None = None,
    hf_cutoff_hz: float = 50.0,
    phases: bool = False,
    governor: Governor | Sequence[Governor] | None = None,
    law: PlantParams | None = None,
    on_load: Callable[[float, float], None] | None = None,
) -> BatchResult:
    """Simulate every gain set against every scenario: G·S independent closed loops.

    ``gains`` is a sequence of gain objects of one controller or an array of its kernel gain
    rows (G, len(spec.row_names)) with ``controller`` naming it; ``record`` lists (gain index,
    scenario index) pairs whose traces are kept every ``decimation`` samples. ``sensors``
    (default: exact) and the valve order of ``plant`` and the scenarios' deployment factors
    switch the effects of SPEC §10 on; ``hf_cutoff_hz`` is f_c of ``hf_power`` (SPEC §11).
    ``phases`` also splits the metrics by δ_f and load phase (a loop compiled with the extra
    accumulators; the whole-window metrics are the same bits).
    ``governor``: the reference governor of every gain row (one setting, or one per row);
    none or ``kind = "off"``: the law tracks θd.
    ``law``: the nominal plant the law and the governor are built from (default ``plant``); a
    different ``plant`` is then the true one, e.g. a lower supply pressure (decide.margins).
    ``on_load`` receives the wall and CPU time [s] of loading the compiled loop for these
    argument types (numba's cache load or compile, and numba's own start-up on its first
    call in the process) when this call had to; the loop is loaded before it runs, so the
    run itself is the rest of the call.
    """
    t_load, c_load = time.perf_counter(), time.process_time()
    sensors = Sensors() if sensors is None else sensors
    law = plant if law is None else law
    spec = _spec_of(gains, controller)
    rows = np.ascontiguousarray(
        gains if isinstance(gains, np.ndarray) else np.array([g.row() for g in gains]),
        dtype=np.float64,
    )
    n_row = len(spec.row_names)
    if rows.ndim != 2 or rows.shape[1] != n_row or rows.shape[0] == 0:
        raise ValueError(f"gains must be a non-empty (G, {n_row}) array, got shape {rows.shape}")
    if decimation < 1:
        raise ValueError("decimation must be ≥ 1")
    n_s = len(scenarios)
    n_dec = (sim.n_steps + decimation - 1) // decimation
    check_memory(
        batch_bytes(rows.shape[0], n_s, len(record), n_dec),
        f"a batch of {rows.shape[0]} gain set(s) × {n_s} scenario(s)"
        + (f" with {len(record)} trace(s) of {n_dec} samples" if record else ""),
        "batch",
    )
    true_p, lim = true_plant(plant, scenarios)
    rec = np.full(rows.shape[0] * n_s, -1, dtype=np.int64)
    for slot, (i_g, i_s) in enumerate(record):
        if not (0 <= i_g < rows.shape[0] and 0 <= i_s < n_s):
            raise ValueError(f"record index {(i_g, i_s)} is outside the batch")
        rec[i_g * n_s + i_s] = slot
    trace = np.full((len(record), n_dec if record else 0, len(kernel.TRACE_CHANNELS)), np.nan)
    out = np.empty((rows.shape[0] * n_s, kernel.N_METRIC_COLUMNS + (N_OUT if phases else 0)))
    gov_on, gov_rows = governor_rows(governor, rows.shape[0], law)
    flags = loop_flags(plant, sensors, scenarios, gov_on)._replace(phases=phases)
    fn = lawloops.loops(spec, flags).batch
    args = (
        plant.to_array(),
        law_plant(law, sim.sample_time),
        true_p,
        scenario_array(scenarios),
        effect_array(scenarios, plant),
        # a writable copy: numba types a read-only array apart, and a read-only one (a frozen
        # set's) beside a writable one (a subset's) compiled the whole batch loop twice
        np.array(scenarios.keys, dtype=np.uint64, order="C"),
        sensors.to_array(sim.sample_time, hf_cutoff_hz),
        rows,
        gov_rows,
        preview(ref, sim.duration) if gov_on else NO_EVENTS,
        ref.params(),
        sim.sample_time,
        sim.n_steps,
        sim.substeps,
        sim.k_skip,
        lim,
        rec,
        decimation,
        trace,
        out,
    )
    if on_load is not None:
        n_loaded = len(fn.overloads)
        fn.compile(tuple(fn.typeof_pyval(a) for a in args))
        if len(fn.overloads) > n_loaded:
            on_load(time.perf_counter() - t_load, time.process_time() - c_load)
    fn(*args)
    out = out.reshape(rows.shape[0], n_s, -1)
    n_metrics = kernel.METRIC_COLUMNS.index("diverged")
    ph = None
    if phases:
        fx = scenarios.effect
        cols = (scenarios.switch_time, fx("load_torque"), fx("load_time"))
        grid = (sim.n_steps, sim.k_skip, sim.sample_time)
        ph = tuple(phase_metrics(o[:, kernel.N_METRIC_COLUMNS :], *cols, *grid) for o in out)
    return BatchResult(out[:, :, :n_metrics], out[:, :, n_metrics] > 0.5, trace, ph)


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


class SimulationResult(NamedTuple):
    """One gain set over a scenario set: per-scenario metrics and their aggregate."""

    controller: str
    gains: Gains
    scenarios: ScenarioSet
    metrics: np.ndarray  # (S, M), METRIC_NAMES order
    diverged: np.ndarray  # (S,) bool
    aggregate_spec: str
    trace: np.ndarray | None = None  # (n_samples, 9) of the first scenario, if requested
    phases: PhaseMetrics | None = None  # the metrics by δ_f and load phase, if computed

    def trace_frame(self) -> pd.DataFrame:
        """The recorded trace of the first scenario, one column per ``kernel.TRACE_CHANNELS``."""
        if self.trace is None:
            raise ValueError("no trace was recorded (pass trace_first=True)")
        return trace_frame(self.trace)

    def aggregate(self) -> dict[str, float]:
        """Metric name → aggregate over the set (+inf if any scenario diverged)."""
        agg = aggregate(self.metrics.T, self.aggregate_spec)
        return {n: float(agg[j]) for j, n in enumerate(METRIC_NAMES)}

    def to_dict(self) -> dict[str, object]:
        """The SPEC §8 object; non-finite metrics become ``None``."""
        scen = []
        for i in range(len(self.scenarios)):
            rec = self.scenarios.record(i)
            rec.update({n: _finite_or_none(self.metrics[i, j]) for j, n in enumerate(METRIC_NAMES)})
            rec["diverged"] = bool(self.diverged[i])
            scen.append(rec)
        return {
            "controller": self.controller,
            "gains": self.gains.to_dict(),
            "scenarios": scen,
            "aggregate": {k: _finite_or_none(v) for k, v in self.aggregate().items()},
            **({"phases": self.phases.to_dict(self.aggregate_spec)} if self.phases else {}),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, allow_nan=False)

    def to_table(self) -> str:
        """A readable fixed-width table: one line per scenario plus the aggregate."""
        head = (
            f"{'#':>3} {'leak':>5} {'F_c':>6} {'df_bef':>7} {'df_aft':>7} {'switch':>6}  "
            f"{'rms_err°':>9} {'max_err°':>9} {'chatter V²':>11} {'hf_pow V²':>10} "
            f"{'travel V/s':>10} {'sat':>6} {'peak V':>10}"
        )
        lines = [
            f"controller {self.controller}  gains "
            + ", ".join(f"{k}={v:.6g}" for k, v in self.gains.to_dict().items()),
            head,
        ]
        for i in range(len(self.scenarios)):
            r = self.scenarios.record(i)
            sw = "-" if r["switch_time"] is None else f"{r['switch_time']:.3g}"
            m = dict(zip(METRIC_NAMES, self.metrics[i], strict=True))
            tail = "  DIVERGED" if self.diverged[i] else ""
            lines.append(
                f"{i:>3} {r['leakage_scale']:>5.2f} {r['friction']:>6.1f} "
                f"{r['delta_f_before']:>7.3f} "
                f"{r['delta_f_after']:>7.3f} {sw:>6}  {_row(m)}{tail}"
            )
        a = self.aggregate()
        lines.append(f"{self.aggregate_spec:>42}  {_row(a)}")
        if self.phases is not None:
            lines += ["", phase_table(self.phases, self.aggregate_spec)]
        return "\n".join(lines)


def _row(m: dict[str, float]) -> str:
    """The metric cells of a table row (``chattering`` next to the SPEC §11 metrics)."""
    return (
        f"{m['rms_error_deg']:>9.4g} {m['max_error_deg']:>9.4g} {m['chattering']:>11.4g} "
        f"{m['hf_power']:>10.4g} {m['travel']:>10.4g} {m['saturation']:>6.3f} "
        f"{m['peak_command_V']:>10.4g}"
    )


def trace_frame(trace: np.ndarray) -> pd.DataFrame:
    """A (n_samples, 9) trace as a DataFrame of ``kernel.TRACE_CHANNELS`` (SI units)."""
    return pd.DataFrame(trace, columns=list(kernel.TRACE_CHANNELS)).dropna(subset=["t"])


def simulate_study(
    study: Study,
    controller: str,
    gains: Gains,
    trace_first: bool = False,
    decimation: int = 10,
    scenarios: ScenarioSet | None = None,
    phases: bool = True,
    governor: Governor | None = None,
) -> SimulationResult:
    """Simulate ``gains`` of ``controller`` over the study's scenario set (or ``scenarios``,
    e.g. the set stored with the study's results).

    With ``trace_first`` the first scenario's trace is kept every ``decimation`` samples;
    ``phases`` adds the metrics by δ_f and load phase (:mod:`ehstune.sim.phases`).
    ``governor`` replaces the study's ``[governor]`` (e.g. a trial's tuned parameters).
    """
    if gains.kind != controller:
        raise ValueError(f"gains are for {gains.kind}, not {controller}")
    scen = study.scenario_set() if scenarios is None else scenarios
    res = run_batch(
        study.plant,
        [gains],
        scen,
        study.simulation,
        study.reference,
        record=[(0, 0)] if trace_first else (),
        decimation=decimation,
        sensors=study.sensors,
        hf_cutoff_hz=study.objectives.hf_cutoff_hz,
        phases=phases,
        governor=study.governor if governor is None else governor,
    )
    return SimulationResult(
        controller,
        gains,
        scen,
        res.metrics[0],
        res.diverged[0],
        study.objectives.aggregate,
        res.traces[0] if trace_first else None,
        res.phases[0] if res.phases else None,
    )
