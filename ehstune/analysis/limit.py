"""Physical limit of tracking (issue 7): an optimal-control lower bound on the RMS error.

:func:`solve_limit` takes one scenario and the true plant, known exactly (disturbances and
parametric errors included). It finds the valve command |u| ≤ u_max that minimises the RMS
tracking error over the metric window [t_skip, t_end]. The optimiser knows the future, so no
controller on the same plant and valve, causal or not, does better.

- Transcription: multiple shooting. u is held on intervals of ``control_interval`` (default 1 ms
  = 10 controller samples). ``substeps`` RK4 steps integrate each interval (default 4, i.e.
  0.25 ms, about 0.25 rad of the 156 Hz hydraulic mode). ∫e² dt is an RK4 quadrature state. The
  cost is ∫e² dt / (t_end − t_skip) in deg², the continuous form of the kernel's sample mean.
  IPOPT (casadi's build) uses the exact Hessian. A cost below 1e-3 deg² is re-solved scaled to
  O(1). Variables are scaled (θ by the amplitude, ω by its peak, pressures by (Ps − Pr)/2, u by
  u_max). Pr ≤ P1, P2 ≤ Ps holds at every node, like the simulator's clamp.
- Horizon: the study's whole run [0, duration] from the simulator's initial state, with the
  cost on [t_skip, duration]. That is the controllers' own metric, so study RMS numbers compare
  directly. 10 s means 10 000 intervals, about a minute on 2 cores. ``t_end`` shortens it.
- Smoothing, because IPOPT needs derivatives. Friction −F_c·sgn(ω) becomes −F_c·tanh(ω/ε_ω),
  with ε_ω = 0.01 rad/s. That differs only while |ω| < 0.03 rad/s, about 2 ms per reversal.
  max(·, 0) under the orifice square roots becomes a 1 kPa softplus. The valve's branch on
  sgn(u) is smoothed over 1 mV. :func:`replay_rms_deg` replays the optimal command on the exact
  plant (kernel RK4, sgn, clamps, the study's sample time) to measure the effect.
- Caveats: a 1 ms hold is a subset of the controller's 0.1 ms hold, so the number approaches
  the true limit from above as the grid is refined. ``grid_check`` halves the interval. The
  1 ms hold alone costs ~1e-5°, so a bound under ~1e-4° is zero at this resolution; judge its
  grid check by the absolute change. IPOPT's optimum is local: not a proof of global optimality.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..errors import ConfigError
from ..fileio import atomic_write_text, ensure_dir
from ..sim.kernel import TRUE_COLUMNS, replay_command
from ..sim.plant import PlantParams
from ..sim.reference import (
    ChirpReference,
    MultisineReference,
    Reference,
    ReferenceModel,
    SineReference,
    TrapezoidReference,
)
from ..sim.scenarios import PAPER_CASE, ScenarioSet, Uncertainty, sample_scenarios
from ..sim.simulation import Simulation, scenario_array, true_plant
from ..study import Study
from .flowbudget import flow_demand, pick_scenario

#: The file of a results directory that holds the limit (``docs/results-format.md``).
LIMIT_FILE = "limit.json"
SMALL_COST_DEG2 = 1e-3  # deg²: below it (RMS < 0.03°) the NLP is re-solved with the cost scaled
MAX_SCALE = 1e6  # by at most this: 1e-6 deg² (RMS 1e-3°) becomes O(1); smaller is the floor


class LimitGrid(BaseModel):
    """Discretisation and smoothing of the optimal-control problem (SI units)."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    control_interval: float = Field(1e-3, gt=0.0, le=0.1, allow_inf_nan=False)  # s
    substeps: int = Field(4, ge=1, le=64)  # RK4 steps per control interval
    friction_width: float = Field(1e-2, gt=0.0, allow_inf_nan=False)  # rad/s, tanh(ω/ε_ω)
    pressure_width: float = Field(1e3, gt=0.0, allow_inf_nan=False)  # Pa, softplus under √
    command_width: float = Field(1e-3, gt=0.0, allow_inf_nan=False)  # V, valve branch at u = 0
    max_iter: int = Field(3000, ge=1)
    tol: float = Field(1e-8, gt=0.0)
    threads: int = Field(2, ge=1, le=64)  # casadi thread map over the intervals

    def refined(self) -> LimitGrid:
        """The same grid with half the control interval (and so half the RK4 step)."""
        return self.model_copy(update={"control_interval": 0.5 * self.control_interval})

    def describe(self) -> dict[str, Any]:
        """JSON-ready description of the transcription."""
        return {
            "transcription": "multiple shooting, IPOPT (casadi), exact Hessian",
            "control_interval_s": self.control_interval,
            "rk4_substeps": self.substeps,
            "rk4_step_s": self.control_interval / self.substeps,
            "friction": f"tanh(omega/{self.friction_width:g} rad/s)",
            "sqrt_softplus_Pa": self.pressure_width,
            "valve_branch_width_V": self.command_width,
        }


