"""STABC and BSMC control laws (SPEC §3) and their gain sets.

Both laws share the corrected backstepping outer loop of SPEC §3.1. The scalar law
:func:`control_law` is the single definition used by the batch kernel; it is branch-free
(selects, min/max, products with 0/1 flags) so that LLVM vectorises it across runs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from types import MappingProxyType
from typing import Annotated, Literal

import numba as nb
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..sim.plant import PlantParams, sgn

Controller = Literal["bsmc", "stabc"]
CONTROLLERS: tuple[Controller, ...] = ("bsmc", "stabc")

_Gain = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]


class _Gains(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", strict=True, populate_by_name=True)

    c: _Gain  # 1/s, sliding-surface slope
    k1: _Gain  # 1/s, outer-loop linear gain
    eta1: _Gain  # rad/s², outer-loop switching gain

    def to_dict(self) -> dict[str, float]:
        """Gains by their SPEC §3.4 names, derived ones (``eps``) included."""
        return {k: float(v) for k, v in self.model_dump(by_alias=True).items() if k != "cross_term"}


class StabcGains(_Gains):
    """Gains of the super-twisting backstepping controller (SPEC §3.2); ε = η3/(2η2) derived."""

    kind: Literal["stabc"] = Field("stabc", exclude=True)
    eta2: _Gain
    eta3: _Gain
    lambda_: _Gain = Field(alias="lambda")
    cross_term: Literal["paper", "none"] = "paper"

    @model_validator(mode="after")
    def _check_den(self) -> StabcGains:
        if self.cross_term == "paper" and not self.cross_denominator > 0.0:
            raise ValueError("lambda + 4*eps^2 - 2*eps must be positive for the paper cross term")
        return self

    @property
    def eps(self) -> float:
        """ε = η3 / (2·η2) (SPEC §3.2)."""
        return self.eta3 / (2.0 * self.eta2)

    @property
    def cross_denominator(self) -> float:
        """λ + 4ε² − 2ε, the cross-term denominator of paper eq. 16."""
        e = self.eps
        return self.lambda_ + 4.0 * e * e - 2.0 * e

    def to_dict(self) -> dict[str, float]:
        d = super().to_dict()
        d["eps"] = self.eps
        return d

    def to_row(self) -> np.ndarray:
        """Kernel gain row, see :data:`GAIN_ROW`."""
        cross = 1.0 / self.cross_denominator if self.cross_term == "paper" else 0.0
        return np.array([self.c, self.k1, self.eta1, self.eta2, self.eta3, 0.0, cross, 0.0, 1.0])


class BsmcGains(_Gains):
    """Gains of the backstepping sliding-mode controller (SPEC §3.3)."""

    kind: Literal["bsmc"] = Field("bsmc", exclude=True)
    eta2: _Gain
    k2: float = Field(0.0, ge=0.0, allow_inf_nan=False)

    def to_row(self) -> np.ndarray:
        """Kernel gain row, see :data:`GAIN_ROW`."""
        return np.array([self.c, self.k1, self.eta1, self.eta2, 0.0, 1.0, 0.0, self.k2, 0.0])


Gains = StabcGains | BsmcGains

#: Columns of a kernel gain row: the uniform law
#: N = −s1·(a0 + a1·|s2|) − f̂ + ẋ3d − η2·sgn(s2)·(st·√|s2| + 1 − st) − k2·s2 + v.
GAIN_ROW: tuple[str, ...] = ("c", "k1", "eta1", "eta2", "eta3", "a0", "a1", "k2", "st")

GAIN_NAMES: Mapping[Controller, tuple[str, ...]] = MappingProxyType({
    "stabc": ("c", "k1", "eta1", "eta2", "eta3", "lambda"),
    "bsmc": ("c", "k1", "eta1", "eta2", "k2"),
})  # fmt: skip

#: SI unit of every gain (derived ε included), as the report prints it.
GAIN_UNITS: Mapping[Controller, Mapping[str, str]] = MappingProxyType({
    "stabc": MappingProxyType({"c": "1/s", "k1": "1/s", "eta1": "rad/s^2",
                               "eta2": "rad^0.5/s^2", "eta3": "rad/s^4", "lambda": "1",
                               "eps": "1"}),
    "bsmc": MappingProxyType({"c": "1/s", "k1": "1/s", "eta1": "rad/s^2", "eta2": "rad/s^3",
                              "k2": "1/s"}),
})  # fmt: skip

#: Read-only; copy with ``dict(PAPER_GAINS[c])`` to modify.
PAPER_GAINS: Mapping[Controller, Mapping[str, float]] = MappingProxyType({
    "stabc": MappingProxyType(
        {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e9, "eta3": 5e7, "lambda": 1.0475}
    ),
    "bsmc": MappingProxyType({"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 5e10}),
})  # fmt: skip


def make_gains(
    controller: Controller, values: dict[str, float], cross_term: str = "paper"
) -> Gains:
    """Validated gains of ``controller`` from a ``{name: value}`` mapping (SPEC §3.4 names).

    Raises ``pydantic.ValidationError`` for unknown, missing or out-of-range gains; ``eps`` is
    rejected because it is derived.
    """
    vals = {
        k: float(v) if isinstance(v, int) and not isinstance(v, bool) else v
        for k, v in values.items()
    }
    if controller == "stabc":
        return StabcGains.model_validate({**vals, "cross_term": cross_term})
    if controller == "bsmc":
        return BsmcGains.model_validate(vals)
    raise ValueError(f"unknown controller {controller!r} (expected one of {CONTROLLERS})")


def paper_gains(controller: Controller, cross_term: str = "paper") -> Gains:
    """The paper's gains (SPEC §3.2, §3.3)."""
    return make_gains(controller, dict(PAPER_GAINS[controller]), cross_term)


