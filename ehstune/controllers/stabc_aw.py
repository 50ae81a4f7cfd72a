"""STABC-AW: the STABC with a conditioned super-twisting integrator (SPEC §3.6).

Same gains, N and u_cmd = N/ĝ(sgn N) as the STABC, u = clip(u_cmd, ±u_max); only the
integrator changes: φ = |s2|^½·sgn(s2) + (N − ĝ·u)/η2, v ← v − η3·sgn(φ)·Ts (after u).
Unsaturated, ĝ·u = N: the excess is then taken as exactly 0 (in floating point N − ĝ·(N/ĝ)
leaves a rounding residue), so an unsaturated run is the STABC's bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numba as nb

from ..sim.plant import sgn
from .outer import TS_, UMAX_, clip_casadi
from .stabc import SPEC as STABC_SPEC
from .stabc import stabc_numerator, stabc_numerator_casadi


@nb.njit(cache=True, inline="always")
def stabc_aw_law(
    x: tuple[float, float, float, float],
    r: tuple[float, float, float, float],
    g: tuple[float, ...],
    z: tuple[float],
    p: tuple[float, ...],
) -> tuple[float, float, float, tuple[float]]:
    """SPEC §3.6; state z = (v,) [rad/s³]. See :mod:`ehstune.controllers.base`."""
    n, gh, s1, s2 = stabc_numerator(x, r, g, z[0], p)
    u_cmd = n / gh
    umax = p[UMAX_]
    u = min(max(u_cmd, -umax), umax)
    excess = (n - gh * u) if abs(u_cmd) > umax else 0.0
    phi = sgn(s2) * math.sqrt(abs(s2)) + excess / g[3]
    return u_cmd, s1, s2, (z[0] - g[4] * sgn(phi) * p[TS_],)


def stabc_aw_casadi(s: Mapping[str, Any], opts: Mapping[str, str]) -> tuple[Any, ...]:
    """SPEC §3.6 on CasADi symbols: (u_cmd, s1, s2, (v_next,))."""
    import casadi as ca

    n, gh, s1, s2 = stabc_numerator_casadi(s, opts)
    u_cmd = n / gh
    u = clip_casadi(dict(s), u_cmd)
    excess = ca.if_else(ca.fabs(u_cmd) > s["u_max"], n - gh * u, 0.0)
    phi = ca.sign(s2) * ca.sqrt(ca.fabs(s2)) + excess / s["eta2"]
    return u_cmd, s1, s2, (s["v"] - s["eta3"] * ca.sign(phi) * s["sample_time"],)


#: The STABC's spec with its own name, law and CasADi law: the gains, options, paper and
#: example gains, validation and checks are the STABC's (the checks hold in the unsaturated
#: region only).
SPEC = replace(
    STABC_SPEC,
    name="stabc_aw",
    label="STABC-AW",
    color="#2a9d8f",
    description="STABC with a conditioned (anti-windup) super-twisting integrator (SPEC §3.6)",
    law=stabc_aw_law,
    casadi_law=stabc_aw_casadi,
)
