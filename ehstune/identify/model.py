"""The open-loop plant driven by a logged command, in segments (SPEC §12).

The model is the true plant of SPEC §1 with the servo valve of SPEC §10: the right-hand side
is the kernel's own :func:`ehstune.sim.effects.rhs_effects` (no second copy of the
equations), integrated with classical RK4, ``substeps`` steps per sample, the logged ``u``
held over each sample (zero-order hold, as on the rig), the pressures clamped to [Pr, Ps]
after each step like the kernel does, and the valve's state projected onto its stops and
rate limit (SPEC §10; +inf when the plant has none, which leaves every bit as it was).
δ_f = 0 and no load torque: the identified plant is the true one.

A log is cut into segments (default 0.1 s); each segment starts from its own initial state
and runs over its samples only. The valve's state at a segment's start is not free: the
valve is driven by ``u`` alone, so :meth:`PlantModel.valve_run` gives it for the whole log
(see :mod:`ehstune.identify.estimate`). The integration loops are compiled (numba);
:class:`PlantModel` packs the constants.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from ..sim.effects import project_valve, rhs_effects
from ..sim.plant import PlantParams

#: Estimable parameters (SPEC §12), in the order of the compiled model's parameter vector,
#: with their units.
PARAMETERS: dict[str, str] = {
    "beta": "Pa",
    "kt": "m³/s/V/√Pa",
    "B": "N·m·s/rad",
    "friction": "rad/s²",
    "leakage_scale": "1",
    "valve_bandwidth": "Hz",
    "valve_damping": "1",
    "spool_limit": "V",
    "valve_rate_limit": "V/s",
}
PARAMETER_NAMES: tuple[str, ...] = tuple(PARAMETERS)
#: The valve's stops and slew-rate limit (SPEC §10): +inf when the plant has none.
VALVE_LIMITS: tuple[str, ...] = ("spool_limit", "valve_rate_limit")
#: Measured channels a segment's prediction gives, in the columns of :func:`simulate_segments`.
CHANNELS: tuple[str, ...] = ("theta", "omega", "p1", "p2")
#: State of a segment: θ [rad], ω [rad/s], P1, P2 [Pa], x_v [V], ẋ_v [V/s].
STATE_NAMES: tuple[str, ...] = ("theta", "omega", "p1", "p2", "x_v", "v_v")


@dataclass(frozen=True)
class PlantModel:
    """The known part of the plant (a study's ``[plant]``) and the integration settings."""

    consts: np.ndarray  # (9,): A, I, V01, V02, Ps, Pr, c1, c2, c3 (SI)
    valve_order: int  # 0, 1 or 2
    ts: float  # s, sample interval of the logs
    substeps: int  # RK4 steps per sample

    @classmethod
    def of(cls, plant: PlantParams, ts: float, substeps: int = 1) -> PlantModel:
        c = np.array(
            [getattr(plant, n) for n in ("A", "I", "V01", "V02", "Ps", "Pr", "c1", "c2", "c3")]
        )
        return cls(c, int(plant.valve_order), float(ts), int(substeps))

    @property
    def n_state(self) -> int:
        """States of a segment: 4, plus x_v (order ≥ 1), plus ẋ_v (order 2)."""
        return 4 + self.valve_order

    def kernel_params(self, values: dict[str, float]) -> np.ndarray:
        """The compiled model's parameter vector (9,) from physical values by name; the
        valve bandwidth [Hz] becomes ω_v = 2π·f_v [rad/s]; a valve limit not given is +inf."""
        p = np.array([float(values.get(n, math.inf)) for n in PARAMETER_NAMES])
        p[5] *= 2.0 * math.pi
        return p

    def valve_run(self, values: dict[str, float], u: np.ndarray) -> np.ndarray:
        """The valve alone driven by the log's ``u`` (n,) from rest at its first sample, with
        the limits in ``values`` (+inf: none): (n, 3) x_v [V] and ẋ_v [V/s] at each sample
        (ẋ_v 0 for a first-order valve, whose rate is not a state) and the largest |ẋ_v|
        within the sample's steps. Zeros for the ideal valve. The valve does not depend on
        the hydraulics, so this is its trajectory whatever the plant does."""
        out = np.zeros((u.size, 3))
        if self.valve_order == 0:
            return out
        x0 = np.zeros(6)
        x0[2:4] = 0.5 * (self.consts[4] + self.consts[5])
        _valve_run(
            self.consts,
            self.kernel_params(values),
            np.ascontiguousarray(u, dtype=np.float64),
            self.ts / self.substeps,
            self.substeps,
            self.valve_order,
            x0,
            out,
        )
        return out

    def valve_peaks(self, values: dict[str, float], u: np.ndarray) -> tuple[float, float]:
        """Largest |x_v| [V] and |ẋ_v| [V/s] of :meth:`valve_run`."""
        r = self.valve_run(values, u)
        return float(np.abs(r[:, 0]).max()), float(r[:, 2].max())

    def simulate(
        self, values: dict[str, float], u: np.ndarray, starts: np.ndarray, x0: np.ndarray
    ) -> np.ndarray:
        """Predicted (θ, ω, P1, P2) at every sample, shape (n, 4), of the segments
        [starts[s], starts[s+1]) started from the rows of ``x0`` (S, 6); NaN after a
        non-finite state."""
        out = np.empty((u.size, 4))
        simulate_segments(
            self.consts,
            self.kernel_params(values),
            np.ascontiguousarray(u, dtype=np.float64),
            self.ts,
            self.substeps,
            self.valve_order,
            starts.astype(np.int64),
            np.ascontiguousarray(x0, dtype=np.float64),
            out,
        )
        return out


@nb.njit(cache=True, inline="always")
def _rhs(
    order: int, x: np.ndarray, u: float, c: np.ndarray, p: np.ndarray
) -> tuple[float, float, float, float, float, float]:
    return rhs_effects(
        order,
        x[0],
        x[1],
        x[2],
        x[3],
        x[4],
        x[5],
        u,
        1.0,
        p[4],
        p[3],
        0.0,
        p[5],
        p[6],
        p[7],  # spool stops [V] and rate limit [V/s]; +inf: none (every select a no-op)
        p[8],
        True,
        c[0],
        c[1],
        p[2],
        c[2],
        c[3],
        c[4],
        c[5],
        p[1],
        p[0],
        c[6],
        c[7],
        c[8],
    )


@nb.njit(cache=True)
def _rk4(order: int, x: np.ndarray, u: float, h: float, c: np.ndarray, p: np.ndarray) -> None:
    """One RK4 step of length ``h`` [s] in place, ``u`` held; pressures clamped to [Pr, Ps]."""
    k1 = _rhs(order, x, u, c, p)
    xs = np.empty(6)
    for i in range(6):
        xs[i] = x[i] + 0.5 * h * k1[i]
    k2 = _rhs(order, xs, u, c, p)
    for i in range(6):
        xs[i] = x[i] + 0.5 * h * k2[i]
    k3 = _rhs(order, xs, u, c, p)
    for i in range(6):
        xs[i] = x[i] + h * k3[i]
    k4 = _rhs(order, xs, u, c, p)
    for i in range(6):
        x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    x[2] = min(max(x[2], c[5]), c[4])
    x[3] = min(max(x[3], c[5]), c[4])
    x[4], x[5] = project_valve(x[4], x[5], p[7], p[8])


@nb.njit(cache=True)
def simulate_segments(
    c: np.ndarray,
    p: np.ndarray,
    u: np.ndarray,
    ts: float,
    substeps: int,
    order: int,
    starts: np.ndarray,
    x0: np.ndarray,
    out: np.ndarray,
) -> None:
    """Fill ``out`` (n, 4) with θ, ω, P1, P2 at each sample of every segment.

    ``c`` (9,) the known constants, ``p`` (9,) β, kt, B, F_c, κ_L, ω_v, ζ, spool limit,
    rate limit; ``u`` (n,) [V] held
    over [t_k, t_k+1); ``starts`` (S+1,) segment boundaries (sample indices, starts[S] = n);
    ``x0`` (S, 6) each segment's state at its first sample."""
    h = ts / substeps
    x = np.empty(6)
    for s in range(starts.size - 1):
        for i in range(6):
            x[i] = x0[s, i]
        ok = True
        for k in range(starts[s], starts[s + 1]):
            for i in range(4):
                out[k, i] = x[i] if ok else np.nan
            if k + 1 == starts[s + 1] or not ok:
                continue
            for _ in range(substeps):
                _rk4(order, x, u[k], h, c, p)
            for i in range(6):
                if not math.isfinite(x[i]):
                    ok = False


@nb.njit(cache=True)
def _valve_run(
    c: np.ndarray, p: np.ndarray, u: np.ndarray, h: float, substeps: int, order: int,
    x0: np.ndarray, out: np.ndarray,
) -> None:  # fmt: skip
    """Fill ``out`` (n, 3) (see :meth:`PlantModel.valve_run`): ``u`` (n,) held per sample,
    ``substeps`` RK4 steps of ``h`` [s] each. The plant states are put back to ``x0`` after
    every step (they would drift without a controller; the valve does not see them); the
    rate of a first-order valve is its right-hand side at each step's start (the largest in
    the step, as |u − x_v| only shrinks while u is held)."""
    x = x0.copy()
    for k in range(u.size):
        out[k, 0], out[k, 1] = x[4], x[5]
        vs = 0.0
        for _ in range(substeps):
            vs = max(vs, abs(_rhs(order, x, u[k], c, p)[4]))
            _rk4(order, x, u[k], h, c, p)
            vs = max(vs, abs(x[5]))
            for i in range(4):
                x[i] = x0[i]
        out[k, 2] = vs
