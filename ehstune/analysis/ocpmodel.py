"""The true plant of the physical limit's optimal-control problem, smoothed, in CasADi.

The state is (θ, ω, P1, P2) of SPEC §1, plus the spool position x_v [V] with a dynamic valve
(``valve_order`` 1) and its rate ẋ_v [V/s] (order 2), exactly the valve of SPEC §10 and of
:func:`ehstune.sim.effects.rhs_effects`: ẋ_v = ω_v·(u − x_v) or ẍ_v = ω_v²·(u − x_v) −
2ζω_v·ẋ_v, starting at rest. The spool stops and the rate limit (``[plant] spool_limit``,
``valve_rate_limit``) are bounds of the problem (see :func:`ehstune.analysis.limit.solve_limit`),
not the kernel's projection: the optimiser keeps the spool inside them. The orifice
flows then use x_v; the command u stays the bounded decision variable. A load-torque step
adds −T_L/I to ω̇ on every RK4 substep that starts at or after t_L (the δ_f switch's rule).
With the ideal valve and no load the expressions are those of the plant without effects.

Smoothing (IPOPT needs derivatives): −F_c·sgn(ω) → −F_c·tanh(ω/ε_ω), max(·, 0) under the
orifice roots → a softplus, and the valve's branch at x_v = 0 over ``command_width``.
:class:`LimitGrid` holds those widths and the transcription's grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..sim.kernel import TRUE_COLUMNS
from ..sim.plant import PlantParams
from ..sim.reference import (
    ChirpReference,
    MultisineReference,
    Reference,
    ReferenceModel,
    SineReference,
    TrapezoidReference,
)
from ..sim.scenarios import EFFECT_NAMES, ScenarioSet
from ..sim.simulation import true_plant


class LimitGrid(BaseModel):
    """Discretisation and smoothing of the optimal-control problem (SI units)."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    control_interval: float = Field(1e-3, gt=0.0, le=0.1, allow_inf_nan=False)  # s
    substeps: int = Field(4, ge=1, le=64)  # RK4 steps per control interval
    friction_width: float = Field(1e-2, gt=0.0, allow_inf_nan=False)  # rad/s, tanh(ω/ε_ω)
    pressure_width: float = Field(1e3, gt=0.0, allow_inf_nan=False)  # Pa, softplus under √
    command_width: float = Field(1e-3, gt=0.0, allow_inf_nan=False)  # V, branch at x_v = 0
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


#: Largest ω_v·h [rad] of the OCP's RK4 step with a dynamic valve: the step is refined (more
#: substeps per control interval) until it holds, so the fast valve mode stays accurate.
MAX_VALVE_STEP = 0.5


@dataclass(frozen=True)
class OcpPlant:
    """Constants of one scenario's true plant for the OCP (SI units; ``c`` by name)."""

    c: dict[str, float]  # TRUE_COLUMNS (errors applied), A, Ps, Pr, c1-c3, leak, friction, u_max
    valve_order: int  # 0 (ideal: x_v = u), 1 or 2
    omega_v: float  # rad/s, 2π·f_v
    zeta: float  # 1
    load_acc: float  # rad/s², T_L/I of the true inertia
    load_time: float  # s, t_L
    spool_limit: float = math.inf  # V, stops |x_v| ≤ it (SPEC §10): a bound on the x_v state
    rate_limit: float = math.inf  # V/s, |ẋ_v| ≤ it: a bound on ẋ_v (order 1: on ω_v(u − x_v))

    @property
    def nx(self) -> int:
        """Number of states: 4, plus x_v (order ≥ 1), plus ẋ_v (order 2)."""
        return 4 + self.valve_order

    @property
    def has_load(self) -> bool:
        return self.load_acc != 0.0

    def scale(self, ref: Reference, t_end: float) -> np.ndarray:
        """Variable scales: θ by the amplitude, ω by the reference's largest |θ̇d| on
        [0, ``t_end``], pressures by (Ps − Pr)/2, x_v by u_max, ẋ_v by u_max·ω_v; shape (nx,)."""
        half = 0.5 * (self.c["Ps"] - self.c["Pr"])
        speed = ref.derivative_bounds(t_end)["max_speed_rad_s"]
        s = [ref.amplitude, speed, half, half]
        s += [self.c["u_max"], self.c["u_max"] * self.omega_v][: self.valve_order]
        return np.array(s)

    def offset(self) -> np.ndarray:
        """Offsets of the scaled variables: the pressures are centred on (Ps + Pr)/2."""
        pm = 0.5 * (self.c["Ps"] + self.c["Pr"])
        return np.array([0.0, 0.0, pm, pm] + [0.0] * self.valve_order)

    def substeps(self, g: LimitGrid) -> int:
        """RK4 substeps per control interval: ``g.substeps``, more if the valve needs them."""
        if self.valve_order == 0:
            return g.substeps
        return max(g.substeps, math.ceil(self.omega_v * g.control_interval / MAX_VALVE_STEP - 1e-9))

    def describe(self) -> dict[str, Any]:
        """JSON-ready: which plant effects the OCP includes (SPEC §10)."""
        d: dict[str, Any] = {"valve_order": self.valve_order}
        d["valve_included"] = self.valve_order > 0
        if self.valve_order > 0:
            d["valve_bandwidth_hz"] = self.omega_v / (2.0 * math.pi)
        if self.valve_order == 2:
            d["valve_damping"] = self.zeta
        if self.valve_order > 0 and math.isfinite(self.spool_limit):
            d["spool_limit_V"] = self.spool_limit
        if self.valve_order > 0 and math.isfinite(self.rate_limit):
            d["valve_rate_limit_V_s"] = self.rate_limit
        d["load_included"] = self.has_load
        if self.has_load:
            d["load_torque_Nm"] = self.load_acc * self.c["I"]
            d["load_time_s"] = self.load_time
        return d