@dataclass(frozen=True)
class LimitResult:
    """A solved limit problem. Arrays: ``t`` (N+1,) s, ``theta`` (N+1,) rad, ``u`` (N,) V."""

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
        d.update(self.extra)
        return d

    def to_record(self, study: str) -> dict[str, Any]:
        """The ``limit.json`` object: ``study`` (its name), then :meth:`to_dict`."""
        return {"study": study, **self.to_dict()}

    def to_json(self, study: str) -> str:
        """The text of ``limit.json`` (indented, newline-terminated, no NaN)."""
        return json.dumps(self.to_record(study), indent=2, allow_nan=False) + "\n"

    def save(self, path: str | Path, study: str) -> Path:
        """Write :meth:`to_json` to the file ``path`` atomically (never through a symlink).

        The directory of ``path`` is created if it is missing.
        """
        ensure_dir(Path(path).parent)
        return atomic_write_text(path, self.to_json(study))


def write_limit(results_dir: str | Path, result: LimitResult, study: str) -> Path:
    """Write ``result`` as ``limit.json`` into the results directory ``results_dir``."""
    return result.save(Path(results_dir) / LIMIT_FILE, study)


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _pos(x: Any, width: float) -> Any:
    """Smooth max(x, 0): 0.5·(x + √(x² + width²))."""
    return 0.5 * (x + ca.sqrt(x * x + width * width))


def _rhs(x: Any, u: Any, opdf: Any, c: dict[str, float], g: LimitGrid) -> Any:
    """Smoothed true-plant derivative (SPEC §1) of the state x = (θ, ω, P1, P2), SI units."""
    th, om, p1, p2 = x[0], x[1], x[2], x[3]
    up = _pos(u, g.command_width)
    un = u - up
    pw = g.pressure_width
    kt, ps, pr = c["kt"], c["Ps"], c["Pr"]
    q1 = kt * (up * ca.sqrt(_pos(ps - p1, pw)) + un * ca.sqrt(_pos(p1 - pr, pw)))
    q2 = kt * (up * ca.sqrt(_pos(p2 - pr, pw)) + un * ca.sqrt(_pos(ps - p2, pw)))
    pl = p1 - p2
    q_li = c["leak"] * (c["c1"] * pl * pl + c["c2"] * p2 + c["c3"])
    v1 = c["V01"] + c["A"] * th
    v2 = c["V02"] - c["A"] * th
    disp = opdf * c["A"] * om
    dom = (c["A"] * pl - c["B"] * om) / c["I"] - c["friction"] * ca.tanh(om / g.friction_width)
    return ca.vertcat(
        om, dom, c["beta"] / v1 * (q1 - disp - q_li), c["beta"] / v2 * (disp - q2 + q_li)
    )


def _constants(plant: PlantParams, scen: ScenarioSet) -> dict[str, float]:
    """True-plant constants of the single scenario ``scen`` (relative errors applied)."""
    tp, _ = true_plant(plant, scen)
    c = {n: float(tp[0, j]) for j, n in enumerate(TRUE_COLUMNS)}
    c.update({n: float(getattr(plant, n)) for n in ("A", "Ps", "Pr", "c1", "c2", "c3")})
    c.update(leak=float(scen.leakage_scale[0]), friction=float(scen.friction[0]))
    return c


