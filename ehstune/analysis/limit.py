"""Physical limit of tracking (issue 7): an optimal-control lower bound on the RMS error.

:func:`solve_limit` takes one scenario and the true plant, known exactly (disturbances and
parametric errors included). It finds the valve command |u| ≤ u_max that minimises the RMS
tracking error over the metric window [t_skip, t_end]. The optimiser knows the future, so no
controller on the same plant and valve, causal or not, does better.

- Plant effects (SPEC §10, :mod:`ehstune.analysis.ocpmodel`): with ``valve_order`` 1 or 2 the
  spool x_v (and ẋ_v) are states of the problem with the kernel's valve dynamics, u is the
  bounded command and x_v drives the flows; a load-torque step is part of the plant. Each
  scenario uses its own valve bandwidth, damping and load. The valve's spool stops
  (``spool_limit``) bound x_v at every node, its rate limit bounds ẋ_v (order 2: the rate
  state at every node; order 1: ω_v·(u − x_v) at each interval's start, its largest value on
  the held interval). The measurement effects (encoder,
  noise, speed by difference, delay) do not enter: whatever a controller measures and however
  late it acts, what reaches the valve is some command sequence within ±u_max, and the bound
  is the minimum over all of them (a delayed law's commands are such a sequence too, and the
  non-causal optimiser needs no measurements). The error is on the true θ, as in the kernel.
- Transcription: multiple shooting. u is held on intervals of ``control_interval`` (default 1 ms
  = 10 controller samples). ``substeps`` RK4 steps integrate each interval (default 4, i.e.
  0.25 ms, about 0.25 rad of the 156 Hz hydraulic mode; with a dynamic valve more, until
  ω_v·h ≤ 0.5). ∫e² dt is an RK4 quadrature state. The
  cost is ∫e² dt / (t_end − t_skip) in deg², the continuous form of the kernel's sample mean.
  IPOPT (casadi's build) uses the exact Hessian. A cost below 1e-3 deg² is re-solved scaled to
  O(1). Variables are scaled (θ by the amplitude, ω by its peak, pressures by (Ps − Pr)/2, u and
  x_v by u_max, ẋ_v by u_max·ω_v). Pr ≤ P1, P2 ≤ Ps holds at every node, like the simulator's
  clamp.
- Horizon: the study's whole run [0, duration] from the simulator's initial state, with the
  cost on [t_skip, duration]. That is the controllers' own metric, so study RMS numbers compare
  directly. 10 s means 10 000 intervals, about a minute on 2 cores. ``t_end`` shortens it.
- Smoothing, because IPOPT needs derivatives. Friction −F_c·sgn(ω) becomes −F_c·tanh(ω/ε_ω),
  with ε_ω = 0.01 rad/s. That differs only while |ω| < 0.03 rad/s, about 2 ms per reversal.
  max(·, 0) under the orifice square roots becomes a 1 kPa softplus. The valve's branch on
  sgn(x_v) is smoothed over 1 mV. :func:`replay_rms_deg` replays the optimal command on the
  exact plant (kernel RK4, sgn, clamps, valve and load, the study's sample time) to measure
  the effect.
- Caveats: a 1 ms hold is a subset of the controller's 0.1 ms hold, so the number approaches
  the true limit from above as the grid is refined. ``grid_check`` halves the interval. The
  1 ms hold alone costs ~1e-5°, so a bound under ~1e-4° is zero at this resolution; judge its
  grid check by the absolute change. IPOPT's optimum is local: not a proof of global optimality.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from ..errors import ConfigError
from ..fileio import Owned, atomic_write_text, check_output, ensure_dir
from ..sim.effects import replay_command_fx
from ..sim.kernel import replay_command
from ..sim.plant import PlantParams
from ..sim.reference import Reference
from ..sim.scenarios import (
    EFFECT_NAMES,
    PAPER_CASE,
    ScenarioSet,
    Uncertainty,
    sample_scenarios,
)
from ..sim.simulation import Simulation, effect_array, scenario_array, true_plant
from ..study import Study
from .flowbudget import flow_demand, pick_scenario
from .ocpmodel import LimitGrid, guess, interval, ocp_plant, theta_d_casadi

__all__ = [
    "LIMIT_FILE", "LimitGrid", "LimitResult", "compute_limit", "solve_limit", "theta_d_casadi",
    "valve_included", "valve_text", "write_limit",
]  # fmt: skip

#: The file of a results directory that holds the limit (``docs/results-format.md``).
LIMIT_FILE = "limit.json"
SMALL_COST_DEG2 = 1e-3  # deg²: below it (RMS < 0.03°) the NLP is re-solved with the cost scaled
MAX_SCALE = 1e6  # by at most this: 1e-6 deg² (RMS 1e-3°) becomes O(1); smaller is the floor
MAX_SUBSTEPS = 64  # RK4 substeps per control interval that a fast valve may ask for


@dataclass(frozen=True)
class LimitResult:
    """A solved limit problem. Arrays: ``t`` (N+1,) s, ``theta`` (N+1,) rad, ``u`` (N,) V,
    ``spool`` (N+1,) V (x_v at the nodes; None with the ideal valve), ``spool_rate`` (N+1,)
    V/s (ẋ_v at the nodes, order 2 only). ``plant_model`` says
    which plant effects of SPEC §10 the problem includes (``OcpPlant.describe``)."""

    rms_error_deg: float
    status: str
    success: bool
    iterations: int
    solve_s: float
    build_s: float
    grid: LimitGrid
    horizon: tuple[float, float]  # s, [0, t_end] integrated
    window: tuple[float, float]  # s, cost window [t_skip on the grid, t_end]
    scenario: dict[str, Any]
    scenario_index: int | None
    t: np.ndarray = field(repr=False)
    theta: np.ndarray = field(repr=False)
    u: np.ndarray = field(repr=False)
    extra: dict[str, Any] = field(default_factory=dict)
    spool: np.ndarray | None = field(default=None, repr=False)
    spool_rate: np.ndarray | None = field(default=None, repr=False)  # ẋ_v [V/s], order 2
    plant_model: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The ``limit.json`` object (no arrays; non-finite numbers as ``None``)."""
        d: dict[str, Any] = {
            "rms_error_deg": _finite(self.rms_error_deg),
            "status": self.status,
            "success": self.success,
            "iterations": self.iterations,
            "solve_s": round(self.solve_s, 3),
            "build_s": round(self.build_s, 3),
            "horizon": list(self.horizon),
            "window": list(self.window),
            "grid": {**self.grid.describe(), "n_intervals": int(self.u.size)},
            "scenario": self.scenario,
            "scenario_index": self.scenario_index,
        }
        if self.plant_model:
            d["plant_model"] = self.plant_model
        d.update(self.extra)
        return d

    def to_record(self, study: str) -> dict[str, Any]:
        """The ``limit.json`` object: ``study`` (its name), then :meth:`to_dict`."""
        return {"study": study, **self.to_dict()}

    def to_json(self, study: str) -> str:
        """The text of ``limit.json`` (indented, newline-terminated, no NaN)."""
        return json.dumps(self.to_record(study), indent=2, allow_nan=False) + "\n"

    def save(self, path: str | Path, study: str, owned: Sequence[Owned] = ()) -> Path:
        """Write :meth:`to_json` to the file ``path`` atomically, under the output-path policy
        (:func:`ehstune.fileio.check_output`; ``owned``: the results directory whose
        ``limit.json`` this is). The directory of ``path`` is created if it is missing.
        """
        check_output(path, owned, what="limit")
        ensure_dir(Path(path).parent)
        return atomic_write_text(path, self.to_json(study))


