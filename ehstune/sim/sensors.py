"""Sensor models (SPEC §10): what the controller reads at t_k instead of the true state.

- θm = q·round(θ/q) + σ_θ·n: an encoder of resolution q [rad] (q = 0: exact), rounding half
  away from zero (C99 ``round``, so the exported C code can reproduce it bit for bit);
- ωm: ``exact`` gives ω + σ_ω·n; ``difference`` gives the first-order low-pass of the
  backward difference of θm, ωm_k = ωm_{k−1} + α·((θm_k − θm_{k−1})/Ts − ωm_{k−1}) with
  α = 1 − exp(−2π·f_ω·Ts), ωm_0 = 0 and θm_{−1} = θm_0;
- Pm_i = P_i + σ_P·n.

n is a standard normal of the scenario's counter-based stream (:mod:`ehstune.sim.noise`),
channel j of sample k at counter ``k·N_CHANNELS + j``. The functions are scalar and
branch-free so that the kernel's lane loops stay vectorisable.
"""

from __future__ import annotations

import math
from typing import Literal

import numba as nb
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .noise import N_CHANNELS, normal

#: Largest supported ``delay_samples`` (the per-lane delay buffer of the kernel).
MAX_DELAY = 16
#: Finest encoder resolution [rad]: 2π/1e-9 ≈ 6e9 counts per turn, beyond 32-bit encoders.
#: The kernel rounds θ/q with ``math.floor`` (an int64 in numba): with q ≥ 1e-9 rad every
#: angle below the divergence limit stays far inside the int64 range, where 1e-20 wrapped.
MIN_ENCODER_RESOLUTION = 1e-9


class Sensors(BaseModel):
    """The ``[sensors]`` section (SPEC §10): what the law reads and how late it acts."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    # rad, 0 = exact, else at least MIN_ENCODER_RESOLUTION (θ/q must stay an int64 count)
    encoder_resolution: float = Field(0.0, ge=0.0, le=0.1, allow_inf_nan=False)
    speed: Literal["exact", "difference"] = "exact"
    speed_filter_hz: float = Field(1000.0, gt=0.0, le=1e7, allow_inf_nan=False)  # Hz
    theta_noise: float = Field(0.0, ge=0.0, le=1.0, allow_inf_nan=False)  # rad
    omega_noise: float = Field(0.0, ge=0.0, le=1e3, allow_inf_nan=False)  # rad/s
    pressure_noise: float = Field(0.0, ge=0.0, le=1e7, allow_inf_nan=False)  # Pa
    delay_samples: int = Field(0, ge=0, le=MAX_DELAY)  # computation delay [samples]

    @model_validator(mode="after")
    def _check(self) -> Sensors:
        q = self.encoder_resolution
        if 0.0 < q < MIN_ENCODER_RESOLUTION:
            raise ValueError(
                f"encoder_resolution must be 0 (exact) or at least {MIN_ENCODER_RESOLUTION:g} "
                f"rad (got {q!r})"
            )
        return self

    @property
    def noisy(self) -> bool:
        return self.theta_noise > 0.0 or self.omega_noise > 0.0 or self.pressure_noise > 0.0

    @property
    def noise_mask(self) -> int:
        """Noisy channels the law reads: 1 θ, 2 ω (only with speed "exact"), 4 pressures."""
        om = self.omega_noise > 0.0 and self.speed == "exact"
        return (
            (1 if self.theta_noise > 0.0 else 0)
            | (2 if om else 0)
            | (4 if self.pressure_noise > 0.0 else 0)
        )

    @property
    def active(self) -> bool:
        """Whether the law reads anything but the exact state."""
        return self.encoder_resolution > 0.0 or self.noisy or self.speed == "difference"

    def to_array(self, ts: float, hf_cutoff_hz: float) -> np.ndarray:
        """The kernel's sensor row (``ehstune.sim.effects.SENSOR_COLUMNS``) for period ``ts``."""
        return np.array(
            [
                self.encoder_resolution,
                self.theta_noise,
                self.omega_noise,
                self.pressure_noise,
                1.0 if self.noisy else 0.0,
                1.0 if self.speed == "difference" else 0.0,
                speed_filter_alpha(self.speed_filter_hz, ts),
                ts,
                1.0 / (1.0 + 2.0 * math.pi * hf_cutoff_hz * ts),
            ]
        )


