"""The perturbations d1, d2 and ḋ2 of SPEC §6 along the reference trajectory, in closed form.

Along perfect tracking (θ = θd, ω = θ̇d, ω̇ = θ̈d) every scenario's perturbations are explicit
functions of time. With the controller's nominal model ẋ2 = x3 − (B/I)·ω + d1 and
ẋ3 = f̂ + ĝ·u + d2 (x3 = A·PL/I with the *nominal* I), the true plant of SPEC §1 gives

- the load pressure by inverse dynamics, A·PL = I_t·(θ̈d + F_c·sgn θ̇d) + B_t·θ̇d;
- d1 = θ̈d − A·PL/I + (B/I)·θ̇d  (= −F_c·sgn θ̇d without parametric errors);
- d2 = ẋ3r·(1 − r) − ρ·K·((1 + δ_f)·A·θ̇d + Q_LI) + K·A·θ̇d, where ẋ3r = A·ṖL/I,
  K = A·β·h/I and K_t = A·β_t·h_t/I with h = 1/V1 + 1/V2 (nominal resp. true volumes),
  ρ = kt/kt_t and r = ρ·K/K_t (= 1 without parametric errors, so d2 = δ_f·f̂ − K·Q_LI: the
  leakage as it enters the x3 channel of SPEC §1; the paper's d2 = Δf + Q_LI/I is not
  dimensionally consistent);
- ḋ2 by the chain rule (θd⁽⁴⁾ enters through P̈L).

The valve flow terms cancel exactly under the symmetric-pressure relation
P1 + P2 = Ps + Pr (P2 = (Ps + Pr − PL)/2, used for the leakage c2·P2 term and for the
reference command), so d2 does not depend on the valve branch (nor on the ĝ floor, inactive
at these pressures). d2 jumps where δ_f switches and, through the leakage, where the friction
reverses (θ̇d = 0); the impulses that a jumping x3r puts into ẋ3r are dropped like the
d/dt sgn(s1) impulse of SPEC §3.1. :mod:`ehstune.analysis.bounds` turns this into bounds and events.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..sim.plant import RELATIVE_FIELDS, PlantParams
from ..sim.reference import Reference
from ..sim.scenarios import ScenarioSet


def reference_derivatives(reference: Reference, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """θd, θ̇d, θ̈d, θd⁽³⁾, θd⁽⁴⁾ of the reference at ``t``, each shape of ``t``, SI."""
    return reference.derivatives(t)


class Perturbations(NamedTuple):
    """Perturbations along the reference, each shape (S, n)."""

    d1: np.ndarray  # rad/s²
    d2: np.ndarray  # rad/s³
    d2_dot: np.ndarray  # rad/s⁴
    u_ref: np.ndarray  # V, valve command the reference needs (unclipped)


def along_reference(
    plant: PlantParams,
    reference: Reference,
    sc: ScenarioSet,
    t: np.ndarray,
    delta_f: np.ndarray,
    sigma: np.ndarray | None = None,
) -> Perturbations:
    """d1, d2, ḋ2 and the reference command for the scenarios of ``sc`` at times ``t``.

    ``t`` has shape (n,) (common) or (S, n); ``delta_f`` broadcasts to (S, n) and is δ_f(t);
    ``sigma`` (same shape as ``t``) overrides sgn θ̇d, for one-sided limits at reversals.
    """
    p, A = plant, plant.A
    tt = t[None, :] if t.ndim == 1 else t
    th, om, al, je, sn = reference_derivatives(reference, tt)
    sg = np.sign(om) if sigma is None else (sigma[None, :] if sigma.ndim == 1 else sigma)
    rel = {n: sc.relative[:, j, None] for j, n in enumerate(RELATIVE_FIELDS)}
    i_t, b_t = p.I * (1.0 + rel["I"]), p.B * (1.0 + rel["B"])
    kt_t, beta_t = p.kt * (1.0 + rel["kt"]), p.beta * (1.0 + rel["beta"])
    kap, fc = sc.leakage_scale[:, None], sc.friction[:, None]
    # load pressure by inverse dynamics of the true mechanics, and its derivatives [Pa, /s, /s²]
    pl = (i_t * (al + fc * sg) + b_t * om) / A
    pl1 = (i_t * je + b_t * al) / A
    pl2 = (i_t * sn + b_t * je) / A
    x3r1, x3r2 = A * pl1 / p.I, A * pl2 / p.I
    # leakage Q_LI = κ_L·(c1·PL² + c2·P2 + c3) with P2 = (Ps + Pr − PL)/2 [m³/s, m³/s²]
    q = kap * (p.c1 * pl * pl + p.c2 * 0.5 * (p.Ps + p.Pr - pl) + p.c3)
    q1 = kap * (2.0 * p.c1 * pl * pl1 - 0.5 * p.c2 * pl1)
    # h = 1/V1 + 1/V2 and dh/dt, nominal and true volumes [1/m³, 1/(m³·s)]
    v1, v2 = p.V01 + A * th, p.V02 - A * th
    h, h1 = 1.0 / v1 + 1.0 / v2, A * om * (1.0 / v2**2 - 1.0 / v1**2)
    v1t, v2t = p.V01 * (1.0 + rel["V0"]) + A * th, p.V02 * (1.0 + rel["V0"]) - A * th
    ht, ht1 = 1.0 / v1t + 1.0 / v2t, A * om * (1.0 / v2t**2 - 1.0 / v1t**2)
    k, k1 = A * p.beta * h / p.I, A * p.beta * h1 / p.I
    rho = p.kt / kt_t
    r = rho * (p.beta / beta_t) * h / ht
    r1 = rho * (p.beta / beta_t) * (h1 * ht - h * ht1) / ht**2
    opdf = 1.0 + delta_f
    disp = opdf * A * om + q
    d2 = x3r1 * (1.0 - r) - rho * k * disp + k * A * om
    d2_dot = (
        x3r2 * (1.0 - r)
        - x3r1 * r1
        - rho * (k1 * disp + k * (opdf * A * al + q1))
        + k1 * A * om
        + k * A * al
    )
    # d1 = θ̈d − A·PL/I + (B/I)·θ̇d, written without the cancellation of the nominal case
    d1 = al * (1.0 - i_t / p.I) - i_t / p.I * fc * sg + (p.B - b_t) / p.I * om
    # valve command: g_t·u = ẋ3r + K_t·((1+δ_f)·A·ω + Q_LI), ΔP = (Ps − Pr − sgn(u)·PL)/2
    k_t = A * beta_t * ht / p.I
    flow = x3r1 + k_t * disp
    dp = 0.5 * (p.Ps - p.Pr - np.sign(flow) * pl)
    with np.errstate(divide="ignore", invalid="ignore"):
        u_ref = np.where(dp > 0.0, flow / (k_t * kt_t * np.sqrt(np.maximum(dp, 0.0))), np.inf)
    return Perturbations(d1, d2, d2_dot, np.where(flow == 0.0, 0.0, u_ref))
