"""BSMC: first-order sliding inner loop on the backstepping outer loop (SPEC §3.1, §3.3).

N = −s1 − f̂ + ẋ3d − k2·s2 − η2·sgn(s2) (k2 ≥ 0, default 0), u = N/ĝ(sgn N). No state.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numba as nb

from ..sim.plant import sgn
from .base import ControllerSpec, Gain
from .outer import g_hat, g_hat_casadi, outer_loop, outer_loop_casadi
from .stabc import STABC_GAINS

GAINS: tuple[Gain, ...] = (
    *STABC_GAINS[:3],
    Gain("eta2", "rad/s^3", (1e4, 1e8, "log"), description="switching gain"),
    Gain("k2", "1/s", (0.0, 0.0, "lin"), inclusive=True, default=0.0, description="linear gain"),
)
ROW_NAMES: tuple[str, ...] = ("c", "k1", "eta1", "eta2", "k2")
#: Paper gains (SPEC §3.3).
PAPER = {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 5e10}
_INNER = ("outer", "bsmc_inner")


def bsmc_row(g: Mapping[str, float], opts: Mapping[str, str]) -> tuple[float, ...]:
    return (g["c"], g["k1"], g["eta1"], g["eta2"], g["k2"])


@nb.njit(cache=True, inline="always")
def bsmc_law(
    x: tuple[float, float, float, float],
    r: tuple[float, float, float, float],
    g: tuple[float, ...],
    z: tuple[()],
    p: tuple[float, ...],
) -> tuple[float, float, float, tuple[()]]:
    """SPEC §3.3; no state. See :mod:`ehstune.controllers.base`."""
    s1, s2, dx3d, f_hat, v1, v2 = outer_loop(x, r, g[0], g[1], g[2], p)
    n = -s1 - f_hat + dx3d - g[3] * sgn(s2) - g[4] * s2
    return n / g_hat(n, x[2], x[3], v1, v2, p), s1, s2, z


def bsmc_casadi(s: Mapping[str, Any], opts: Mapping[str, str]) -> tuple[Any, ...]:
    """SPEC §3.3 on CasADi symbols: (u_cmd, s1, s2, ())."""
    import casadi as ca

    sym = dict(s)
    s1, s2, dx3d, f_hat, v1, v2 = outer_loop_casadi(sym, s["c"], s["k1"], s["eta1"])
    n = -s1 - f_hat + dx3d - s["eta2"] * ca.sign(s2) - s["k2"] * s2
    return n / g_hat_casadi(sym, n, v1, v2), s1, s2, ()


SPEC = ControllerSpec(
    name="bsmc",
    label="BSMC",
    color="#c8322b",
    description="backstepping sliding-mode controller (SPEC §3.3)",
    gains=GAINS,
    row_names=ROW_NAMES,
    row=bsmc_row,
    law=bsmc_law,
    casadi_law=bsmc_casadi,
    paper=PAPER,
    example={"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e6},
    checks=_INNER,
    certificate=_INNER,
    constraints={"paper": _INNER, "lmi": _INNER, "both": _INNER},
)
