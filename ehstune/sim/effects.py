"""Deployment effects in the compiled loops (SPEC §10): servo valve, load torque, delay, sensors.

Lane steps in the style of :mod:`ehstune.sim.kernel`, for the workspace rows it reserves
(``_XV`` … ``_THM``). The generated loops (:mod:`ehstune.sim.lawloops`) call them only when
the study switches an effect on: the flags are compile-time constants of the generated module,
so with every effect off the loops are the ideal kernel's, instruction for instruction.

Per-scenario effect columns (:data:`EFFECT_COLUMNS`) and the batch's sensor row
(:data:`SENSOR_COLUMNS`) are packed by :mod:`ehstune.sim.simulation`.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from . import kernel as K
from .noise import N_CHANNELS, normal_pair
from .plant import plant_rhs
from .reference import reference_eval
from .sensors import MAX_DELAY, measure_with

__all__ = ["EFFECT_COLUMNS", "MAX_DELAY", "SENSOR_COLUMNS"]

#: Per-scenario effect columns: ω_v = 2π·f_v [rad/s], ζ, T_L [N·m], t_L [s], d [samples],
#: then the plant's spool limit [V] and valve rate limit [V/s] (+inf when not set).
EFFECT_COLUMNS: tuple[str, ...] = (
    "omega_v", "zeta", "load_torque", "load_time", "delay", "spool_limit", "rate_limit",
)  # fmt: skip

#: The batch's sensor row: q [rad], σ_θ [rad], σ_ω [rad/s], σ_P [Pa], noisy (0/1), speed by
#: difference (0/1), α of the speed filter, Ts [s], a of the hf_power high-pass (SPEC §11).
SENSOR_COLUMNS: tuple[str, ...] = (
    "q", "sig_theta", "sig_omega", "sig_p", "noisy", "by_difference", "alpha", "ts", "hf_a",
)  # fmt: skip
S_Q, S_STH, S_SOM, S_SP, S_NOISY, S_DIFF, S_ALPHA, S_TS, S_HFA = range(len(SENSOR_COLUMNS))


@nb.njit(cache=True, inline="always")
def init_effects(w: np.ndarray, l: int, L: int, fx: np.ndarray, inertia: float) -> None:
    """Effect rows of one lane from its scenario's :data:`EFFECT_COLUMNS` row ``fx``; the
    valve starts at rest (x_v = ẋ_v = 0), ωm_0's predecessor at 0. ``inertia`` [kg·m²]."""
    w[K._WV * L + l] = fx[0]
    w[K._ZETA * L + l] = fx[1]
    w[K._LACC * L + l] = fx[2] / inertia
    w[K._LTIME * L + l] = fx[3]
    w[K._DELAY * L + l] = fx[4]
    w[K._XVMAX * L + l] = fx[5]
    w[K._VVMAX * L + l] = fx[6]


# Spool stops and rate limit (SPEC §10) in RK4. The valve's right-hand side is projected in
# every stage: |ẋ_v| is clipped to the rate limit (order 1: ω_v(u − x_v); order 2: the
# velocity state as x_v's derivative), a derivative that pushes x_v further out at or past a
# stop is 0, and so is ẍ_v when it pushes ẋ_v past the rate limit or x_v into a stop. After
# each RK4 step the state is projected: x_v into [−S, S], ẋ_v into [−R, R], and ẋ_v = 0 when
# it points out of a stop that x_v is at (an inelastic stop). All selects, no branches, so the
# lane loops stay vectorised; with S = R = +inf every operation returns its input bits.


@nb.njit(cache=True, inline="always")
def _outward(x: float, d: float, lim: float) -> bool:
    """Whether the derivative ``d`` pushes ``x`` further out of [−lim, lim] at or past it."""
    return ((x >= lim) & (d > 0.0)) | ((x <= -lim) & (d < 0.0))


@nb.njit(cache=True, inline="always")
def _clip(x: float, lim: float) -> float:
    """``x`` clipped to [−lim, lim] by selects."""
    x = x if x < lim else lim
    return x if x > -lim else -lim


@nb.njit(cache=True, inline="always")
def project_valve(xv: float, vv: float, xmax: float, vmax: float) -> tuple[float, float]:
    """The valve state after an RK4 step, projected onto the stops and the rate limit."""
    xv = _clip(xv, xmax)
    vv = _clip(vv, vmax)
    return xv, 0.0 if _outward(xv, vv, xmax) else vv