@nb.njit(cache=True, inline="always")
def round_half_away(x: float) -> float:
    """Nearest integer, halves away from zero (C99 ``round``).

    ``a − floor(a)`` is exact in binary floating point, so unlike ``floor(a + 0.5)`` this does
    not round 0.49999999999999994 up.
    """
    a = abs(x)
    f = math.floor(a)
    return math.copysign(f + (1.0 if a - f >= 0.5 else 0.0), x)


@nb.njit(cache=True, inline="always")
def quantise(x: float, q: float) -> float:
    """``x`` on a grid of step ``q`` (q > 0) or ``x`` itself (q = 0)."""
    on = q > 0.0
    qq = q if on else 1.0
    return qq * round_half_away(x / qq) if on else x


@nb.njit(cache=True, inline="always")
def speed_filter_alpha(f_hz: float, ts: float) -> float:
    """α = 1 − exp(−2π·f·Ts) of the speed low-pass."""
    return 1.0 - math.exp(-2.0 * math.pi * f_hz * ts)


@nb.njit(cache=True, inline="always")
def draw(key: np.uint64, k: int) -> tuple[float, float, float, float]:
    """The four standard normals of sample ``k`` (channels θ, ω, P1, P2) of stream ``key``."""
    c = np.uint64(k) * np.uint64(N_CHANNELS)
    return (
        normal(key, c),
        normal(key, c + np.uint64(1)),
        normal(key, c + np.uint64(2)),
        normal(key, c + np.uint64(3)),
    )


@nb.njit(cache=True, inline="always")
def measure_with(
    theta: float, omega: float, p1: float, p2: float, n0: float, n1: float, n2: float,
    n3: float, q: float, sig_theta: float, sig_omega: float, sig_p: float, by_difference: bool,
    alpha: float, ts: float, theta_m_prev: float, omega_m_prev: float,
) -> tuple[float, float, float, float]:  # fmt: skip
    """:func:`measure` with the sample's normals ``n0`` … ``n3`` given (branch-free)."""
    thm = quantise(theta, q) + sig_theta * n0
    prev = thm if theta_m_prev != theta_m_prev else theta_m_prev
    raw = (thm - prev) / ts
    om_diff = omega_m_prev + alpha * (raw - omega_m_prev)
    omm = om_diff if by_difference else omega + sig_omega * n1
    return thm, omm, p1 + sig_p * n2, p2 + sig_p * n3


@nb.njit(cache=True, inline="always")
def measure(
    theta: float,
    omega: float,
    p1: float,
    p2: float,
    k: int,
    key: np.uint64,
    q: float,
    sig_theta: float,
    sig_omega: float,
    sig_p: float,
    noisy: bool,
    by_difference: bool,
    alpha: float,
    ts: float,
    theta_m_prev: float,
    omega_m_prev: float,
) -> tuple[float, float, float, float]:
    """Measurements (θm, ωm, P1m, P2m) at sample ``k`` (SI units).

    ``theta_m_prev`` and ``omega_m_prev`` are the previous sample's θm and ωm; at k = 0 pass
    NaN for ``theta_m_prev`` (θm_{−1} = θm_0) and 0 for ``omega_m_prev``. ``noisy`` False
    skips the draws (all σ are 0), which gives the same bits as σ·n = 0.
    """
    n0 = n1 = n2 = n3 = 0.0
    if noisy:
        n0, n1, n2, n3 = draw(key, k)
    return measure_with(
        theta, omega, p1, p2, n0, n1, n2, n3, q, sig_theta, sig_omega, sig_p, by_difference,
        alpha, ts, theta_m_prev, omega_m_prev,
    )  # fmt: skip