def theta_d_casadi(ref: ReferenceModel, t: Any) -> Any:
    """θd(t) [rad] of any reference kind as a CasADi expression of the symbol ``t`` [s]."""
    if isinstance(ref, SineReference):
        return ref.amplitude * ca.sin(ref.frequency * t)
    if isinstance(ref, MultisineReference):
        return sum(
            math.radians(c.amplitude_deg) * ca.sin(c.frequency * t + math.radians(c.phase_deg))
            for c in ref.components
        )
    if isinstance(ref, ChirpReference):
        return ref.amplitude * ca.sin(ref.f0 * t + 0.5 * ref.rate * t * t)
    if isinstance(ref, TrapezoidReference):  # the branches of reference._trapezoid
        a, tr, th, tc, v, per = ref.params()[1:7]
        x = t + 0.5 * tr
        s = x - per * ca.floor(x / per)
        second = s >= tr + th
        sign = ca.if_else(second, -1.0, 1.0)
        s = ca.if_else(second, s - (tr + th), s)
        m = s - 0.5 * tr
        u = (0.5 * tr - ca.fabs(m)) / tc
        corner = ca.sign(m) * (a - v * tc * u**4 * (2.5 - 3.0 * u + u * u))
        ramp = ca.if_else(u >= 1.0, v * m, corner)
        return sign * ca.if_else(s >= tr, a, ramp)
    raise TypeError(f"no CasADi form for {type(ref).__name__}")


def _interval(c: dict[str, float], ref: Reference, g: LimitGrid, scale: np.ndarray) -> ca.Function:
    """One control interval: (z, u/u_max, t0, 1+δf per substep, weight) → (z⁺, weight·∫e²)."""
    z, us, t0, wq = ca.SX.sym("z", 4), ca.SX.sym("u"), ca.SX.sym("t0"), ca.SX.sym("w")
    od = ca.SX.sym("od", g.substeps)
    off = np.array([0.0, 0.0, 0.5 * (c["Ps"] + c["Pr"]), 0.5 * (c["Ps"] + c["Pr"])])
    x, u, h = scale * z + off, us * c["u_max"], g.control_interval / g.substeps
    deg = 180.0 / math.pi
    q = 0.0
    for j in range(g.substeps):
        t = t0 + j * h

        def f(xx: Any, jj: int = j) -> Any:
            return _rhs(xx, u, od[jj], c, g)

        def e2(xx: Any, tt: Any) -> Any:
            e = (xx[0] - theta_d_casadi(ref, tt)) * deg
            return e * e

        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        q = q + h / 6.0 * (
            e2(x, t)
            + 2.0 * e2(x + 0.5 * h * k1, t + 0.5 * h)
            + 2.0 * e2(x + 0.5 * h * k2, t + 0.5 * h)
            + e2(x + h * k3, t + h)
        )
        x = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return ca.Function("interval", [z, us, t0, od, wq], [(x - off) / scale, wq * q])


def _guess(
    c: dict[str, float], ref: Reference, t: np.ndarray, opdf: np.ndarray, scale: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Initial guess from the reference's inverse dynamics: scaled states (4, N+1), u (N,)."""
    thd, om, acc, _ = ref.evaluate(t)
    pl = (c["I"] * acc + c["B"] * om + c["I"] * c["friction"] * np.sign(om)) / c["A"]
    half = 0.5 * (c["Ps"] - c["Pr"])
    z = np.vstack([thd / scale[0], om / scale[1], pl / (2 * half), -pl / (2 * half)])
    z[2:] = np.clip(z[2:], -0.9, 0.9)
    u = opdf * c["A"] * om[:-1] / (c["kt"] * math.sqrt(half))
    return z, np.clip(u / c["u_max"], -1.0, 1.0)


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
    if t_end / hc > 200_000:
        n_max = 200_000
        raise ConfigError(
            "t_end", f"{t_end:g} s is {t_end / hc:.4g} intervals of {hc:g} s (max {n_max})"
        )
    n = round(t_end / hc)
    if n < 1 or abs(n * hc - t_end) > 1e-9 * max(1.0, t_end):
        raise ConfigError("t_end", f"{t_end:g} s is not a multiple of {hc:g} s")
    k0 = math.ceil(t_skip / hc - 1e-9)
    if not 0 <= k0 < n:
        raise ConfigError("simulation.t_skip", "must lie inside the horizon")
    t_build = time.perf_counter()
    c = {**_constants(plant, scen), "u_max": plant.u_max}
    half = 0.5 * (plant.Ps - plant.Pr)
    speed = ref.derivative_bounds(t_end)["max_speed_rad_s"]
    scale = np.array([ref.amplitude, speed, half, half])
    tk, h = hc * np.arange(n), hc / g.substeps
    sub_t = tk[None, :] + h * np.arange(g.substeps)[:, None]  # (substeps, N) substep starts
    sw = float(scen.switch_time[0])  # a substep starting before the switch uses δf before
    opdf = 1.0 + np.where(sub_t < sw, scen.delta_f_before[0], scen.delta_f_after[0])
    weight = np.where(np.arange(n) >= k0, 1.0 / ((n - k0) * hc), 0.0)  # cost in deg²
    fmap = _interval(c, ref, g, scale).map(n, "thread", g.threads)
    zs, us, ks = ca.MX.sym("Z", 4, n + 1), ca.MX.sym("U", 1, n), ca.MX.sym("k")
    z_next, cost = fmap(zs[:, :-1], us, tk[None, :], opdf, weight[None, :])
    nlp: dict[str, Any] = {"x": ca.veccat(zs, us), "f": ks * ca.sum2(cost), "p": ks}
    nlp["g"] = ca.vec(zs[:, 1:] - z_next)  # multiple-shooting continuity
    ipopt: dict[str, Any] = {"print_level": 0, "sb": "yes", "max_iter": g.max_iter, "tol": g.tol}
    solver = ca.nlpsol("limit", "ipopt", nlp, {"print_time": False, "ipopt": ipopt})
    lbz, ubz = np.full((4, n + 1), -np.inf), np.full((4, n + 1), np.inf)
    lbz[2:], ubz[2:] = -1.0, 1.0  # Pr ≤ P ≤ Ps
    lbz[:, 0] = ubz[:, 0] = [0.0, 0.0, 0.0, 0.0]  # θ = ω = 0, P1 = P2 = (Ps + Pr)/2
    z0, u0 = _guess(c, ref, hc * np.arange(n + 1), opdf[0], scale)
    bounds: dict[str, Any] = {"lbg": 0.0, "ubg": 0.0}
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
    z = xopt[: 4 * (n + 1)].reshape(n + 1, 4).T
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
        u=xopt[4 * (n + 1) :] * plant.u_max,
    )


