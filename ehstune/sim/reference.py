"""Reference trajectory (SPEC §2): θd = a·sin(w·t) and its analytic derivatives."""

from __future__ import annotations

import math
from typing import Literal

import numba as nb
import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class Reference(BaseModel):
    """Sinusoidal position reference; amplitude in degrees at the interface, SI inside."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    kind: Literal["sine"] = "sine"
    amplitude_deg: float = Field(17.0, gt=0.0, le=45.0, allow_inf_nan=False)
    frequency: float = Field(10.0, gt=0.0, le=1000.0, allow_inf_nan=False)  # rad/s

    @property
    def amplitude(self) -> float:
        """Amplitude [rad]."""
        return math.radians(self.amplitude_deg)

    def evaluate(self, t: np.ndarray) -> np.ndarray:
        """θd and its first three derivatives at times ``t`` [s]; shape (4, len(t)), SI."""
        t = np.asarray(t, dtype=np.float64)
        out = np.empty((4, t.size))
        for i in range(t.size):
            out[:, i] = reference_sine(t.flat[i], self.amplitude, self.frequency)
        return out


@nb.njit(cache=True, inline="always")
def reference_sine(t: float, amp: float, w: float) -> tuple[float, float, float, float]:
    """(θd, θ̇d, θ̈d, θd⁽³⁾) of a·sin(w·t) in rad, rad/s, rad/s², rad/s³."""
    s = math.sin(w * t)
    c = math.cos(w * t)
    return amp * s, amp * w * c, -amp * w * w * s, -amp * w * w * w * c