def valve_included(limit: dict[str, Any] | None) -> bool:
    """Whether the limit of ``limit.json`` has the servo valve's dynamics in its plant."""
    pm = (limit or {}).get("plant_model")
    return isinstance(pm, dict) and bool(pm.get("valve_included"))


def valve_text(limit: dict[str, Any] | None, study_valve_order: int | None = None) -> str:
    """How the limit of ``limit.json`` models the valve, e.g. "servo valve included: order 2,
    150 Hz, ζ 0.5"; ``study_valve_order`` (the study's) flags a limit without the valve."""
    pm = (limit or {}).get("plant_model")
    if isinstance(pm, dict) and valve_included(limit):
        zeta = f", ζ {pm['valve_damping']:g}" if "valve_damping" in pm else ""
        s = f"servo valve included: order {pm.get('valve_order')}, "
        s += f"{pm.get('valve_bandwidth_hz', math.nan):g} Hz{zeta}"
    else:
        s = "ideal valve"
        if study_valve_order:
            s += f"; the study's order-{study_valve_order} valve is not in it"
            if not isinstance(pm, dict):
                s += " (limit.json predates the valve in the limit)"
    if isinstance(pm, dict) and pm.get("load_included"):
        s += f"; load step {pm.get('load_torque_Nm', math.nan):g} N·m included"
    return s


