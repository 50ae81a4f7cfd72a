"""The least-squares problem of :mod:`ehstune.identify.estimate`: the model, the logs and
the free parameters (:class:`Problem`), its decision vector (the scaled parameters, then
each log's segment states), the predictions and weighted residuals it gives, and its
solution (:class:`Fit`). Shapes: a log of n samples cut into S segments; states (S, 6)
physical θ, ω, P1, P2, x_v, ẋ_v; predictions (n, 4) θ, ω, P1, P2."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp

from .logs import RigLog
from .model import CHANNELS, PlantModel
from .segments import (
    StateScale,
    fill_mid_pressure,
    guess_states,
    measured,
    segment_starts,
    used_channels,
)

#: Residual of a sample whose prediction is not finite (diverged segment), in noise units.
DIVERGED_RESIDUAL = 1e6
#: The valve's run (:meth:`PlantModel.valve_run`) depends on these parameters only: a
#: Jacobian column of β, kt, B, F_c, κ_L or a state reuses it (:func:`valve_guess`).
VALVE_KEYS = ("valve_bandwidth", "valve_damping", "spool_limit", "valve_rate_limit")
#: Smallest noise level per channel used as a weight when the study's sensors are exact.
SIGMA_FLOOR: dict[str, float] = {"theta": 1e-6, "omega": 1e-3, "p1": 1e3, "p2": 1e3}


def channel_sigma(
    encoder_resolution: float, theta_noise: float, omega_noise: float, pressure_noise: float
) -> dict[str, float]:
    """Noise level [SI] of each channel (see the module docstring), floored."""
    s = {
        "theta": math.sqrt(encoder_resolution**2 / 12.0 + theta_noise**2),
        "omega": omega_noise,
        "p1": pressure_noise,
        "p2": pressure_noise,
    }
    return {k: max(v, SIGMA_FLOOR[k]) for k, v in s.items()}


@dataclass(frozen=True)
class Problem:
    """One least-squares problem: the model, the logs, which parameters are free."""

    model: PlantModel
    logs: tuple[RigLog, ...]
    free: tuple[str, ...]  # estimated parameters (may be empty: states only)
    values: dict[str, float]  # every parameter's value (the free ones: the start)
    scale: dict[str, float]  # divisor of each free parameter
    sigma: dict[str, float]  # weight of each channel [SI]
    segment_s: float
    use_omega: bool
    valve_free: bool = False  # the valve's segment states free (else the valve run's)
    #: The valve's runs over each log by the valve parameters they were made with
    #: (:func:`valve_guess`): a Jacobian column of β, kt, B, F_c, κ_L or a state reuses
    #: them. Shared by the problems :func:`dataclasses.replace` makes from this one (same
    #: model and logs); not part of the problem's value.
    valve_runs: dict[tuple[int, tuple[float, ...]], np.ndarray] = field(
        default_factory=dict, compare=False, repr=False
    )

    @property
    def n_dec(self) -> int:
        """Decision states per segment: θ, ω, P1, P2 (and x_v, ẋ_v with ``valve_free``)."""
        return self.model.n_state if self.valve_free else 4

    def starts(self) -> list[np.ndarray]:
        return [segment_starts(g.n, g.ts, self.segment_s) for g in self.logs]

    def state_scale(self) -> StateScale:
        wv = 2.0 * math.pi * self.values["valve_bandwidth"]
        return StateScale.of(self.model, wv, self.n_dec)

    def channels(self) -> list[tuple[int, ...]]:
        return [used_channels(g, self.use_omega) for g in self.logs]


@dataclass(frozen=True)
class Fit:
    """Solution of a :class:`Problem`: the parameters, the segment states, the Jacobian."""

    values: dict[str, float]  # every parameter, the free ones estimated
    states: list[np.ndarray]  # per log, (S, 6) physical initial states
    predictions: list[np.ndarray]  # per log, (n, 4) θ, ω, P1, P2
    jac: sp.csr_matrix  # (m, n_z) whitened Jacobian at the solution (sparse)
    residual: np.ndarray  # (m,) whitened residuals
    rows: dict[str, np.ndarray]  # channel → row indices of ``residual``
    n_free: int
    nfev: int
    status: str
    elapsed_s: float
    #: (m,) first state column of each residual row's segment (its states are that column
    #: and the next ``n_dec`` − 1): the sparsity of ``jac`` beyond the parameters' columns.
    seg_col: np.ndarray | None = None
    n_dec: int = 4


def segment_columns(pb: Problem, starts: list[np.ndarray], offs: list[int]) -> np.ndarray:
    """(m,) first state column of each residual row's segment (see :attr:`Fit.seg_col`)."""
    out = []
    for g, s, off, chs in zip(pb.logs, starts, offs, pb.channels(), strict=True):
        seg = off + (np.searchsorted(s, np.arange(g.n), side="right") - 1) * pb.n_dec
        out += [seg] * len(chs)
    return np.concatenate(out)