def ocp_plant(plant: PlantParams, scen: ScenarioSet) -> OcpPlant:
    """The OCP constants of the single scenario ``scen`` (relative errors and SPEC §10 plant
    factors applied; ``plant.valve_order`` says whether the valve is dynamic)."""
    tp, _ = true_plant(plant, scen)
    c = {n: float(tp[0, j]) for j, n in enumerate(TRUE_COLUMNS)}
    c.update({n: float(getattr(plant, n)) for n in ("A", "Ps", "Pr", "c1", "c2", "c3")})
    c.update(leak=float(scen.leakage_scale[0]), friction=float(scen.friction[0]))
    c["u_max"] = plant.u_max
    fx = {n: float(scen.effect(n)[0]) for n in EFFECT_NAMES}
    lims = plant.valve_limits or (math.inf, math.inf)
    return OcpPlant(
        c=c,
        valve_order=int(plant.valve_order),
        omega_v=2.0 * math.pi * fx["valve_bandwidth"],
        zeta=fx["valve_damping"],
        load_acc=fx["load_torque"] / c["I"],
        load_time=fx["load_time"],
        spool_limit=lims[0],
        rate_limit=lims[1],
    )


def _pos(x: Any, width: float) -> Any:
    """Smooth max(x, 0): 0.5·(x + √(x² + width²))."""
    return 0.5 * (x + ca.sqrt(x * x + width * width))


def rhs(x: Any, u: Any, opdf: Any, load: Any, m: OcpPlant, g: LimitGrid) -> Any:
    """Smoothed derivative of the state ``x`` (SI units) under the command ``u`` [V];
    ``load`` is T_L/I of the substep (ignored without a load step)."""
    c = m.c
    th, om, p1, p2 = x[0], x[1], x[2], x[3]
    spool = u if m.valve_order == 0 else x[4]
    up = _pos(spool, g.command_width)
    un = spool - up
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
    if m.has_load:
        dom = dom - load
    out = [om, dom, c["beta"] / v1 * (q1 - disp - q_li), c["beta"] / v2 * (disp - q2 + q_li)]
    wv = m.omega_v
    if m.valve_order == 1:
        out.append(wv * (u - x[4]))
    elif m.valve_order == 2:
        out += [x[5], wv * wv * (u - x[4]) - 2.0 * m.zeta * wv * x[5]]
    return ca.vertcat(*out)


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


def interval(m: OcpPlant, ref: Reference, g: LimitGrid, scale: np.ndarray) -> ca.Function:
    """One control interval of ``g.substeps`` RK4 steps: (z, u/u_max, t0, 1+δf per substep,
    T_L/I per substep, weight) → (z⁺, weight·∫e² dt [deg²·s])."""
    z, us, t0, wq = ca.SX.sym("z", m.nx), ca.SX.sym("u"), ca.SX.sym("t0"), ca.SX.sym("w")
    od, ld = ca.SX.sym("od", g.substeps), ca.SX.sym("ld", g.substeps)
    off = m.offset()
    x, u, h = scale * z + off, us * m.c["u_max"], g.control_interval / g.substeps
    deg = 180.0 / math.pi
    q = 0.0
    for j in range(g.substeps):
        t = t0 + j * h

        def f(xx: Any, jj: int = j) -> Any:
            return rhs(xx, u, od[jj], ld[jj], m, g)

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
    return ca.Function("interval", [z, us, t0, od, ld, wq], [(x - off) / scale, wq * q])


def guess(
    m: OcpPlant, ref: Reference, t: np.ndarray, opdf: np.ndarray, scale: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Initial guess from the reference's inverse dynamics: scaled states (nx, N+1), u (N,).

    The spool is guessed at the command (x_v = u), its rate as the command's slope."""
    c = m.c
    thd, om, acc, _ = ref.evaluate(t)
    pl = (c["I"] * acc + c["B"] * om + c["I"] * c["friction"] * np.sign(om)) / c["A"]
    half = 0.5 * (c["Ps"] - c["Pr"])
    z = np.vstack([thd / scale[0], om / scale[1], pl / (2 * half), -pl / (2 * half)])
    z[2:] = np.clip(z[2:], -0.9, 0.9)
    u = opdf * c["A"] * om[:-1] / (c["kt"] * math.sqrt(half))
    u = np.clip(u / c["u_max"], -1.0, 1.0)
    if m.valve_order > 0:
        xv = np.append(u, u[-1])  # in units of u_max, like z[4]
        rows = [xv, np.gradient(xv, t) / m.omega_v][: m.valve_order]
        z = np.vstack([z, *rows])
    return z, u