def write_limit(results_dir: str | Path, result: LimitResult, study: str) -> Path:
    """Write ``result`` as ``limit.json`` into the results directory ``results_dir``."""
    d = Path(results_dir)
    return result.save(d / LIMIT_FILE, study, (Owned(d, (LIMIT_FILE,)),))


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def solve_limit(
    plant: PlantParams,
    ref: Reference,
    scen: ScenarioSet,
    t_skip: float,
    t_end: float,
    grid: LimitGrid | None = None,
    scenario_index: int | None = None,
) -> LimitResult:
    """The minimum RMS error [deg] over [t_skip, t_end] of the single scenario ``scen``.

    The horizon is [0, t_end] from the simulator's initial state; see the module docstring.
    """
    g = grid or LimitGrid()
    if len(scen) != 1:
        raise ValueError("solve_limit takes a scenario set of exactly one scenario")
    hc = g.control_interval
    if not (math.isfinite(t_end) and t_end > 0.0):
        raise ConfigError("t_end", f"must be a finite number > 0 s (got {t_end!r})")
    if t_end / hc > 200_000:  # the interval is too short for the horizon (default or given)
        n_max = 200_000
        raise ConfigError(
            "control_interval",
            f"{hc:g} s gives {t_end / hc:.4g} intervals over the {t_end:g} s horizon "
            f"(max {n_max}): use a longer control interval or a shorter t_end",
        )
    n = round(t_end / hc)
    if n < 1 or abs(n * hc - t_end) > 1e-9 * max(1.0, t_end):
        raise ConfigError("t_end", f"{t_end:g} s is not a multiple of {hc:g} s")
    k0 = math.ceil(t_skip / hc - 1e-9)
    if not 0 <= k0 < n:
        raise ConfigError("simulation.t_skip", "must lie inside the horizon")
    m = ocp_plant(plant, scen)
    n_sub = m.substeps(g)
    if n_sub > MAX_SUBSTEPS:
        raise ConfigError(
            "valve_bandwidth",
            f"{m.omega_v / (2 * math.pi):g} Hz needs {n_sub} RK4 substeps per {hc:g} s interval "
            f"(max {MAX_SUBSTEPS}); use a shorter --control-interval",
        )
    if n_sub != g.substeps:  # the valve's mode needs a finer RK4 step (ω_v·h ≤ MAX_VALVE_STEP)
        g = g.model_copy(update={"substeps": n_sub})
    t_build = time.perf_counter()
    nx, scale = m.nx, m.scale(ref, t_end)
    tk, h = hc * np.arange(n), hc / g.substeps
    sub_t = tk[None, :] + h * np.arange(g.substeps)[:, None]  # (substeps, N) substep starts
    sw = float(scen.switch_time[0])  # a substep starting before the switch uses δf before
    opdf = 1.0 + np.where(sub_t < sw, scen.delta_f_before[0], scen.delta_f_after[0])
    load = np.where(sub_t >= m.load_time, m.load_acc, 0.0)  # T_L/I from the first substep ≥ t_L
    weight = np.where(np.arange(n) >= k0, 1.0 / ((n - k0) * hc), 0.0)  # cost in deg²
    fmap = interval(m, ref, g, scale).map(n, "thread", g.threads)
    zs, us, ks = ca.MX.sym("Z", nx, n + 1), ca.MX.sym("U", 1, n), ca.MX.sym("k")
    z_next, cost = fmap(zs[:, :-1], us, tk[None, :], opdf, load, weight[None, :])
    nlp: dict[str, Any] = {"x": ca.veccat(zs, us), "f": ks * ca.sum2(cost), "p": ks}
    cons = [ca.vec(zs[:, 1:] - z_next)]  # multiple-shooting continuity
    lbg, ubg = [np.zeros(nx * n)], [np.zeros(nx * n)]
    if m.valve_order == 1 and math.isfinite(m.rate_limit):
        # ẋ_v = ω_v(u − x_v) shrinks on a held interval: bounded at its start, bounded on it
        cons.append(ca.vec(m.omega_v * (us * m.c["u_max"] - zs[4, :-1] * scale[4])))
        lbg.append(np.full(n, -m.rate_limit))
        ubg.append(np.full(n, m.rate_limit))
    nlp["g"] = ca.vertcat(*cons)
    ipopt: dict[str, Any] = {"print_level": 0, "sb": "yes", "max_iter": g.max_iter, "tol": g.tol}
    solver = ca.nlpsol("limit", "ipopt", nlp, {"print_time": False, "ipopt": ipopt})
    lbz, ubz = np.full((nx, n + 1), -np.inf), np.full((nx, n + 1), np.inf)
    lbz[2:4], ubz[2:4] = -1.0, 1.0  # Pr ≤ P ≤ Ps
    # the valve's stops bound x_v and its rate limit ẋ_v (order 2: a state) at every node;
    # the kernel's projection at the stops gives trajectories the optimiser may also choose
    if m.valve_order > 0:
        lbz[4], ubz[4] = -m.spool_limit / scale[4], m.spool_limit / scale[4]
    if m.valve_order == 2:
        lbz[5], ubz[5] = -m.rate_limit / scale[5], m.rate_limit / scale[5]
    lbz[:, 0] = ubz[:, 0] = 0.0  # θ = ω = 0, P1 = P2 = (Ps + Pr)/2, the valve at rest
    z0, u0 = guess(m, ref, hc * np.arange(n + 1), opdf[0], scale)
    bounds: dict[str, Any] = {"lbg": np.concatenate(lbg), "ubg": np.concatenate(ubg)}
    bounds["lbx"] = np.concatenate([lbz.ravel(order="F"), -np.ones(n)])
    bounds["ubx"] = np.concatenate([ubz.ravel(order="F"), np.ones(n)])
    build_s = time.perf_counter() - t_build
    t_solve = time.perf_counter()
    k_obj, x0, iters = 1.0, np.concatenate([z0.ravel(order="F"), u0]), 0
    while True:
        sol = solver(x0=x0, p=k_obj, **bounds)
        stats = solver.stats()
        iters += int(stats["iter_count"])
        cost_deg2 = max(float(sol["f"]) / k_obj, 0.0)
        # a near-zero cost sits below IPOPT's (absolute) tolerance: re-solve it scaled to O(1),
        # warm-started (IPOPT's gradient scaling already handles large costs)
        if k_obj > 1.0 or cost_deg2 >= SMALL_COST_DEG2 or not stats["success"]:
            break
        k_obj, x0 = min(1.0 / max(cost_deg2, 1e-12), MAX_SCALE), np.asarray(sol["x"]).ravel()
    solve_s = time.perf_counter() - t_solve
    xopt = np.asarray(sol["x"]).ravel()
    z = xopt[: nx * (n + 1)].reshape(n + 1, nx).T
    return LimitResult(
        rms_error_deg=math.sqrt(cost_deg2),
        status=str(stats["return_status"]),
        success=bool(stats["success"]),
        iterations=iters,
        solve_s=solve_s,
        build_s=build_s,
        grid=g,
        horizon=(0.0, n * hc),
        window=(k0 * hc, n * hc),
        scenario=scen.record(0),
        scenario_index=scenario_index,
        t=hc * np.arange(n + 1),
        theta=z[0] * scale[0],
        u=xopt[nx * (n + 1) :] * plant.u_max,
        spool=z[4] * scale[4] if m.valve_order > 0 else None,
        spool_rate=z[5] * scale[5] if m.valve_order == 2 else None,
        plant_model=m.describe(),
    )


