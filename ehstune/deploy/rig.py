"""What stands between an exported controller and the rig's plant (SPEC §10), for replays.

On the rig the controller reads sensors and its command acts ``delay_samples`` later. To check
an export against the simulator, ``verify`` replays the simulator's TRUE plant signals (θ, ω,
P1, P2 at t_k) through a model of the rig's sensors and delay line, once in C (the harness of
:mod:`ehstune.deploy.native`, an independent port) and once in Python (here: the kernel's own
:func:`ehstune.sim.effects.sense` and :func:`ehstune.sim.effects.delayed`, replayed sample by
sample). A :class:`RigModel` holds one scenario's settings: the study's ``[sensors]``, the
scenario's noise key and its ``delay_samples``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from ..sim import effects as E
from ..sim import kernel as K
from ..sim.sensors import MAX_DELAY, Sensors

if TYPE_CHECKING:
    from ..sim.scenarios import ScenarioSet
    from .gainsfile import GainsFile

#: Columns a replay appends to the controller's outputs: the command acting during
#: [t_k, t_{k+1}) [V], then the measurements the law read (θm, ωm, P1m, P2m; SI).
RIG_OUTPUTS: tuple[str, ...] = ("u_act", "theta_m", "omega_m", "p1_m", "p2_m")


class RigModel(NamedTuple):
    """Sensors and delay of one scenario (SPEC §10)."""

    sensors: Sensors
    key: int  # the scenario's noise key, in [0, 2**64)
    delay: int  # delay_samples d: the command of t_k acts during [t_{k+d}, t_{k+d+1})
    sample_time: float  # Ts [s]

    @classmethod
    def of_scenario(cls, gf: GainsFile, scen: ScenarioSet, i: int) -> RigModel:
        """The rig model of scenario ``i`` of the exported study's set."""
        d = float(scen.effect("delay_samples")[i])
        if d != int(d) or not 0 <= d <= MAX_DELAY:
            raise ValueError(f"scenario {i}: delay_samples must be an integer in [0, {MAX_DELAY}]")
        sens = gf.evaluation.sensor_model()
        return cls(sens, int(scen.keys[i]), int(d), gf.evaluation.simulation.sample_time)

    @property
    def sense(self) -> bool:
        """Whether the law reads the sensor models (else the true state, as the kernel)."""
        return self.sensors.active

    def sensor_row(self) -> np.ndarray:
        """The kernel's sensor row (:data:`ehstune.sim.effects.SENSOR_COLUMNS`)."""
        return self.sensors.to_array(self.sample_time, 50.0)

    def c_params(self) -> tuple[np.ndarray, np.ndarray]:
        """The C harness's ``sp`` (q, σ_θ, σ_ω, σ_P, α, Ts) and ``ip`` (sense, noise mask,
        speed by difference, d) arrays."""
        r = self.sensor_row()
        sp = r[[E.S_Q, E.S_STH, E.S_SOM, E.S_SP, E.S_ALPHA, E.S_TS]].copy()
        by_diff = self.sensors.speed == "difference"
        ip = np.array([self.sense, self.sensors.noise_mask, by_diff, self.delay], np.int64)
        return sp, ip

    def measure(self, truth: np.ndarray) -> np.ndarray:
        """Measurements (n, 4: θm, ωm, P1m, P2m) of the true signals ``truth`` (n, 4: θ, ω, P1,
        P2 at t_k), by the kernel's sensor step; the true signals when no sensor model is on."""
        x = np.ascontiguousarray(truth, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 4:
            raise ValueError(f"truth must have shape (n, 4), got {x.shape}")
        if not self.sense:
            return x.copy()
        return _sense_trace(x, np.uint64(self.key), self.sensor_row(), self.sensors.noise_mask)

    def delay_line(self, u: np.ndarray) -> np.ndarray:
        """The acting commands (n,) of the commands ``u`` (n,) computed at each t_k, by the
        kernel's delay step (0 before t_d)."""
        x = np.ascontiguousarray(u, dtype=np.float64)
        if self.delay == 0:
            return x.copy()
        return _delay_trace(x, self.delay)


def _sense_trace(truth: np.ndarray, key: np.uint64, sens: np.ndarray, mask: int) -> np.ndarray:
    """The kernel's sensor step (:func:`ehstune.sim.effects.sense`, run as Python around its
    compiled noise and measurement functions: no compilation of its own, same bits)."""
    sense = E.sense.py_func
    n = truth.shape[0]
    w = np.zeros(K.CTRL_ROW)
    out = np.empty((n, 4))
    for k in range(n):
        w[K._TH : K._TH + 4] = truth[k]  # θ, ω, P1, P2 rows, in that order
        sense(w, 0, 1, k, key, sens, mask)
        out[k] = w[K._THM : K._THM + 4]
    return out


def _delay_trace(u: np.ndarray, d: int) -> np.ndarray:
    """The kernel's delay step (:func:`ehstune.sim.effects.delayed`) over the commands ``u``."""
    delayed = E.delayed.py_func
    w = np.zeros(K.CTRL_ROW + d)
    w[K._DELAY] = float(d)
    return np.array([delayed(w, 0, 1, K.CTRL_ROW, d, float(x)) for x in u.tolist()])
