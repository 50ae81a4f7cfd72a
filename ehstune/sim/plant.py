"""The electro-hydraulic rotary actuator (SPEC §1): parameters and right-hand side.

State ``x = (theta, omega, P1, P2)`` in rad, rad/s, Pa, Pa. Everything is SI.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import numba as nb
import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    model_serializer,
    model_validator,
)

#: Admissible range [low, high] of each parameter: a factor 10³ either side of the nominal
#: value of SPEC §1 (B, Pr and the leakage coefficients may also be 0, and c1..c3 have either
#: sign up to 10³ times the nominal magnitude), 1 bar ≤ Ps ≤ 10 kbar, and u_max up to 1e12 V
#: (an unsaturated valve). Everything inside is a conceivable actuator; outside, the numbers
#: of the stability checks overflow.
PLANT_RANGES: dict[str, tuple[float, float]] = {
    "A": (1.2e-7, 1.2e-1),
    "I": (3.27e-4, 327.0),
    "B": (0.0, 4e4),
    "V01": (1.15e-7, 1.15e-1),
    "V02": (1.15e-7, 1.15e-1),
    "Ps": (1e5, 1e9),
    "Pr": (0.0, 3e8),
    "kt": (2.16e-11, 2.16e-5),
    "beta": (1.25e6, 1.25e12),
    "c1": (-7.6952e-17, 7.6952e-17),
    "c2": (-2.7594e-9, 2.7594e-9),
    "c3": (-2e-3, 2e-3),
    "u_max": (1e-2, 1e12),  # up to "no saturation", as analyses of the unclipped law use
}


def _strict_int(v: Any) -> Any:
    """An integer only: a Literal of ints alone takes ``true`` as 1 and ``1.0`` as 1."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"must be an integer (got {v!r})")
    return v