def replay_rms_deg(
    res: LimitResult, plant: PlantParams, ref: Reference, scen: ScenarioSet, sim: Simulation
) -> float:
    """RMS error [deg] of the optimal command replayed open loop on the exact simulated plant.

    Uses the kernel's own lane steps (true sgn friction, exact orifice law, pressure clamps) at
    ``sim.sample_time`` over ``res.horizon`` and the kernel's sample-mean metric from t_skip.
    With a dynamic valve or a load step, the kernel's steps with those effects
    (:func:`ehstune.sim.effects.replay_command_fx`, ``sim.substeps`` RK4 steps per sample).
    """
    n_steps = round(res.horizon[1] / sim.sample_time)
    k_skip = math.ceil(sim.t_skip / sim.sample_time - 1e-9)
    tp, _ = true_plant(plant, scen)
    u, hc = np.ascontiguousarray(res.u), res.grid.control_interval
    if plant.valve_order == 0 and not np.any(scen.effect("load_torque") != 0.0):
        ms = replay_command(
            plant.to_array(), tp[0], scenario_array(scen)[0], u, hc, ref.params(),
            sim.sample_time, n_steps, k_skip,
        )  # fmt: skip
    else:
        ms = replay_command_fx(
            plant.to_array(), tp[0], scenario_array(scen)[0], effect_array(scen, plant)[0],
            plant.valve_order, u, hc, ref.params(), sim.sample_time,
            sim.substeps, n_steps, k_skip,
        )  # fmt: skip
    return math.degrees(math.sqrt(ms))


