"""A scalar closed-loop recorder: one run of the simulator's loop, every sample kept.

It is the batch kernel's loop for a single (gain set, scenario) pair, built from the same
lane steps (:mod:`ehstune.sim.kernel`) and the same per-controller ``control`` step
(:mod:`ehstune.sim.lawloops`) in the same order, so its metrics equal ``run_batch``'s. It
records what a deployed controller sees (the measurements, SPEC §10) and does at each
sample, which is what :mod:`ehstune.deploy.verify` feeds to the exported C code and to the
Python runtime.
"""

from __future__ import annotations

import math

import numpy as np

from ..controllers import Gains, get, law_plant
from . import kernel, lawloops
from .governor import NO_EVENTS, Governor, governor_rows, preview
from .metrics import METRIC_NAMES
from .plant import PlantParams
from .reference import Reference
from .scenarios import ScenarioSet
from .sensors import Sensors
from .simulation import Simulation, effect_array, loop_flags, scenario_array, true_plant


def record_columns(controller: str) -> tuple[str, ...]:
    """Columns of a recorded trace of ``controller``: :data:`kernel.RECORD_BASE` (θ, ω, P1,
    P2 as the law read them, SPEC §10), the controller's state used at t_k, then
    :data:`kernel.RECORD_PLANT` (SI units)."""
    return (*kernel.RECORD_BASE, *get(controller).state_names, *kernel.RECORD_PLANT)


def record_closed_loop(
    plant: PlantParams,
    gains: Gains,
    scenarios: ScenarioSet,
    index: int,
    sim: Simulation,
    ref: Reference,
    n_samples: int | None = None,
    sensors: Sensors | None = None,
    hf_cutoff_hz: float = 50.0,
    governor: Governor | None = None,
) -> tuple[np.ndarray, bool]:
    """Run scenario ``index`` with ``gains`` for ``n_samples`` samples (default: the whole grid),
    with the deployment effects of ``plant``, ``sensors`` and the scenario (SPEC §10) and
    the reference ``governor`` in front of the law (none: the law tracks θd).

    Returns the trace, shape (n, len(record_columns)), and whether the run diverged (then n
    is the number of samples before the divergence was detected, the last included).
    """
    n = sim.n_steps if n_samples is None else min(int(n_samples), sim.n_steps)
    if n < 1:
        raise ValueError("n_samples must be >= 1")
    one = scenarios.subset([index])
    tp, lim = true_plant(plant, one)
    out = np.full((n, len(record_columns(gains.kind))), np.nan)
    sensors = Sensors() if sensors is None else sensors
    gov_on, gov_rows = governor_rows(governor, 1, plant)
    done = lawloops.loops(gains.spec, loop_flags(plant, sensors, one, gov_on)).record(
        plant.to_array(),
        law_plant(plant, sim.sample_time),
        np.ascontiguousarray(tp[0]),
        np.ascontiguousarray(scenario_array(one)[0]),
        np.ascontiguousarray(effect_array(one, plant)[0]),
        one.keys[0],
        sensors.to_array(sim.sample_time, hf_cutoff_hz),
        np.ascontiguousarray(gains.row(), dtype=np.float64),
        gov_rows[0],
        preview(ref, sim.duration) if gov_on else NO_EVENTS,
        ref.params(),
        sim.sample_time,
        n,
        sim.substeps,
        float(lim[0]),
        out,
    )
    return out[: abs(done)], done < 0


def trace_metrics(
    trace: np.ndarray,
    sim: Simulation,
    u_max: float,
    hf_cutoff_hz: float = 50.0,
    mask: np.ndarray | None = None,
) -> dict[str, float]:
    """The SPEC §4 and §11 metrics of a full-length recorded trace, as the kernel
    accumulates them (error on the true θ, increments of the acting command).

    ``mask`` (n_steps,) bool restricts them to the samples it selects inside the metric
    window (a phase, :mod:`ehstune.sim.phases`); the means are over those samples, NaN when
    there are none. The filters and increments still run over every sample."""
    if trace.shape[0] != sim.n_steps:
        raise ValueError("metrics need the whole time grid (n_samples = sim.n_steps)")
    sel = np.zeros(sim.n_steps, dtype=bool)
    sel[sim.k_skip :] = True
    if mask is not None:
        sel &= np.asarray(mask, dtype=bool)
    n_p = len(kernel.RECORD_PLANT)
    col = {n: trace.shape[1] - n_p + j for j, n in enumerate(kernel.RECORD_PLANT)}
    e = trace[:, col["theta_true"]] - trace[:, kernel.RECORD_BASE.index("theta_d")]
    u = trace[:, col["u_act"]]
    uc = trace[:, kernel.R_UCMD]
    du = np.diff(u, prepend=0.0)
    a = 1.0 / (1.0 + 2.0 * math.pi * hf_cutoff_hz * sim.sample_time)
    y = np.zeros_like(u)
    for k in range(1, u.size):  # y_0 = 0 (SPEC §11)
        y[k] = a * (y[k - 1] + du[k])
    dx = np.abs(np.diff(trace[:, col["x_v"]], prepend=0.0))
    n_m = int(np.count_nonzero(sel)) if mask is not None else max(sim.n_steps - sim.k_skip, 1)
    if n_m == 0:
        return dict.fromkeys(METRIC_NAMES, math.nan)
    return {
        "rms_error_deg": math.degrees(math.sqrt(float(np.sum(e[sel] ** 2)) / n_m)),
        "max_error_deg": math.degrees(float(np.max(np.abs(e[sel]), initial=0.0))),
        "chattering": float(np.sum(du[sel] ** 2)) / n_m,
        "saturation": float(np.count_nonzero(np.abs(uc[sel]) > u_max)) / n_m,
        "peak_command_V": float(np.max(np.abs(uc[sel]), initial=0.0)),
        "hf_power": float(np.sum(y[sel] ** 2)) / n_m,
        "travel": float(np.sum(dx[sel])) / (n_m * sim.sample_time),
    }