class PlantParams(BaseModel):
    """Nominal plant parameters (SPEC §1 table; ``A`` corrected to 1.2e-4 m³/rad), each in
    its :data:`PLANT_RANGES` interval."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    A: float = Field(1.2e-4, gt=0.0, allow_inf_nan=False)  # m³/rad, radian displacement
    I: float = Field(0.327, gt=0.0, allow_inf_nan=False)  # kg·m², load inertia
    B: float = Field(40.0, ge=0.0, allow_inf_nan=False)  # N·m·s/rad, viscous friction
    V01: float = Field(1.15e-4, gt=0.0, allow_inf_nan=False)  # m³, chamber 1 volume at theta = 0
    V02: float = Field(1.15e-4, gt=0.0, allow_inf_nan=False)  # m³, chamber 2 volume at theta = 0
    Ps: float = Field(100e5, gt=0.0, allow_inf_nan=False)  # Pa, supply pressure
    Pr: float = Field(3e5, ge=0.0, allow_inf_nan=False)  # Pa, return (tank) pressure
    kt: float = Field(2.16e-8, gt=0.0, allow_inf_nan=False)  # m³/s/V/√Pa, valve flow gain
    beta: float = Field(1.25e9, gt=0.0, allow_inf_nan=False)  # Pa, bulk modulus
    c1: float = Field(-7.6952e-20, allow_inf_nan=False)  # m³/s/Pa², leakage
    c2: float = Field(2.7594e-12, allow_inf_nan=False)  # m³/s/Pa, leakage
    c3: float = Field(-0.2e-5, allow_inf_nan=False)  # m³/s, leakage
    u_max: float = Field(10.0, gt=0.0, allow_inf_nan=False)  # V, valve command limit
    # servo-valve dynamics (SPEC §10), 0 = ideal; an integer, never true/false or 1.0
    valve_order: Annotated[Literal[0, 1, 2], BeforeValidator(_strict_int)] = 0
    # spool stops and slew-rate limit of a dynamic valve (SPEC §10); None = unbounded
    spool_limit: float | None = Field(None, gt=0.0, allow_inf_nan=False)  # V, |x_v| ≤ it
    valve_rate_limit: float | None = Field(None, gt=0.0, allow_inf_nan=False)  # V/s, |ẋ_v|

    @model_validator(mode="after")
    def _check_pressures(self) -> PlantParams:
        for name, (lo, hi) in PLANT_RANGES.items():
            if not lo <= getattr(self, name) <= hi:
                raise ValueError(f"{name} must be in the physical range [{lo:g}, {hi:g}]")
        if not self.Pr < self.Ps:
            raise ValueError("Pr must be below Ps")
        for name in ("spool_limit", "valve_rate_limit"):
            if getattr(self, name) is not None and self.valve_order == 0:
                raise ValueError(f"{name} needs a dynamic valve (valve_order = 1 or 2)")
        # A stroke shorter than the command range would make the law's clip at u_max a lie
        # (the flow saturates earlier, and the law's ĝ does not know it): refused, not
        # warned about. A rig whose spool stops below u_max has that stop as its u_max.
        if self.spool_limit is not None and self.spool_limit < self.u_max:
            raise ValueError(
                f"spool_limit ({self.spool_limit:g} V) must be at least u_max "
                f"({self.u_max:g} V); a valve that stops earlier has u_max = spool_limit"
            )
        return self

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler) -> dict[str, object]:
        """The ideal valve and unset valve limits are not written out, so files of earlier
        plants keep their bytes."""
        d: dict[str, object] = handler(self)
        if d.get("valve_order") == 0:
            del d["valve_order"]
        for name in ("spool_limit", "valve_rate_limit"):
            if d.get(name, 0.0) is None:
                del d[name]
        return d

    @property
    def valve_limits(self) -> tuple[float, float] | None:
        """(spool limit [V], rate limit [V/s]) of a dynamic valve with either set, +inf for
        the one not set; None without any (the loops then compile without them)."""
        if self.valve_order == 0 or (self.spool_limit is None and self.valve_rate_limit is None):
            return None
        inf = math.inf
        xs, vs = self.spool_limit, self.valve_rate_limit
        return (inf if xs is None else xs, inf if vs is None else vs)

    @property
    def theta_limit(self) -> float:
        """Divergence limit on |theta| [rad]: 0.9·min(V01, V02)/A (SPEC §1 says V01; the
        smaller chamber empties first, and the two agree for the paper's actuator)."""
        return 0.9 * min(self.V01, self.V02) / self.A

    def to_array(self) -> np.ndarray:
        """Parameters packed for the kernel, in the order of :data:`PLANT_FIELDS`, shape (13,)."""
        return np.array([getattr(self, k) for k in PLANT_FIELDS], dtype=np.float64)

    def hydraulic_frequency_hz(self) -> float:
        """Undamped hydraulic natural frequency at mid-stroke [Hz]."""
        k_h = self.beta * self.A**2 * (1.0 / self.V01 + 1.0 / self.V02)
        return math.sqrt(k_h / self.I) / (2.0 * math.pi)


PLANT_FIELDS: tuple[str, ...] = (
    "A",
    "I",
    "B",
    "V01",
    "V02",
    "Ps",
    "Pr",
    "kt",
    "beta",
    "c1",
    "c2",
    "c3",
    "u_max",
)

#: Relative parametric errors of the true plant that a scenario may carry (SPEC §1).
RELATIVE_FIELDS: tuple[str, ...] = ("beta", "kt", "I", "B", "V0")


def initial_state(p: PlantParams) -> np.ndarray:
    """Initial state (SPEC §1): theta = omega = 0, both pressures at (Ps + Pr)/2. Shape (4,)."""
    pm = 0.5 * (p.Ps + p.Pr)
    return np.array([0.0, 0.0, pm, pm])


@nb.njit(cache=True, inline="always")
def sgn(x: float) -> float:
    """Sign with sgn(0) = 0, branch-free."""
    return (1.0 if x > 0.0 else 0.0) - (1.0 if x < 0.0 else 0.0)


@nb.njit(cache=True, inline="always")
def plant_rhs(
    theta: float,
    omega: float,
    p1: float,
    p2: float,
    u: float,
    one_plus_df: float,
    leak: float,
    friction: float,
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
) -> tuple[float, float, float, float]:
    """Time derivative of the true plant (SPEC §1), branch-free so that it vectorises.

    ``u`` is the applied (clipped) valve command [V], ``one_plus_df`` = 1 + δ_f, ``leak`` the
    leakage scale κ_L, ``friction`` the Coulomb level F_c [rad/s²]. Returns
    (dθ/dt, dω/dt, dP1/dt, dP2/dt) in rad/s, rad/s², Pa/s, Pa/s.
    """
    pos = u >= 0.0
    dp1 = (Ps - p1) if pos else (p1 - Pr)
    dp2 = (p2 - Pr) if pos else (Ps - p2)
    q1 = kt * u * math.sqrt(max(dp1, 0.0))
    q2 = kt * u * math.sqrt(max(dp2, 0.0))
    pl = p1 - p2
    q_li = leak * (c1 * pl * pl + c2 * p2 + c3)
    v1 = V01 + A * theta
    v2 = V02 - A * theta
    disp = one_plus_df * A * omega
    # Divisions are the slowest vector instructions: 1/I is the same in the four RK4 stages
    # (LLVM computes it once) and β/V1, β/V2 share one division.
    domega = (A * pl - B * omega) * (1.0 / I) - friction * sgn(omega)
    b12 = beta / (v1 * v2)
    dp1dt = b12 * v2 * (q1 - disp - q_li)
    dp2dt = b12 * v1 * (-q2 + disp + q_li)
    return omega, domega, dp1dt, dp2dt
