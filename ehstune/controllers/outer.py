"""Pieces shared by the sliding-mode laws: the SPEC §3.1 outer loop, ĝ and its floor.

The numba functions are ``inline="always"`` scalars (branch-free selects) so that the kernel's
lane loops vectorise. Their CasADi twins (``*_casadi``) perform the same operations in the
same order for the C export; casadi is imported by the caller.
"""

from __future__ import annotations

import math
from typing import Any

import numba as nb

from ..sim.plant import PlantParams, sgn
from .base import LAW_PARAMS

# Positions in the law's plant tuple ``p``.
A_, I_, B_, V01_, V02_, PS_, PR_, KT_, BETA_, GMIN_, UMAX_, TS_ = (
    LAW_PARAMS.index(n) for n in LAW_PARAMS
)


def g_floor(p: PlantParams) -> float:
    """Floor of ĝ: 1 % of ĝ at θ = 0, P1 = P2 = (Ps+Pr)/2 (SPEC §3.1) [rad/s³/V]."""
    half = math.sqrt(0.5 * (p.Ps - p.Pr))
    return 0.01 * p.beta * p.A / p.I * p.kt * (half / p.V01 + half / p.V02)


def law_plant(p: PlantParams, sample_time: float) -> tuple[float, ...]:
    """The law's plant tuple ``p`` (:data:`LAW_PARAMS`) of the nominal plant ``p``."""
    extra = {"g_floor": g_floor(p), "sample_time": float(sample_time)}
    return tuple(float(extra[n]) if n in extra else float(getattr(p, n)) for n in LAW_PARAMS)


@nb.njit(cache=True, inline="always")
def outer_loop(
    x: tuple[float, float, float, float],
    r: tuple[float, float, float, float],
    c: float,
    k1: float,
    eta1: float,
    p: tuple[float, ...],
) -> tuple[float, float, float, float, float, float]:
    """SPEC §3.1: (s1 [rad/s], s2 [rad/s²], ẋ3d [rad/s⁴], f̂ [rad/s⁴], V1, V2 [m³])."""
    theta, omega, p1, p2 = x
    thd, thd1, thd2, thd3 = r
    A, I, B = p[A_], p[I_], p[B_]
    b_i = B / I
    e = theta - thd
    de = omega - thd1
    s1 = de + c * e
    x3 = A * (p1 - p2) / I
    x3d = b_i * omega + thd2 - c * de - k1 * s1 - eta1 * sgn(s1)
    s2 = x3 - x3d
    acc = x3 - b_i * omega
    dx3d = b_i * acc + thd3 - c * (acc - thd2) - k1 * (acc - thd2 + c * de)
    v1 = p[V01_] + A * theta
    v2 = p[V02_] - A * theta
    f_hat = -omega * p[BETA_] * A * A / I * (1.0 / v1 + 1.0 / v2)
    return s1, s2, dx3d, f_hat, v1, v2


@nb.njit(cache=True, inline="always")
def g_hat(n: float, p1: float, p2: float, v1: float, v2: float, p: tuple[float, ...]) -> float:
    """ĝ(sgn n) of SPEC §3.1 floored at ``p[g_floor]`` [rad/s³/V]."""
    Ps, Pr = p[PS_], p[PR_]
    pos = n >= 0.0
    dp1 = (Ps - p1) if pos else (p1 - Pr)
    dp2 = (p2 - Pr) if pos else (Ps - p2)
    g = (
        p[BETA_] * p[A_] / p[I_] * p[KT_]
        * (math.sqrt(max(dp1, 0.0)) / v1 + math.sqrt(max(dp2, 0.0)) / v2)
    )  # fmt: skip
    return max(g, p[GMIN_])


def outer_loop_casadi(s: dict[str, Any], c: Any, k1: Any, eta1: Any) -> tuple[Any, ...]:
    """:func:`outer_loop` on CasADi symbols ``s`` (names of MEASUREMENTS, REFERENCE, plant)."""
    import casadi as ca

    th, om, p1, p2 = s["theta"], s["omega"], s["p1"], s["p2"]
    thd, thd1, thd2, thd3 = s["theta_d"], s["theta_d1"], s["theta_d2"], s["theta_d3"]
    A, I, B = s["A"], s["I"], s["B"]
    b_i = B / I
    e = th - thd
    de = om - thd1
    s1 = de + c * e
    x3 = A * (p1 - p2) / I
    x3d = b_i * om + thd2 - c * de - k1 * s1 - eta1 * ca.sign(s1)
    s2 = x3 - x3d
    acc = x3 - b_i * om
    dx3d = b_i * acc + thd3 - c * (acc - thd2) - k1 * (acc - thd2 + c * de)
    v1 = s["V01"] + A * th
    v2 = s["V02"] - A * th
    f_hat = -om * s["beta"] * A * A / I * (1.0 / v1 + 1.0 / v2)
    return s1, s2, dx3d, f_hat, v1, v2


def g_hat_casadi(s: dict[str, Any], n: Any, v1: Any, v2: Any) -> Any:
    """:func:`g_hat` on CasADi symbols; the floor is recomputed from the plant symbols."""
    import casadi as ca

    A, I, kt, beta, Ps, Pr = s["A"], s["I"], s["kt"], s["beta"], s["Ps"], s["Pr"]
    pos = n >= 0.0
    dp1 = ca.if_else(pos, Ps - s["p1"], s["p1"] - Pr)
    dp2 = ca.if_else(pos, s["p2"] - Pr, Ps - s["p2"])
    g = beta * A / I * kt * (ca.sqrt(ca.fmax(dp1, 0.0)) / v1 + ca.sqrt(ca.fmax(dp2, 0.0)) / v2)
    half = ca.sqrt(0.5 * (Ps - Pr))
    g_min = 0.01 * beta * A / I * kt * (half / s["V01"] + half / s["V02"])  # = g_floor
    return ca.fmax(g, g_min)


def clip_casadi(s: dict[str, Any], u_cmd: Any) -> Any:
    """SPEC §3.5: clip(u_cmd, ±u_max) on CasADi symbols."""
    import casadi as ca

    return ca.fmin(ca.fmax(u_cmd, -s["u_max"]), s["u_max"])