def layout(pb: Problem) -> tuple[list[np.ndarray], list[int], int]:
    starts = pb.starts()
    offs, n = [], len(pb.free)
    for s in starts:
        offs.append(n)
        n += (s.size - 1) * pb.n_dec
    return starts, offs, n


def unpack(pb: Problem, z: np.ndarray, starts: list[np.ndarray], offs: list[int]):  # type: ignore[no-untyped-def]
    vals = dict(pb.values)
    for j, name in enumerate(pb.free):
        vals[name] = float(z[j]) * pb.scale[name]
    sc = pb.state_scale()
    xs = [
        sc.to_physical(z[off : off + (s.size - 1) * sc.n_state].reshape(-1, sc.n_state))
        for s, off in zip(starts, offs, strict=True)
    ]
    if not pb.valve_free:
        xs = [
            valve_guess(x, replace(pb, values=vals), g, s)
            for x, g, s in zip(xs, pb.logs, starts, strict=True)
        ]
    return vals, xs


def predict(
    pb: Problem, vals: dict[str, float], xs: list[np.ndarray], starts: list[np.ndarray]
) -> list[np.ndarray]:
    return [pb.model.simulate(vals, g.u, s, x) for g, s, x in zip(pb.logs, starts, xs, strict=True)]


def residual(pb: Problem, preds: list[np.ndarray]) -> np.ndarray:
    out = []
    for g, yhat, chs in zip(pb.logs, preds, pb.channels(), strict=True):
        for ch in chs:
            r = (measured(g, ch) - yhat[:, ch]) / pb.sigma[CHANNELS[ch]]
            out.append(np.where(np.isfinite(r), r, DIVERGED_RESIDUAL))
    return np.concatenate(out)


def residual_rows(pb: Problem) -> dict[str, np.ndarray]:
    rows: dict[str, list[np.ndarray]] = {}
    r0 = 0
    for g, chs in zip(pb.logs, pb.channels(), strict=True):
        for ch in chs:
            rows.setdefault(CHANNELS[ch], []).append(np.arange(r0, r0 + g.n))
            r0 += g.n
    return {k: np.concatenate(v) for k, v in rows.items()}


def cost(pb: Problem, states: list[np.ndarray]) -> float:
    """Sum of the squared weighted residuals of ``pb`` with its parameters ``pb.values`` and
    the segment states ``states`` (per log (S, 6), physical) held: one simulation."""
    starts = pb.starts()
    r = residual(pb, predict(pb, pb.values, states, starts))
    return float(r @ r)


def valve_guess(x: np.ndarray, pb: Problem, log: RigLog, starts: np.ndarray) -> np.ndarray:
    """The first guess of each segment's valve state (x_v, ẋ_v) in ``x`` (S, 6): the valve
    alone driven by the log's ``u`` from rest, at the start parameters (the valve does not
    depend on the hydraulics). Far better than x_v = u when the command chatters: a slow or
    rate-limited spool lags a ±u_max switching command by milliseconds."""
    if pb.model.valve_order == 0:
        return x
    i = next(k for k, g in enumerate(pb.logs) if g is log)
    key = (i, tuple(pb.values.get(n, math.inf) for n in VALVE_KEYS))
    run = pb.valve_runs.get(key)
    if run is None:
        run = pb.model.valve_run(pb.values, log.u)
        if len(pb.valve_runs) > 64:
            pb.valve_runs.clear()
        pb.valve_runs[key] = run
    x[:, 4:6] = run[starts[:-1], :2]
    return x


def first_states(pb: Problem) -> list[np.ndarray]:
    """The first guess of every segment's initial state, per log (S, 6) physical."""
    sc = pb.state_scale()
    return [
        valve_guess(fill_mid_pressure(guess_states(g, s), sc, g), pb, g, s)
        for g, s in zip(pb.logs, pb.starts(), strict=True)
    ]