def replay_rms_deg(
    res: LimitResult, plant: PlantParams, ref: Reference, scen: ScenarioSet, sim: Simulation
) -> float:
    """RMS error [deg] of the optimal command replayed open loop on the exact simulated plant.

    Uses the kernel's own lane steps (true sgn friction, exact orifice law, pressure clamps) at
    ``sim.sample_time`` over ``res.horizon`` and the kernel's sample-mean metric from t_skip.
    """
    n_steps = round(res.horizon[1] / sim.sample_time)
    k_skip = math.ceil(sim.t_skip / sim.sample_time - 1e-9)
    tp, _ = true_plant(plant, scen)
    ms = replay_command(
        plant.to_array(), tp[0], scenario_array(scen)[0], np.ascontiguousarray(res.u),
        res.grid.control_interval, ref.params(), sim.sample_time, n_steps, k_skip,
    )  # fmt: skip
    return math.degrees(math.sqrt(ms))


def resolve_scenario(study: Study, which: str | None) -> tuple[ScenarioSet, int | None]:
    """One scenario of ``study``: an index of its set, ``"paper"`` or None (the worst δ_f).

    Returns the one-scenario set and its index in the study's set (None if not in it).
    """
    full = study.scenario_set()
    if which == "paper":
        one = sample_scenarios(Uncertainty(scenarios=0, fixed=[PAPER_CASE]), 0)
        hit = np.all(np.isclose(scenario_array(full), scenario_array(one)[0]), axis=1)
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


def compute_limit(
    study: Study,
    scenario: str | None = None,
    grid: LimitGrid | None = None,
    t_end: float | None = None,
    check_grid: bool = False,
) -> LimitResult:
    """The limit of one scenario of ``study`` with its diagnostics (see :func:`solve_limit`).

    ``scenario``: an index of the study's set, ``"paper"`` or None (largest flow demand);
    ``t_end`` defaults to the study's duration. ``extra`` holds the flow balance, the replay
    on the exact plant and, with ``check_grid``, the bound on the refined grid.
    """
    g = grid or LimitGrid()
    one, idx = resolve_scenario(study, scenario)
    sim, ref, plant = study.simulation, study.reference, study.plant
    end = sim.duration if t_end is None else t_end
    res = solve_limit(plant, ref, one, sim.t_skip, end, g, idx)
    extra: dict[str, Any] = {
        "flow_demand": flow_demand(plant, ref, one, 0, end),
        "replay_rms_error_deg": _finite(replay_rms_deg(res, plant, ref, one, sim)),
        "metric": "sqrt(∫e² dt / window length) in degrees, e = theta - theta_d",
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