@nb.njit(cache=True, inline="always")
def set_load(w: np.ndarray, l: int, L: int, t: float) -> None:
    """T_L/I of the sample interval that starts at ``t`` [s]: on when t ≥ t_L (SPEC §10)."""
    w[K._LOAD * L + l] = w[K._LACC * L + l] if t >= w[K._LTIME * L + l] else 0.0


@nb.njit(cache=True, inline="always")
def rhs_effects(
    order: int,
    th: float,
    om: float,
    p1: float,
    p2: float,
    xv: float,
    vv: float,
    u: float,
    opdf: float,
    leak: float,
    fric: float,
    load: float,
    wv: float,
    zeta: float,
    xmax: float,
    vmax: float,
    lim: bool,
    A: float,
    I: float,
    B: float,
    V01: float,
    V02: float,
    Ps: float,
    Pr: float,
    kt: float,
    beta: float,
    c1: float,
    c2: float,
    c3: float,
) -> tuple[float, float, float, float, float, float]:
    """Derivative of (θ, ω, P1, P2, x_v, ẋ_v): the orifice flows use x_v (u when ``order`` is
    0), ω̇ gets −T_L/I (``load``), and the valve is ẋ_v = ω_v(u − x_v) (order 1) or
    ẍ_v = ω_v²(u − x_v) − 2ζω_v·ẋ_v (order 2); with ``lim`` (a compile-time constant) the
    stops ±``xmax`` [V] and rate limit ``vmax`` [V/s] project it (see above)."""
    spool = u if order == 0 else xv
    a, b, c, d = plant_rhs(th, om, p1, p2, spool, opdf, leak, fric, A, I, B, V01, V02, Ps, Pr,
                           kt, beta, c1, c2, c3)  # fmt: skip
    if order == 1:
        dx, dv = wv * (u - xv), 0.0
        if lim:
            dx = _clip(dx, vmax)
            dx = 0.0 if _outward(xv, dx, xmax) else dx
    elif order == 2:
        dx, dv = vv, wv * wv * (u - xv) - 2.0 * zeta * wv * vv
        if lim:
            dx = _clip(dx, vmax)
            dx = 0.0 if _outward(xv, dx, xmax) else dx
            dv = 0.0 if _outward(vv, dv, vmax) | _outward(xv, dv, xmax) else dv
    else:
        dx, dv = 0.0, 0.0
    return a, b - load, c, d, dx, dv