def g_floor(p: PlantParams) -> float:
    """Floor of ĝ: 1 % of ĝ at θ = 0, P1 = P2 = (Ps+Pr)/2 (SPEC §3.1) [rad/s³/V]."""
    half = math.sqrt(0.5 * (p.Ps - p.Pr))
    return 0.01 * p.beta * p.A / p.I * p.kt * (half / p.V01 + half / p.V02)


@nb.njit(cache=True, inline="always")
def control_law(
    theta: float,
    omega: float,
    p1: float,
    p2: float,
    thd: float,
    thd1: float,
    thd2: float,
    thd3: float,
    v: float,
    c: float,
    k1: float,
    eta1: float,
    eta2: float,
    a0: float,
    a1: float,
    k2: float,
    st: float,
    A: float,
    I: float,
    B: float,
    V01: float,
    V02: float,
    Ps: float,
    Pr: float,
    kt: float,
    beta: float,
    gmin: float,
) -> tuple[float, float, float]:
    """Unclipped valve command u_cmd [V] and the surfaces s1 [rad/s], s2 [rad/s²] (SPEC §3).

    Measurements θ, ω, P1, P2; reference θd and its three derivatives; STABC integrator
    state ``v``; one gain row (see :data:`GAIN_ROW`); nominal plant parameters; ĝ floor.
    """
    b_i = B / I
    e = theta - thd
    de = omega - thd1
    s1 = de + c * e
    x3 = A * (p1 - p2) / I
    x3d = b_i * omega + thd2 - c * de - k1 * s1 - eta1 * sgn(s1)
    s2 = x3 - x3d
    acc = x3 - b_i * omega
    dx3d = b_i * acc + thd3 - c * (acc - thd2) - k1 * (acc - thd2 + c * de)
    v1 = V01 + A * theta
    v2 = V02 - A * theta
    f_hat = -omega * beta * A * A / I * (1.0 / v1 + 1.0 / v2)
    abs_s2 = abs(s2)
    sg2 = sgn(s2)
    n = (
        -s1 * (a0 + a1 * abs_s2)
        - f_hat
        + dx3d
        - eta2 * sg2 * (st * math.sqrt(abs_s2) + (1.0 - st))
        - k2 * s2
        + v
    )
    pos = n >= 0.0
    dp1 = (Ps - p1) if pos else (p1 - Pr)
    dp2 = (p2 - Pr) if pos else (Ps - p2)
    g = beta * A / I * kt * (math.sqrt(max(dp1, 0.0)) / v1 + math.sqrt(max(dp2, 0.0)) / v2)
    g = max(g, gmin)
    return n / g, s1, s2
