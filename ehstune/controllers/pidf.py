"""PIDF: PID on the angle with velocity feed-forward and load-pressure feedback (SPEC §3.7).

With e = θ − θd and K_q = kt·√((Ps − Pr)/2) (nominal flow gain at mid pressure):
u_cmd = kff·A·θ̇d/K_q − kp·e − ki·z − kd·(ω − θ̇d) − kpl·(P1 − P2)/(Ps − Pr), u = clip(u_cmd);
z ← z + e·Ts after u, except while |u_cmd| > u_max and −ki·e has the sign of u_cmd
(conditional integration). No analytic stability certificate: simulation only. Its two
diagnostic outputs are e [rad] and ė = ω − θ̇d [rad/s].
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numba as nb

from ..sim.plant import sgn
from .base import ControllerSpec, Gain
from .outer import A_, KT_, PR_, PS_, TS_, UMAX_

# Default search ranges from 512 random gain sets on studies/quickstart.toml (max over its 8
# scenarios): the RMS error stays within 2x the best (0.085 deg, set by the saturating
# scenario) for kp 500-2e4 V/rad, ki 1e3-5e6, kd 0.2-100, kff 0-1.5, kpl 0-30 V, with the
# chattering spread over four decades inside that region.
GAINS: tuple[Gain, ...] = (
    Gain("kp", "V/rad", (100.0, 3e4, "log"), inclusive=True, description="proportional gain"),
    Gain("ki", "V/(rad*s)", (10.0, 1e7, "log"), inclusive=True, description="integral gain"),
    Gain("kd", "V*s/rad", (0.1, 300.0, "log"), inclusive=True, description="derivative gain"),
    Gain("kff", "1", (0.0, 1.5, "lin"), inclusive=True, description="velocity feed-forward"),
    Gain("kpl", "V", (0.0, 50.0, "lin"), inclusive=True, description="load-pressure feedback"),
)
ROW_NAMES: tuple[str, ...] = ("kp", "ki", "kd", "kff", "kpl")


def pidf_row(g: Mapping[str, float], opts: Mapping[str, str]) -> tuple[float, ...]:
    return (g["kp"], g["ki"], g["kd"], g["kff"], g["kpl"])


@nb.njit(cache=True, inline="always")
def pidf_law(
    x: tuple[float, float, float, float],
    r: tuple[float, float, float, float],
    g: tuple[float, ...],
    z: tuple[float],
    p: tuple[float, ...],
) -> tuple[float, float, float, tuple[float]]:
    """SPEC §3.7; state z = (∫e dt,) [rad·s]. See :mod:`ehstune.controllers.base`."""
    kp, ki, kd, kff, kpl = g
    Ps, Pr = p[PS_], p[PR_]
    kq = p[KT_] * math.sqrt(0.5 * (Ps - Pr))
    e = x[0] - r[0]
    de = x[1] - r[1]
    u_cmd = kff * p[A_] * r[1] / kq - kp * e - ki * z[0] - kd * de - kpl * (x[2] - x[3]) / (Ps - Pr)
    hold = (abs(u_cmd) > p[UMAX_]) & (sgn(-ki * e) == sgn(u_cmd))
    return u_cmd, e, de, (z[0] if hold else z[0] + e * p[TS_],)


def pidf_casadi(s: Mapping[str, Any], opts: Mapping[str, str]) -> tuple[Any, ...]:
    """SPEC §3.7 on CasADi symbols: (u_cmd, e, ė, (z_next,))."""
    import casadi as ca

    Ps, Pr = s["Ps"], s["Pr"]
    kq = s["kt"] * ca.sqrt(0.5 * (Ps - Pr))
    e = s["theta"] - s["theta_d"]
    de = s["omega"] - s["theta_d1"]
    u_cmd = (
        s["kff"] * s["A"] * s["theta_d1"] / kq
        - s["kp"] * e
        - s["ki"] * s["z"]
        - s["kd"] * de
        - s["kpl"] * (s["p1"] - s["p2"]) / (Ps - Pr)
    )
    hold = ca.logic_and(ca.fabs(u_cmd) > s["u_max"], ca.sign(-s["ki"] * e) == ca.sign(u_cmd))
    return u_cmd, e, de, (ca.if_else(hold, s["z"], s["z"] + e * s["sample_time"]),)


SPEC = ControllerSpec(
    name="pidf",
    label="PIDF",
    color="#7a7a7a",
    description="PID + velocity feed-forward + load-pressure feedback (SPEC §3.7)",
    gains=GAINS,
    row_names=ROW_NAMES,
    row=pidf_row,
    law=pidf_law,
    casadi_law=pidf_casadi,
    state=(("z", "rad*s"),),
    example={"kp": 1800.0, "ki": 1.3e5, "kd": 5.0, "kff": 1.1, "kpl": 4.5},
    checks=(),  # no analytic certificate: reports say "simulation only"
    diagnostics=("e", "de"),
)
