"""Python runtime of an exported controller, with the step API of ``ehs_controller.h``.

For soft-real-time use (one call per sample) and for tests. It evaluates the simulator's own
law, :func:`ehstune.controllers.control_law`, with the gains and nominal plant of a verified
gains file, then clips to u_max and advances the super-twisting integrator exactly as the batch
kernel does (SPEC §3.2, §3.5). A non-finite u_cmd (a NaN or infinite measurement) gives
0 V and leaves the integrator unchanged, as in the C wrapper.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..controllers import Controller as ControllerKind
from ..controllers import control_law
from ..sim.plant import sgn
from .gainsfile import GainsFile, load_gains_file


class Controller:
    """One exported controller and its state (integrator ``v``, last ``u_cmd``, ``s1``, ``s2``)."""

    def __init__(self, gains_file: GainsFile) -> None:
        self.gains_file = gains_file
        self.kind: ControllerKind = gains_file.controller
        p = gains_file.plant
        row = gains_file.law_gains().to_row()
        self._row = tuple(float(x) for x in row)
        self._plant = (p.A, p.I, p.B, p.V01, p.V02, p.Ps, p.Pr, p.kt, p.beta, gains_file.g_floor)
        self.u_max = p.u_max  # V
        self.sample_time = gains_file.sample_time  # s
        self.reset()

    @classmethod
    def from_file(cls, path: str | Path) -> Controller:
        """Load and verify a gains file (or an export directory); raises GainsFileError."""
        return cls(load_gains_file(path))

    def reset(self) -> None:
        """Zero the state; the gains are kept."""
        self.v = 0.0  # rad/s³, STABC integrator (stays 0 for the BSMC)
        self.u_cmd = 0.0  # V
        self.s1 = 0.0  # rad/s
        self.s2 = 0.0  # rad/s²

    def step(
        self,
        theta: float,
        omega: float,
        p1: float,
        p2: float,
        theta_d: float,
        theta_d1: float,
        theta_d2: float,
        theta_d3: float,
    ) -> float:
        """One sample: measurements (rad, rad/s, Pa, Pa) and reference (rad, rad/s, rad/s²,
        rad/s³) at t_k in, the valve command clip(u_cmd, ±u_max) [V] out."""
        c, k1, eta1, eta2, eta3, a0, a1, k2, st = self._row
        uc, s1, s2 = control_law(
            float(theta), float(omega), float(p1), float(p2),
            float(theta_d), float(theta_d1), float(theta_d2), float(theta_d3),
            self.v, c, k1, eta1, eta2, a0, a1, k2, st, *self._plant,
        )  # fmt: skip
        self.u_cmd, self.s1, self.s2 = uc, s1, s2
        if not math.isfinite(uc):  # fault policy of ehs_controller.c: 0 V, v kept
            return 0.0
        self.v = self.v - eta3 * sgn(s2) * self.sample_time
        return min(max(uc, -self.u_max), self.u_max)

    def run(self, measurements: np.ndarray) -> np.ndarray:
        """Reset, then one :meth:`step` per row of ``measurements`` (n, 8: θ, ω, P1, P2, θd, θ̇d,
        θ̈d, θd⁽³⁾). Returns (n, 5): u, u_cmd, s1, s2 and v after each step."""
        x = np.asarray(measurements, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 8:
            raise ValueError(f"measurements must have shape (n, 8), got {x.shape}")
        self.reset()
        out = np.empty((x.shape[0], 5))
        for k, r in enumerate(x.tolist()):
            u = self.step(*r)
            out[k] = (u, self.u_cmd, self.s1, self.s2, self.v)
        return out
