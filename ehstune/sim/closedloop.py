"""A scalar closed-loop recorder: one run of the simulator's loop, every sample kept.

It is the loop of ``kernel._batch`` for a single (gain set, scenario) pair, built from the same
pieces (:func:`ehstune.sim.kernel.rk4_step`, :func:`ehstune.controllers.control_law`,
:func:`ehstune.sim.reference.reference_sine`) in the same order, so its metrics equal
``run_batch``'s. It records what a deployed controller sees and does at each sample, which
is what :mod:`ehstune.deploy.verify` feeds to the exported C code and to the Python runtime.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from ..controllers import Gains, control_law, g_floor
from .kernel import rk4_step
from .plant import PlantParams, sgn
from .reference import Reference, reference_sine
from .scenarios import ScenarioSet
from .simulation import Simulation, scenario_array, true_plant

#: Columns of a recorded closed-loop trace (SI units): time, measurements (θ, ω, P1, P2) at
#: t_k, reference and its three derivatives, integrator state v used at t_k, u_cmd and the
#: applied command u.
RECORD_COLUMNS: tuple[str, ...] = (
    "t",
    "theta",
    "omega",
    "p1",
    "p2",
    "theta_d",
    "theta_d1",
    "theta_d2",
    "theta_d3",
    "v",
    "u_cmd",
    "u",
)


@nb.njit(cache=True)
def _record(
    nom: np.ndarray,
    gmin: float,
    tp: np.ndarray,
    sc: np.ndarray,
    g: np.ndarray,
    amp: float,
    w: float,
    ts: float,
    n_steps: int,
    substeps: int,
    lim: float,
    out: np.ndarray,
) -> int:
    A, I_n, B_n, V01n, V02n = nom[0], nom[1], nom[2], nom[3], nom[4]
    Ps, Pr, kt_n, beta_n = nom[5], nom[6], nom[7], nom[8]
    c1, c2, c3, umax = nom[9], nom[10], nom[11], nom[12]
    pm = 0.5 * (Ps + Pr)
    h = ts / substeps
    th, om, p1, p2, v = 0.0, 0.0, pm, pm, 0.0
    for k in range(n_steps):
        t = k * ts
        thd, thd1, thd2, thd3 = reference_sine(t, amp, w)
        uc, _s1, s2 = control_law(
            th, om, p1, p2, thd, thd1, thd2, thd3, v,
            g[0], g[1], g[2], g[3], g[5], g[6], g[7], g[8],
            A, I_n, B_n, V01n, V02n, Ps, Pr, kt_n, beta_n, gmin,
        )  # fmt: skip
        ua = min(max(uc, -umax), umax)
        row = out[k]
        row[0], row[1], row[2], row[3], row[4] = t, th, om, p1, p2
        row[5], row[6], row[7], row[8] = thd, thd1, thd2, thd3
        row[9], row[10], row[11] = v, uc, ua
        v = v - g[4] * sgn(s2) * ts
        opdf = 1.0 + (sc[2] if t < sc[4] else sc[3])
        for _ in range(substeps):
            th, om, p1, p2 = rk4_step(
                th, om, p1, p2, h, ua, ua, ua, opdf, sc[0], sc[1],
                A, tp[0], tp[1], tp[2], tp[3], Ps, Pr, tp[4], tp[5], c1, c2, c3,
            )  # fmt: skip
        x = th + om + p1 + p2
        if (not (x - x == 0.0)) or abs(th) >= lim:
            return -(k + 1)  # diverged during the step after sample k
    return n_steps


def record_closed_loop(
    plant: PlantParams,
    gains: Gains,
    scenarios: ScenarioSet,
    index: int,
    sim: Simulation,
    ref: Reference,
    n_samples: int | None = None,
) -> tuple[np.ndarray, bool]:
    """Run scenario ``index`` with ``gains`` for ``n_samples`` samples (default: the whole grid).

    Returns the trace, shape (n, 12) in :data:`RECORD_COLUMNS`, and whether the run diverged
    (then n is the number of samples before the divergence was detected, the last included).
    """
    n = sim.n_steps if n_samples is None else min(int(n_samples), sim.n_steps)
    if n < 1:
        raise ValueError("n_samples must be >= 1")
    one = scenarios.subset([index])
    tp, lim = true_plant(plant, one)
    out = np.full((n, len(RECORD_COLUMNS)), np.nan)
    done = _record(
        plant.to_array(),
        g_floor(plant),
        np.ascontiguousarray(tp[0]),
        np.ascontiguousarray(scenario_array(one)[0]),
        np.ascontiguousarray(gains.to_row(), dtype=np.float64),
        ref.amplitude,
        ref.frequency,
        sim.sample_time,
        n,
        sim.substeps,
        float(lim[0]),
        out,
    )
    return out[: abs(done)], done < 0


def trace_metrics(trace: np.ndarray, sim: Simulation, u_max: float) -> dict[str, float]:
    """The SPEC §4 metrics of a full-length recorded trace, as the kernel accumulates them."""
    if trace.shape[0] != sim.n_steps:
        raise ValueError("metrics need the whole time grid (n_samples = sim.n_steps)")
    k0 = sim.k_skip
    e = trace[:, 1] - trace[:, 5]
    u = trace[:, 11]
    uc = trace[:, 10]
    du = np.diff(u, prepend=0.0)
    n_m = max(sim.n_steps - k0, 1)
    return {
        "rms_error_deg": math.degrees(math.sqrt(float(np.sum(e[k0:] ** 2)) / n_m)),
        "max_error_deg": math.degrees(float(np.max(np.abs(e[k0:]), initial=0.0))),
        "chattering": float(np.sum(du[k0:] ** 2)) / n_m,
        "saturation": float(np.count_nonzero(np.abs(uc[k0:]) > u_max)) / n_m,
        "peak_command_V": float(np.max(np.abs(uc[k0:]), initial=0.0)),
    }