@nb.njit(cache=True, inline="always")
def plant_lane_effects(
    w: np.ndarray, l: int, L: int, h: float, order: int,
    pc: tuple[float, float, float, float, float, float], lim: bool = False,
) -> tuple[float, float, float, float, float, float]:  # fmt: skip
    """One RK4 step of length ``h`` [s] of a lane's plant with its valve, u held; returns the
    new (θ, ω, P1, P2, x_v, ẋ_v), pressures clamped to [Pr, Ps] (SPEC §1); ``lim``: with the
    valve's stops and rate limit (rows ``_XVMAX``, ``_VVMAX``)."""
    A, Ps, Pr, c1, c2, c3 = pc
    u = w[K._U * L + l]
    opdf, leak = w[K._OPDF * L + l], w[(K._SC + K._SLEAK) * L + l]
    fric, load = w[(K._SC + K._SFRIC) * L + l], w[K._LOAD * L + l]
    wv, zeta = w[K._WV * L + l], w[K._ZETA * L + l]
    I, B = w[(K._TP + K._TI) * L + l], w[(K._TP + K._TB) * L + l]
    V01, V02 = w[(K._TP + K._TV1) * L + l], w[(K._TP + K._TV2) * L + l]
    kt, beta = w[(K._TP + K._TKT) * L + l], w[(K._TP + K._TBETA) * L + l]
    th0, om0, p10, p20 = w[K._TH * L + l], w[K._OM * L + l], w[K._P1 * L + l], w[K._P2 * L + l]
    xv0, vv0 = w[K._XV * L + l], w[K._VV * L + l]
    xm, vm = (w[K._XVMAX * L + l], w[K._VVMAX * L + l]) if lim else (0.0, 0.0)
    a1, b1, c1_, d1, e1, f1 = rhs_effects(
        order, th0, om0, p10, p20, xv0, vv0, u, opdf, leak, fric, load, wv, zeta, xm, vm, lim,
        A, I, B, V01, V02, Ps, Pr, kt, beta, c1, c2, c3,
    )  # fmt: skip
    hh = 0.5 * h
    a2, b2, c2_, d2, e2, f2 = rhs_effects(
        order, th0 + hh * a1, om0 + hh * b1, p10 + hh * c1_, p20 + hh * d1, xv0 + hh * e1,
        vv0 + hh * f1, u, opdf, leak, fric, load, wv, zeta, xm, vm, lim, A, I, B, V01, V02, Ps,
        Pr, kt, beta, c1, c2, c3,
    )  # fmt: skip
    a3, b3, c3_, d3, e3, f3 = rhs_effects(
        order, th0 + hh * a2, om0 + hh * b2, p10 + hh * c2_, p20 + hh * d2, xv0 + hh * e2,
        vv0 + hh * f2, u, opdf, leak, fric, load, wv, zeta, xm, vm, lim, A, I, B, V01, V02, Ps,
        Pr, kt, beta, c1, c2, c3,
    )  # fmt: skip
    a4, b4, c4_, d4, e4, f4 = rhs_effects(
        order, th0 + h * a3, om0 + h * b3, p10 + h * c3_, p20 + h * d3, xv0 + h * e3,
        vv0 + h * f3, u, opdf, leak, fric, load, wv, zeta, xm, vm, lim, A, I, B, V01, V02, Ps,
        Pr, kt, beta, c1, c2, c3,
    )  # fmt: skip
    s = h / 6.0
    th = th0 + s * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    om = om0 + s * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
    p1 = min(max(p10 + s * (c1_ + 2.0 * c2_ + 2.0 * c3_ + c4_), Pr), Ps)
    p2 = min(max(p20 + s * (d1 + 2.0 * d2 + 2.0 * d3 + d4), Pr), Ps)
    xv = xv0 + s * (e1 + 2.0 * e2 + 2.0 * e3 + e4)
    vv = vv0 + s * (f1 + 2.0 * f2 + 2.0 * f3 + f4)
    if lim:
        xv, vv = project_valve(xv, vv, xm, vm)
    return th, om, p1, p2, xv, vv


@nb.njit(cache=True, inline="always")
def set_plant_effects(
    w: np.ndarray, l: int, L: int, x: tuple[float, float, float, float, float, float]
) -> None:
    """Store a lane's plant and valve state (θ, ω, P1, P2, x_v, ẋ_v)."""
    w[K._TH * L + l] = x[0]
    w[K._OM * L + l] = x[1]
    w[K._P1 * L + l] = x[2]
    w[K._P2 * L + l] = x[3]
    w[K._XV * L + l] = x[4]
    w[K._VV * L + l] = x[5]


@nb.njit(cache=True, inline="always")
def delayed(w: np.ndarray, l: int, L: int, d0: int, nd: int, ua: float) -> float:
    """Push the clipped command ``ua`` computed now; return the one computed d samples ago
    (0 before t_d). Rows ``d0`` … ``d0 + nd − 1`` of the lane hold the last ``nd`` commands,
    newest first; d ≤ ``nd`` (SPEC §10)."""
    d = w[K._DELAY * L + l]
    a = ua if d == 0.0 else 0.0
    for j in range(nd):
        a = w[(d0 + j) * L + l] if d == j + 1.0 else a
    for j in range(nd - 1, 0, -1):
        w[(d0 + j) * L + l] = w[(d0 + j - 1) * L + l]
    w[d0 * L + l] = ua
    return a


