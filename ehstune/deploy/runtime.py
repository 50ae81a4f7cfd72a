"""Python runtime of an exported controller, with the step API of ``ehs_controller.h``.

For soft-real-time use (one call per sample) and for tests. It evaluates the simulator's own
law (the controller spec's numba ``law``, the function the batch kernel inlines) with the
gains and nominal plant of a verified gains file, then clips to u_max (SPEC §3.5) and keeps
the state the law returns, exactly as the kernel does. A non-finite u_cmd (a NaN or infinite
measurement) gives 0 V and leaves the state unchanged, as in the C wrapper.

:meth:`Controller.run_rig` replays true plant signals through a rig model (sensors and delay,
SPEC §10, :class:`ehstune.deploy.rig.RigModel`) before and after the law, as the C harness does.

With a reference governor in the gains file, each step first shapes the reference with the
simulator's own governor step (:func:`ehstune.sim.governor.gov_step`) at t_k = k·Ts, k the
steps since the last reset, from the preview of the file's evaluation reference; the law sees
θr. The governor state is kept even when u_cmd is not finite (it saw the samples).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..controllers import get
from ..controllers.base import LAW_PARAMS
from ..sim.governor import gov_init, gov_step, preview
from .gainsfile import GainsFile, load_gains_file
from .rig import RigModel


class Controller:
    """One exported controller and its state (``state``, last ``u_cmd``, ``s1``, ``s2``)."""

    def __init__(self, gains_file: GainsFile) -> None:
        self.gains_file = gains_file
        self.kind: str = gains_file.controller
        self.spec = get(self.kind)
        p = gains_file.plant
        self._row = tuple(float(x) for x in gains_file.law_gains().row())
        extra = {"g_floor": gains_file.g_floor, "sample_time": gains_file.sample_time}
        self._plant = tuple(
            float(extra[n]) if n in extra else float(getattr(p, n)) for n in LAW_PARAMS
        )
        self.u_max = p.u_max  # V
        self.sample_time = gains_file.sample_time  # s
        gov = gains_file.governor_on()
        self._gov_row = tuple(gov.row(p)) if gov is not None else None
        ev = gains_file.evaluation
        self.events = preview(ev.reference, ev.simulation.duration) if gov else None
        self.reset()

    @classmethod
    def from_file(cls, path: str | Path) -> Controller:
        """Load and verify a gains file (or an export directory); raises GainsFileError."""
        return cls(load_gains_file(path))

    def reset(self) -> None:
        """Zero the state; the gains are kept."""
        self.state: tuple[float, ...] = (0.0,) * len(self.spec.state)  # spec.state units
        self.u_cmd = 0.0  # V
        self.s1 = 0.0  # the law's first diagnostic (sliding-mode laws: s1 [rad/s])
        self.s2 = 0.0  # the second (sliding-mode laws: s2 [rad/s²])
        self.k = 0  # steps since the reset (t_k = k·Ts of the governor)
        self.gov_state = gov_init(self._gov_row) if self._gov_row is not None else None
        self.theta_r: tuple[float, ...] = (0.0,) * 4  # the reference the law got last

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
        x = (float(theta), float(omega), float(p1), float(p2))
        r = (float(theta_d), float(theta_d1), float(theta_d2), float(theta_d3))
        if self.gov_state is not None and self._gov_row is not None and self.events is not None:
            r, self.gov_state = gov_step(
                self.k * self.sample_time, r, x[0], x[1], self.u_cmd, self.events, self.gov_state,
                self._gov_row,
            )  # fmt: skip
        self.k += 1
        self.theta_r = tuple(r)
        uc, s1, s2, z = self.spec.law(x, r, self._row, self.state, self._plant)
        self.u_cmd, self.s1, self.s2 = uc, s1, s2
        if not math.isfinite(uc):  # fault policy of ehs_controller.c: 0 V, state kept
            return 0.0
        self.state = tuple(z)
        return min(max(uc, -self.u_max), self.u_max)

    def run(self, measurements: np.ndarray) -> np.ndarray:
        """Reset, then one :meth:`step` per row of ``measurements`` (n, 8: θ, ω, P1, P2, θd, θ̇d,
        θ̈d, θd⁽³⁾). Returns (n, 4 + n_state): u, u_cmd, s1, s2 and the state after each step."""
        x = np.asarray(measurements, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 8:
            raise ValueError(f"measurements must have shape (n, 8), got {x.shape}")
        self.reset()
        out = np.empty((x.shape[0], 4 + len(self.state)))
        for k, r in enumerate(x.tolist()):
            u = self.step(*r)
            out[k] = (u, self.u_cmd, self.s1, self.s2, *self.state)
        return out

    def run_rig(self, truth: np.ndarray, rig: RigModel) -> np.ndarray:
        """Reset, then one :meth:`step` per sample of the TRUE plant signals ``truth`` (n, 8:
        θ, ω, P1, P2 at t_k, then θd, θ̇d, θ̈d, θd⁽³⁾) measured by ``rig``'s sensor models, the
        commands passed through its delay line. Returns (n, 4 + n_state + 5): as :meth:`run`,
        then :data:`ehstune.deploy.rig.RIG_OUTPUTS` (acting command, measurements read)."""
        x = np.asarray(truth, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 8:
            raise ValueError(f"truth must have shape (n, 8), got {x.shape}")
        meas = rig.measure(x[:, :4])
        out = self.run(np.hstack([meas, x[:, 4:]]))
        return np.hstack([out, rig.delay_line(out[:, 0])[:, None], meas])
