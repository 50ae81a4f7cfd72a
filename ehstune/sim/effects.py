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
from .plant import plant_rhs
from .sensors import MAX_DELAY, measure

__all__ = ["EFFECT_COLUMNS", "MAX_DELAY", "SENSOR_COLUMNS"]

#: Per-scenario effect columns: ω_v = 2π·f_v [rad/s], ζ, T_L [N·m], t_L [s], d [samples].
EFFECT_COLUMNS: tuple[str, ...] = ("omega_v", "zeta", "load_torque", "load_time", "delay")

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
    ẍ_v = ω_v²(u − x_v) − 2ζω_v·ẋ_v (order 2)."""
    spool = u if order == 0 else xv
    a, b, c, d = plant_rhs(th, om, p1, p2, spool, opdf, leak, fric, A, I, B, V01, V02, Ps, Pr,
                           kt, beta, c1, c2, c3)  # fmt: skip
    if order == 1:
        dx, dv = wv * (u - xv), 0.0
    elif order == 2:
        dx, dv = vv, wv * wv * (u - xv) - 2.0 * zeta * wv * vv
    else:
        dx, dv = 0.0, 0.0
    return a, b - load, c, d, dx, dv


@nb.njit(cache=True, inline="always")
def plant_lane_effects(
    w: np.ndarray, l: int, L: int, h: float, order: int,
    pc: tuple[float, float, float, float, float, float],
) -> tuple[float, float, float, float, float, float]:  # fmt: skip
    """One RK4 step of length ``h`` [s] of a lane's plant with its valve, u held; returns the
    new (θ, ω, P1, P2, x_v, ẋ_v), pressures clamped to [Pr, Ps] (SPEC §1)."""
    A, Ps, Pr, c1, c2, c3 = pc
    u = w[K._U * L + l]
    opdf, leak = w[K._OPDF * L + l], w[(K._SC + K._SLEAK) * L + l]
    fric, load = w[(K._SC + K._SFRIC) * L + l], w[K._LOAD * L + l]
    wv, zeta = w[K._WV * L + l], w[K._ZETA * L + l]
    I, B = w[(K._TP + K._TI) * L + l], w[(K._TP + K._TB) * L + l]
    V01, V02 = w[(K._TP + K._TV1) * L + l], w[(K._TP + K._TV2) * L + l]
    kt, beta = w[(K._TP + K._TKT) * L + l], w[(K._TP + K._TBETA) * L + l]
    x0 = (w[K._TH * L + l], w[K._OM * L + l], w[K._P1 * L + l], w[K._P2 * L + l],
          w[K._XV * L + l], w[K._VV * L + l])  # fmt: skip
    k1 = rhs_effects(order, *x0, u, opdf, leak, fric, load, wv, zeta, A, I, B, V01, V02, Ps,
                     Pr, kt, beta, c1, c2, c3)  # fmt: skip
    hh = 0.5 * h
    x1 = (x0[0] + hh * k1[0], x0[1] + hh * k1[1], x0[2] + hh * k1[2], x0[3] + hh * k1[3],
          x0[4] + hh * k1[4], x0[5] + hh * k1[5])  # fmt: skip
    k2 = rhs_effects(order, *x1, u, opdf, leak, fric, load, wv, zeta, A, I, B, V01, V02, Ps,
                     Pr, kt, beta, c1, c2, c3)  # fmt: skip
    x2 = (x0[0] + hh * k2[0], x0[1] + hh * k2[1], x0[2] + hh * k2[2], x0[3] + hh * k2[3],
          x0[4] + hh * k2[4], x0[5] + hh * k2[5])  # fmt: skip
    k3 = rhs_effects(order, *x2, u, opdf, leak, fric, load, wv, zeta, A, I, B, V01, V02, Ps,
                     Pr, kt, beta, c1, c2, c3)  # fmt: skip
    x3 = (x0[0] + h * k3[0], x0[1] + h * k3[1], x0[2] + h * k3[2], x0[3] + h * k3[3],
          x0[4] + h * k3[4], x0[5] + h * k3[5])  # fmt: skip
    k4 = rhs_effects(order, *x3, u, opdf, leak, fric, load, wv, zeta, A, I, B, V01, V02, Ps,
                     Pr, kt, beta, c1, c2, c3)  # fmt: skip
    s = h / 6.0
    th = x0[0] + s * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
    om = x0[1] + s * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
    p1 = min(max(x0[2] + s * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2]), Pr), Ps)
    p2 = min(max(x0[3] + s * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3]), Pr), Ps)
    xv = x0[4] + s * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4])
    vv = x0[5] + s * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5])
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
def sense(w: np.ndarray, l: int, L: int, k: int, key: np.uint64, sens: np.ndarray) -> None:
    """Measurements of lane ``l`` at sample ``k`` into its rows θm, ωm, P1m, P2m (SPEC §10)."""
    prev = w[K._THM * L + l] if k > 0 else math.nan
    thm, omm, p1m, p2m = measure(
        w[K._TH * L + l], w[K._OM * L + l], w[K._P1 * L + l], w[K._P2 * L + l], k, key,
        sens[S_Q], sens[S_STH], sens[S_SOM], sens[S_SP], sens[S_NOISY] > 0.0,
        sens[S_DIFF] > 0.0, sens[S_ALPHA], sens[S_TS], prev,
        w[(K._THM + 1) * L + l],
    )  # fmt: skip
    w[K._THM * L + l] = thm
    w[(K._THM + 1) * L + l] = omm
    w[(K._THM + 2) * L + l] = p1m
    w[(K._THM + 3) * L + l] = p2m