def resolve_scenario(study: Study, which: str | None) -> tuple[ScenarioSet, int | None]:
    """One scenario of ``study``: an index of its set, ``"paper"`` or None (the worst δ_f).

    Returns the one-scenario set and its index in the study's set (None if not in it). The
    paper's case takes the study's deployment factors the way a ``[[uncertainty.fixed]]``
    entry does (the low end of each ``[uncertainty]`` value).
    """
    full = study.scenario_set()
    if which == "paper":
        u = study.uncertainty
        paper = Uncertainty(
            scenarios=0, fixed=[PAPER_CASE], **{n: getattr(u, n) for n in EFFECT_NAMES}
        )
        one = sample_scenarios(paper, 0, study.sensors.delay_samples)
        hit = np.all(np.isclose(scenario_array(full), scenario_array(one)[0]), axis=1)
        hit &= np.all(np.isclose(full.fx, one.fx[0]), axis=1)
        hit &= ~full.relative.any(axis=1)
        return one, (int(np.argmax(hit)) if hit.any() else None)
    if which is None:
        i = pick_scenario(study.plant, study.reference, full, study.simulation.duration)
    else:
        try:
            i = int(which)
        except ValueError:
            raise ConfigError("scenario", f"expected an index or 'paper', got {which!r}") from None
        if not 0 <= i < len(full):
            raise ConfigError("scenario", f"index {i} outside the set of {len(full)} scenarios")
    return full.subset([i]), i


def excluded_effects(study: Study, scen: ScenarioSet) -> list[str]:
    """The study's measurement effects (SPEC §10) that are on and that the limit leaves out."""
    s = study.sensors
    out = [n for n in ("encoder_resolution", "theta_noise", "omega_noise", "pressure_noise")
           if getattr(s, n) > 0.0]  # fmt: skip
    if s.speed == "difference":
        out.append("speed = difference")
    if np.any(scen.effect("delay_samples") > 0.0):
        out.append("delay_samples")
    return out


def compute_limit(
    study: Study,
    scenario: str | None = None,
    grid: LimitGrid | None = None,
    t_end: float | None = None,
    check_grid: bool = False,
    ideal_valve: bool = False,
) -> LimitResult:
    """The limit of one scenario of ``study`` with its diagnostics (see :func:`solve_limit`).

    ``scenario``: an index of the study's set, ``"paper"`` or None (largest flow demand);
    ``t_end`` defaults to the study's duration; ``ideal_valve`` solves with x_v = u whatever
    the study's ``valve_order`` (to see what the valve costs). ``extra`` holds the flow
    balance, the replay on the exact plant, the measurement effects left out and, with
    ``check_grid``, the bound on the refined grid.
    """
    g = grid or LimitGrid()
    one, idx = resolve_scenario(study, scenario)
    sim, ref, plant = study.simulation, study.reference, study.plant
    if ideal_valve and plant.valve_order != 0:
        plant = plant.model_copy(update={"valve_order": 0})
    end = sim.duration if t_end is None else t_end
    res = solve_limit(plant, ref, one, sim.t_skip, end, g, idx)
    extra: dict[str, Any] = {
        "flow_demand": flow_demand(plant, ref, one, 0, end),
        "replay_rms_error_deg": _finite(replay_rms_deg(res, plant, ref, one, sim)),
        "metric": "sqrt(∫e² dt / window length) in degrees, e = theta - theta_d",
        "measurement_effects_excluded": excluded_effects(study, one),
    }
    sw, (a, b) = float(one.switch_time[0]), res.window
    if a < sw < b:  # the bound on each side of the δf switch (RMS over the 1 ms nodes)
        err = np.degrees(res.theta - ref.evaluate(res.t)[0])
        extra["rms_error_deg_by_phase"] = {
            f"[{lo:g}, {hi:g}) s": float(np.sqrt(np.mean(err[(res.t >= lo) & (res.t < hi)] ** 2)))
            for lo, hi in ((a, sw), (sw, b))
        }
    if check_grid:
        fine = solve_limit(plant, ref, one, sim.t_skip, end, g.refined(), idx)
        extra["grid_check"] = {
            "control_interval_s": fine.grid.control_interval,
            "rms_error_deg": _finite(fine.rms_error_deg),
            "status": fine.status,
            "solve_s": round(fine.solve_s, 3),
            "absolute_change_deg": abs(fine.rms_error_deg - res.rms_error_deg),
            "relative_change": _finite(
                abs(fine.rms_error_deg - res.rms_error_deg) / max(res.rms_error_deg, 1e-300)
            ),
        }
    return replace(res, extra=extra)
