"""Segments of a log and their initial states, and the weighted residuals they give.

A log is cut into segments of ``segment_s`` seconds (the last one takes the remainder); each
segment's initial state is a free variable of the fit, first guessed from the measurements:
θ measured, ω logged or the slope of θ over the segment's first 5 ms, P1/P2 measured (the
mid pressure when not logged), x_v = u, ẋ_v = 0 (replaced by the valve run from rest in
:func:`ehstune.identify.problem.valve_guess`). The states are scaled for the solver:
θ [rad] and ω [rad/s] as they are, pressures as (P − Pm)/Ph with Pm, Ph the mid pressure and
half the supply span, x_v [V], ẋ_v/ω_v [V].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .logs import RigLog
from .model import CHANNELS, PlantModel

#: Window [s] of the first guess of ω from the slope of θ.
SLOPE_WINDOW_S = 5e-3


def segment_starts(n: int, ts: float, segment_s: float) -> np.ndarray:
    """Boundaries (S+1,) of the segments of ``n`` samples; a short tail joins the last one."""
    m = max(round(segment_s / ts), 2)
    starts = list(range(0, n, m))
    if len(starts) > 1 and n - starts[-1] < m // 2:
        starts.pop()
    return np.array([*starts, n], dtype=np.int64)


@dataclass(frozen=True)
class StateScale:
    """Scaling of the segment states (see the module docstring)."""

    p_mid: float  # Pa
    p_half: float  # Pa
    omega_v: float  # rad/s (1 with the ideal valve)
    n_state: int

    @classmethod
    def of(cls, model: PlantModel, omega_v: float, n_state: int | None = None) -> StateScale:
        """``n_state``: decision states per segment (default the model's)."""
        ps, pr = float(model.consts[4]), float(model.consts[5])
        n = model.n_state if n_state is None else n_state
        return cls(0.5 * (ps + pr), 0.5 * (ps - pr), max(omega_v, 1.0), n)

    def to_scaled(self, x: np.ndarray) -> np.ndarray:
        """Physical states (S, 6) → scaled decision variables (S, n_state)."""
        z = x[:, : self.n_state].copy()
        z[:, 2:4] = (x[:, 2:4] - self.p_mid) / self.p_half
        if self.n_state > 5:
            z[:, 5] = x[:, 5] / self.omega_v
        return z

    def to_physical(self, z: np.ndarray) -> np.ndarray:
        """Scaled (S, n_state) → physical states (S, 6), the unused valve states 0."""
        x = np.zeros((z.shape[0], 6))
        x[:, : self.n_state] = z
        x[:, 2:4] = self.p_mid + self.p_half * z[:, 2:4]
        if self.n_state > 5:
            x[:, 5] = z[:, 5] * self.omega_v
        return x

    def bounds(self, n_seg: int) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the scaled states: pressures in [Pr, Ps], the rest free."""
        lo = np.full((n_seg, self.n_state), -np.inf)
        hi = np.full((n_seg, self.n_state), np.inf)
        lo[:, 2:4], hi[:, 2:4] = -1.0, 1.0
        return lo.ravel(), hi.ravel()


def guess_states(log: RigLog, starts: np.ndarray) -> np.ndarray:
    """First guess (S, 6) of each segment's physical initial state from the measurements."""
    n_seg = starts.size - 1
    x = np.zeros((n_seg, 6))
    w = max(round(SLOPE_WINDOW_S / log.ts), 2)
    for s in range(n_seg):
        k0, k1 = int(starts[s]), int(starts[s + 1])
        x[s, 0] = log.theta[k0]
        if log.omega is not None:
            x[s, 1] = log.omega[k0]
        else:
            kk = min(k0 + w, k1)
            tt = log.t[k0:kk]
            x[s, 1] = float(np.polyfit(tt - tt[0], log.theta[k0:kk], 1)[0]) if kk - k0 > 1 else 0.0
        if log.p1 is not None and log.p2 is not None:
            x[s, 2], x[s, 3] = log.p1[k0], log.p2[k0]
        x[s, 4] = log.u[max(k0 - 1, 0)]
    return x


def fill_mid_pressure(x: np.ndarray, scale: StateScale, log: RigLog) -> np.ndarray:
    """Without logged pressures the initial pressures start at the mid pressure."""
    if not log.has_pressures:
        x[:, 2:4] = scale.p_mid
    return x


def used_channels(log: RigLog, use_omega: bool) -> tuple[int, ...]:
    """Columns of :data:`CHANNELS` that enter the residual of ``log``."""
    out = [0]
    if use_omega and log.omega is not None:
        out.append(1)
    if log.has_pressures:
        out += [2, 3]
    return tuple(out)


def measured(log: RigLog, ch: int) -> np.ndarray:
    y = log.channel(CHANNELS[ch])
    assert y is not None
    return y


def fit_percent(y: np.ndarray, yhat: np.ndarray) -> float:
    """100·(1 − ‖y − ŷ‖/‖y − mean(y)‖) (SPEC §12); −inf for a diverged prediction."""
    if not np.isfinite(yhat).all():
        return -math.inf
    den = float(np.linalg.norm(y - y.mean()))
    return 100.0 * (1.0 - float(np.linalg.norm(y - yhat)) / den) if den > 0 else math.nan