@nb.njit(cache=True, inline="always")
def sense(
    w: np.ndarray, l: int, L: int, k: int, key: np.uint64, sens: np.ndarray, mask: int
) -> None:
    """Measurements of lane ``l`` at sample ``k`` into its rows θm, ωm, P1m, P2m (SPEC §10).

    ``mask`` (a compile-time constant) names the noisy channels: 1 θ, 2 ω, 4 both pressures.
    Draw k·4 + j of the scenario's stream is channel j's; a channel's draw does not depend on
    which others are drawn, and the ones not drawn are 0. Branch-free, so it vectorises."""
    pair = np.uint64(k) * np.uint64(N_CHANNELS // 2)
    n0 = n1 = n2 = n3 = 0.0
    if mask & 3:
        a, b = normal_pair(key, pair)
        n0 = a if mask & 1 else 0.0  # an unused draw is dropped by LLVM
        n1 = b if mask & 2 else 0.0
    if mask & 4:
        n2, n3 = normal_pair(key, pair + np.uint64(1))
    prev = math.nan if k == 0 else w[K._THM * L + l]
    thm, omm, p1m, p2m = measure_with(
        w[K._TH * L + l], w[K._OM * L + l], w[K._P1 * L + l], w[K._P2 * L + l], n0, n1, n2, n3,
        sens[S_Q], sens[S_STH], sens[S_SOM], sens[S_SP], sens[S_DIFF] > 0.0, sens[S_ALPHA],
        sens[S_TS], prev, w[(K._THM + 1) * L + l],
    )  # fmt: skip
    w[K._THM * L + l] = thm
    w[(K._THM + 1) * L + l] = omm
    w[(K._THM + 2) * L + l] = p1m
    w[(K._THM + 3) * L + l] = p2m


@nb.njit(cache=True)
def integrate_held(
    nom: np.ndarray, tp: np.ndarray, sc: np.ndarray, fx: np.ndarray, order: int,
    u_hold: np.ndarray, h: float, steps_per_hold: int,
) -> np.ndarray:  # fmt: skip
    """Integrate one lane's plant and valve (the kernel's own steps) under the command
    ``u_hold[i]`` held for ``steps_per_hold`` RK4 steps of ``h`` [s] each; rows of ``tp``,
    ``sc`` and ``fx`` as in the batch arrays. Returns (θ, ω, P1, P2, x_v, ẋ_v) at the end of
    every hold, shape (len(u_hold), 6). For tests and tools."""
    w = np.zeros(K.CTRL_ROW)
    K.init_lane(w, 0, 1, tp, sc, 0.0, 0.5 * (nom[K._NPS] + nom[K._NPR]))
    init_effects(w, 0, 1, fx, tp[K._TI])
    pc = K.plant_consts(nom)
    out = np.empty((u_hold.size, 6))
    for i in range(u_hold.size):
        w[K._U] = u_hold[i]
        for _ in range(steps_per_hold):
            set_load(w, 0, 1, 0.0)
            set_plant_effects(w, 0, 1, plant_lane_effects(w, 0, 1, h, order, pc, True))
        out[i] = (w[K._TH], w[K._OM], w[K._P1], w[K._P2], w[K._XV], w[K._VV])
    return out


@nb.njit(cache=True)
def replay_command_fx(
    nom: np.ndarray, tp: np.ndarray, sc: np.ndarray, fx: np.ndarray, order: int,
    u_hold: np.ndarray, hc: float, refp: np.ndarray, ts: float, substeps: int,
    n_steps: int, k_skip: int,
) -> float:  # fmt: skip
    """Mean squared error [rad²] of the held command ``u_hold`` (one value per ``hc`` s) on
    one scenario's plant with its valve (``order``) and load step: the kernel's own lane
    steps (δ_f and T_L/I set per sample interval, ``substeps`` RK4 steps of ts/substeps per
    sample), one lane. :func:`ehstune.sim.kernel.replay_command` with the effects of SPEC §10
    that act on the plant; the measurement effects do not enter an open-loop replay."""
    w = np.zeros(K.CTRL_ROW)
    K.init_lane(w, 0, 1, tp, sc, 0.0, 0.5 * (nom[K._NPS] + nom[K._NPR]))
    init_effects(w, 0, 1, fx, tp[K._TI])
    pc = K.plant_consts(nom)
    h = ts / substeps
    se2 = 0.0
    for k in range(n_steps):
        t = k * ts
        e = w[K._TH] - reference_eval(t, refp)[0]
        se2 += e * e if k >= k_skip else 0.0
        w[K._U] = u_hold[min(int(t / hc + 1e-9), u_hold.size - 1)]
        K.set_interval(w, 0, 1, t)
        set_load(w, 0, 1, t)
        for _ in range(substeps):
            set_plant_effects(w, 0, 1, plant_lane_effects(w, 0, 1, h, order, pc, True))
    return se2 / max(n_steps - k_skip, 1)
