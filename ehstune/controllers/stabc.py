"""STABC: super-twisting inner loop on the backstepping outer loop (SPEC §3.1, §3.2).

N = −X − f̂ + ẋ3d − η2·|s2|^½·sgn(s2) + v,  u = N/ĝ(sgn N),  v ← v − η3·sgn(s2)·Ts (after u),
X = s1·|s2|/(λ + 4ε² − 2ε) (``cross_term = "paper"``) or 0 (``"none"``), ε = η3/(2η2) derived.
The kernel row carries 1/(λ + 4ε² − 2ε) precomputed (0 without the cross term).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numba as nb

from ..sim.plant import sgn
from .base import ControllerSpec, Derived, Gain, Option
from .outer import TS_, g_hat, g_hat_casadi, outer_loop, outer_loop_casadi

#: Gains shared by the STABC family (SPEC §3.4): outer loop, then the super-twisting pair.
STABC_GAINS: tuple[Gain, ...] = (
    Gain("c", "1/s", (20.0, 400.0, "log"), description="sliding-surface slope"),
    Gain("k1", "1/s", (20.0, 400.0, "log"), description="outer-loop linear gain"),
    Gain("eta1", "rad/s^2", (20.0, 500.0, "log"), description="outer-loop switching gain"),
    Gain("eta2", "rad^0.5/s^2", (1e3, 1e7, "log"), description="super-twisting gain"),
    Gain("eta3", "rad/s^4", (1e5, 1e10, "log"), description="super-twisting integral gain"),
    Gain("lambda", "1", (0.5, 4.0, "lin"), description="cross-term parameter λ", high=1e6),
)
EPS = Derived("eps", "1", "eta3/(2*eta2)", lambda g: g["eta3"] / (2.0 * g["eta2"]))
CROSS_TERM = Option(
    "cross_term", ("paper", "none"), "paper", "X = s1·|s2|/(λ+4ε²−2ε) (paper eq. 16) or X = 0"
)
ROW_NAMES: tuple[str, ...] = ("c", "k1", "eta1", "eta2", "eta3", "cross")
#: Paper gains (SPEC §3.2).
PAPER = {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e9, "eta3": 5e7, "lambda": 1.0475}
#: Moderate gains that track the default random set without diverging.
EXAMPLE = {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e5, "eta3": 1e7, "lambda": 1.0475}
CHECKS = ("outer", "paper", "lmi")
CONSTRAINTS = {
    "paper": ("outer", "paper"),
    "lmi": ("outer", "lmi"),
    "both": ("outer", "paper", "lmi"),
}


def cross_denominator(g: Mapping[str, float]) -> float:
    """λ + 4ε² − 2ε, the cross-term denominator of paper eq. 16."""
    e = g["eta3"] / (2.0 * g["eta2"])
    return g["lambda"] + 4.0 * e * e - 2.0 * e


def stabc_row(g: Mapping[str, float], opts: Mapping[str, str]) -> tuple[float, ...]:
    """Kernel row (:data:`ROW_NAMES`): the gains and the precomputed cross-term factor."""
    cross = 1.0 / cross_denominator(g) if opts.get("cross_term", "paper") == "paper" else 0.0
    return (g["c"], g["k1"], g["eta1"], g["eta2"], g["eta3"], cross)


def validate_stabc(g: Mapping[str, float], opts: Mapping[str, str]) -> None:
    if opts.get("cross_term", "paper") == "paper" and not 0.0 < cross_denominator(g) < math.inf:
        raise ValueError(
            "lambda + 4*eps^2 - 2*eps must be positive and finite for the paper cross term"
        )


def c_conditions_stabc(opts: Mapping[str, str]) -> tuple[str, ...]:
    """C conditions on ``g->`` fields checked by ``ehs_controller_init``."""
    if opts.get("cross_term", "paper") != "paper":
        return ()
    eps = "(g->eta3 / (2.0 * g->eta2))"
    return (f"g->lambda + 4.0 * {eps} * {eps} - 2.0 * {eps} > 0.0",)


@nb.njit(cache=True, inline="always")
def stabc_numerator(
    x: tuple[float, float, float, float],
    r: tuple[float, float, float, float],
    g: tuple[float, ...],
    v: float,
    p: tuple[float, ...],
) -> tuple[float, float, float, float]:
    """(N, ĝ(sgn N) floored, s1, s2) of SPEC §3.2 for the integrator value ``v``."""
    s1, s2, dx3d, f_hat, v1, v2 = outer_loop(x, r, g[0], g[1], g[2], p)
    abs_s2 = abs(s2)
    n = -s1 * (g[5] * abs_s2) - f_hat + dx3d - g[3] * sgn(s2) * math.sqrt(abs_s2) + v
    return n, g_hat(n, x[2], x[3], v1, v2, p), s1, s2


@nb.njit(cache=True, inline="always")
def stabc_law(
    x: tuple[float, float, float, float],
    r: tuple[float, float, float, float],
    g: tuple[float, ...],
    z: tuple[float],
    p: tuple[float, ...],
) -> tuple[float, float, float, tuple[float]]:
    """SPEC §3.2; state z = (v,) [rad/s³]. See :mod:`ehstune.controllers.base`."""
    n, gh, s1, s2 = stabc_numerator(x, r, g, z[0], p)
    return n / gh, s1, s2, (z[0] - g[4] * sgn(s2) * p[TS_],)


def stabc_numerator_casadi(
    s: Mapping[str, Any], opts: Mapping[str, str]
) -> tuple[Any, Any, Any, Any]:
    """(N, ĝ, s1, s2) on CasADi symbols, in the order of :func:`stabc_numerator`."""
    import casadi as ca

    sym = dict(s)
    s1, s2, dx3d, f_hat, v1, v2 = outer_loop_casadi(sym, s["c"], s["k1"], s["eta1"])
    abs_s2 = ca.fabs(s2)
    if opts.get("cross_term", "paper") == "paper":
        eps = s["eta3"] / (2.0 * s["eta2"])
        a1 = 1.0 / (s["lambda"] + 4.0 * eps * eps - 2.0 * eps)
        # CasADi simplifies (1/d)·|s2| to |s2|/d: at most one rounding apart from the
        # simulator's precomputed reciprocal, in a term that does not feed s2 or v.
        n = -s1 * (a1 * abs_s2) - f_hat
    else:
        n = -f_hat
    n = n + dx3d - s["eta2"] * ca.sign(s2) * ca.sqrt(abs_s2) + s["v"]
    return n, g_hat_casadi(sym, n, v1, v2), s1, s2


def stabc_casadi(s: Mapping[str, Any], opts: Mapping[str, str]) -> tuple[Any, ...]:
    """SPEC §3.2 on CasADi symbols: (u_cmd, s1, s2, (v_next,))."""
    import casadi as ca

    n, gh, s1, s2 = stabc_numerator_casadi(s, opts)
    return n / gh, s1, s2, (s["v"] - s["eta3"] * ca.sign(s2) * s["sample_time"],)


SPEC = ControllerSpec(
    name="stabc",
    label="STABC",
    color="#1f5fbf",
    description="super-twisting backstepping controller (SPEC §3.2)",
    gains=STABC_GAINS,
    derived=(EPS,),
    options=(CROSS_TERM,),
    row_names=ROW_NAMES,
    row=stabc_row,
    law=stabc_law,
    casadi_law=stabc_casadi,
    state=(("v", "rad/s^3"),),
    paper=PAPER,
    example=EXAMPLE,
    validate=validate_stabc,
    c_conditions=c_conditions_stabc,
    checks=CHECKS,
    certificate=("outer", "lmi"),
    constraints=CONSTRAINTS,
)
