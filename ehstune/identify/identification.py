"""``identify``: from a study and rig logs to the estimates, their intervals and the fit.

The estimated parameters start at the study's values (``[plant]`` β, kt, B; the middle of
the ``[uncertainty]`` ranges for friction, leakage scale, valve bandwidth and damping) and
are scaled by them. Parameters the model does not have (the valve's with ``valve_order`` 0,
the damping with order 1) are not estimated. After a fit, a parameter whose 95 % interval is
wider than ±``max_rel_halfwidth`` times its start value is not identifiable from these logs
(a flat direction: never excited, or confounded with another): it is held at the study's
value, reported as such, and the rest is fitted again. The fit per channel is measured on
the validation logs with the estimates held and only the segment states free (the model "re-
started from the measured state every 0.1 s", SPEC §12, with that state estimated from the
measurements rather than taken raw, which would inject the sensor noise). Without validation
logs it is the estimation fit's own prediction, whose segment states go with the estimates.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..errors import ConfigError
from ..study import Study
from .estimate import solve
from .intervals import Intervals, gauss_newton
from .logs import RigLog
from .model import CHANNELS, PARAMETER_NAMES, PARAMETERS, VALVE_LIMITS, PlantModel
from .problem import Fit, Problem, channel_sigma
from .segments import fit_percent, measured
from .valve_limits import scan_limits

#: Autocorrelation window [s] of θ's residuals in the covariance (encoder quantisation,
#: see :mod:`ehstune.identify.intervals`); the pressures' residuals are taken as white.
THETA_WINDOW_S = 0.01
#: Rounds of the valve limits' scan (:func:`_start_limits`).
LIMIT_SCAN_ROUNDS = 1
#: Fallback scale of a parameter whose study value is 0.
_FALLBACK_SCALE = {"B": 40.0, "friction": 50.0, "leakage_scale": 1.0}


class IdentifyOptions(BaseModel):
    """Settings of :func:`identify` (SI units)."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    estimate: list[str] | None = None  # None: every parameter the model has
    segment_s: float = Field(0.1, gt=0.0, le=10.0, allow_inf_nan=False)  # s
    max_iter: int = Field(100, ge=1, le=1000)  # Levenberg–Marquardt iterations per fit
    max_rel_halfwidth: float = Field(1.0, gt=0.0, allow_inf_nan=False)  # not identifiable above
    weak_rel_halfwidth: float = Field(0.25, gt=0.0, allow_inf_nan=False)  # "poorly excited"
    min_fit_percent: float = Field(80.0, le=100.0, allow_inf_nan=False)  # θ fit warning
    substeps: int | None = Field(None, ge=1, le=64)  # RK4 steps per sample; None: the study's
    free_valve_states: bool = False  # each segment's x_v, ẋ_v free (else the valve's own run)


def allowed(study: Study) -> tuple[str, ...]:
    """Parameters the study's model has (SPEC §12): the valve's with ``valve_order`` ≥ 1
    (its damping with order 2), its stops and rate limit with a dynamic valve."""
    order = study.plant.valve_order
    skip = {0: ("valve_bandwidth", "valve_damping", *VALVE_LIMITS), 1: ("valve_damping",), 2: ()}
    return tuple(n for n in PARAMETER_NAMES if n not in skip[order])


def applicable(study: Study) -> tuple[str, ...]:
    """Parameters estimated by default: those :func:`allowed`, the valve's limits only when
    the study's ``[plant]`` sets them."""
    return tuple(
        n for n in allowed(study) if n not in VALVE_LIMITS or getattr(study.plant, n) is not None
    )


def start_values(study: Study) -> dict[str, float]:
    """The study's value of every parameter: ``[plant]``, else the middle of its range;
    a valve limit the plant does not set is +inf (none)."""
    u = study.uncertainty
    v = {n: float(getattr(study.plant, n)) for n in ("beta", "kt", "B")}
    v["friction"] = 0.5 * (u.friction[0] + u.friction[1])
    v["leakage_scale"] = 0.5 * (u.leakage_scale[0] + u.leakage_scale[1])
    for n in ("valve_bandwidth", "valve_damping"):
        lo, hi = u.effect_range(n)
        v[n] = 0.5 * (lo + hi)
    for n in VALVE_LIMITS:
        x = getattr(study.plant, n)
        v[n] = math.inf if x is None else float(x)
    return v


def scales(start: dict[str, float]) -> dict[str, float]:
    return {n: (x if x > 0.0 else _FALLBACK_SCALE.get(n, 1.0)) for n, x in start.items()}


def chosen(study: Study, names: list[str] | None) -> tuple[str, ...]:
    """The parameters to estimate; ConfigError (key ``estimate``) for an unknown name or one
    the study's model does not have."""
    if names is None:
        return applicable(study)
    have = allowed(study)
    for n in names:
        if n not in PARAMETERS:
            raise ConfigError(
                "estimate", f"unknown parameter {n!r} (one of {', '.join(PARAMETERS)})"
            )
        if n not in have:
            raise ConfigError(
                "estimate", f"{n} is not in the model of valve_order = {study.plant.valve_order}"
            )
    if len(set(names)) != len(names):
        raise ConfigError("estimate", "names must not repeat")
    return tuple(n for n in PARAMETER_NAMES if n in names)


@dataclass(frozen=True)
class ChannelFit:
    """Fit of one validation log: per channel the fit [%] and the traces (n,)."""

    log: RigLog
    fit_percent: dict[str, float]
    predicted: np.ndarray  # (n, 4) θ, ω, P1, P2


@dataclass(frozen=True)
class Identification:
    """Everything ``identify`` found (SI units); rendered by study_out and the report."""

    study: Study
    logs: tuple[RigLog, ...]
    validation: tuple[ChannelFit, ...]
    validated_on_estimation_logs: bool
    start: dict[str, float]
    scale: dict[str, float]
    values: dict[str, float]  # every applicable parameter: estimate or held value
    intervals: Intervals
    held: dict[str, str]  # parameter → why it was not estimated
    weak: tuple[str, ...]  # estimated but poorly excited (wide interval)
    warnings: tuple[str, ...]
    sigma: dict[str, float]
    fit: Fit
    elapsed_s: float
    options: IdentifyOptions = field(default_factory=IdentifyOptions)

    def fit_percent(self) -> dict[str, float]:
        """Fit per channel over every validation log (samples pooled)."""
        out: dict[str, float] = {}
        for ch in ("theta", "p1", "p2"):
            j = CHANNELS.index(ch)
            ys = [
                (measured(v.log, j), v.predicted[:, j])
                for v in self.validation
                if v.log.channel(ch) is not None
            ]
            if ys:
                out[ch] = fit_percent(
                    np.concatenate([a for a, _ in ys]), np.concatenate([b for _, b in ys])
                )
        return out


def _problem(
    study: Study,
    logs: list[RigLog],
    free: tuple[str, ...],
    values: dict[str, float],
    scale: dict[str, float],
    sigma: dict[str, float],
    opts: IdentifyOptions,
) -> Problem:
    sub = opts.substeps or study.simulation.substeps
    model = PlantModel.of(study.plant, logs[0].ts, sub)
    use_omega = study.sensors.speed == "exact"
    return Problem(
        model, tuple(logs), free, values, scale, sigma, opts.segment_s, use_omega,
        opts.free_valve_states,
    )  # fmt: skip


def validate_fit(
    study: Study,
    values: dict[str, float],
    logs: list[RigLog],
    sigma: dict[str, float],
    opts: IdentifyOptions,
) -> tuple[ChannelFit, ...]:
    """Fit per channel of ``logs`` with the parameters ``values`` held (states free)."""
    out = []
    for g in logs:
        pb = _problem(study, [g], (), values, scales(values), sigma, opts)
        f = solve(pb, max_iter=opts.max_iter)
        out.append(_channel_fit(g, f.predictions[0]))
    return tuple(out)


def _channel_fit(g: RigLog, pred: np.ndarray) -> ChannelFit:
    fp = {
        ch: fit_percent(measured(g, j), pred[:, j])
        for j, ch in enumerate(CHANNELS)
        if ch != "omega" and g.channel(ch) is not None
    }
    return ChannelFit(g, fp, pred)


def identify(
    study: Study,
    logs: list[RigLog],
    validation: list[RigLog] | None = None,
    options: IdentifyOptions | None = None,
) -> Identification:
    """Estimate the parameters of the study's plant from ``logs`` (SPEC §12).

    ``validation``: logs for the fit per channel (None or empty: the estimation logs, and
    the result says so). Deterministic: no random numbers are drawn."""
    opts = options or IdentifyOptions()
    if not logs:
        raise ConfigError("logs", "give at least one log")
    for g in [*logs, *(validation or [])]:
        if abs(g.ts - logs[0].ts) > 1e-3 * logs[0].ts:
            raise ConfigError(
                "logs", f"{g.source}: sample time {g.ts:.6g} s differs from {logs[0].ts:.6g} s"
            )
    t0 = time.perf_counter()
    free = chosen(study, opts.estimate)
    start = start_values(study)
    scale = scales(start)
    have = tuple(n for n in PARAMETER_NAMES if n in applicable(study) or n in free)
    held = {n: "not requested (--estimate)" for n in have if n not in free}
    sn = study.sensors
    sigma = channel_sigma(sn.encoder_resolution, sn.theta_noise, sn.omega_noise, sn.pressure_noise)
    values = {n: start[n] for n in PARAMETER_NAMES}
    lower = {
        "valve_bandwidth": 1e-3 * scale["valve_bandwidth"],
        "valve_damping": 1e-3 * scale["valve_damping"],
        "beta": 1e-3 * scale["beta"],
        "kt": 1e-3 * scale["kt"],
        "spool_limit": study.plant.u_max,  # SPEC §10: a stop below u_max is refused
        "valve_rate_limit": 0.0,
    }
    states = None
    if any(n in VALVE_LIMITS for n in free):
        free, values, states = _start_limits(study, logs, free, values, scale, sigma, opts, lower)
        for n in VALVE_LIMITS:
            if n in have and n not in free and n not in held:
                held[n] = (
                    "not identifiable from these logs (the valve does not reach it, or the "
                    "logs are explained as well without it): held at the study's value"
                )
                values[n] = start[n]
    while True:
        pb = _problem(study, logs, free, values, scale, sigma, opts)
        fit = solve(pb, states, opts.max_iter, lower)
        lags = {"theta": round(THETA_WINDOW_S / logs[0].ts)}
        iv = gauss_newton(fit, free, scale, sigma, lags)
        rel = iv.relative_halfwidth(scale)
        bad = {
            n: r for n, r in rel.items() if not (math.isfinite(r) and r <= opts.max_rel_halfwidth)
        }
        if not bad:
            break
        worst = max(bad, key=lambda n: bad[n] if math.isfinite(bad[n]) else math.inf)
        why = (
            "the residuals do not depend on it"
            if not math.isfinite(rel[worst])
            else f"95 % half-width {rel[worst]:.3g}x the study's value"
        )
        held[worst] = f"not identifiable from these logs ({why}): held at the study's value"
        free = tuple(n for n in free if n != worst)
        values = {**fit.values, worst: start[worst]}
        states = fit.states
    weak = tuple(n for n, r in rel.items() if r > opts.weak_rel_halfwidth)
    if validation:
        vfit = validate_fit(study, fit.values, list(validation), sigma, opts)
    else:  # the estimation fit already has the states that go with its parameters
        vfit = tuple(_channel_fit(g, p) for g, p in zip(logs, fit.predictions, strict=True))
    ident = Identification(
        study=study,
        logs=tuple(logs),
        validation=vfit,
        validated_on_estimation_logs=not validation,
        start=start,
        scale=scale,
        values={n: fit.values[n] for n in have},
        intervals=iv,
        held=held,
        weak=weak,
        warnings=(),
        sigma=sigma,
        fit=fit,
        elapsed_s=0.0,
        options=opts,
    )
    warns = _warnings(ident)
    return Identification(
        **{**ident.__dict__, "warnings": warns, "elapsed_s": time.perf_counter() - t0}
    )


def _start_limits(
    study: Study,
    logs: list[RigLog],
    free: tuple[str, ...],
    values: dict[str, float],
    scale: dict[str, float],
    sigma: dict[str, float],
    opts: IdentifyOptions,
    lower: dict[str, float],
) -> tuple[tuple[str, ...], dict[str, float], list[np.ndarray] | None]:
    """Start values of the free valve limits: fit the other free parameters with the
    limits held at the study's values (none when it has none), then scan the limits
    (:func:`~ehstune.identify.valve_limits.scan_limits`) at that fit's parameters and
    segment states and refit the states at the scan's best (``LIMIT_SCAN_ROUNDS`` times).
    Scanning at the study's guesses instead let a limit just below the valve's peak absorb
    the model's error. Returns the free names left (a limit the logs do not show is
    dropped), the start values (the scan's, in ``scale`` too) and the segment states."""
    lims = {n: lower[n] for n in free if n in VALVE_LIMITS}
    rest = tuple(n for n in free if n not in VALVE_LIMITS)
    fit = solve(_problem(study, logs, rest, values, scale, sigma, opts), None, opts.max_iter, lower)
    values, states = dict(fit.values), fit.states
    for _ in range(LIMIT_SCAN_ROUNDS):
        pb = _problem(study, logs, (), values, scale, sigma, opts)
        found = scan_limits(pb, lims, states)
        values.update({n: x for n, x in found.items() if x is not None})
        states = solve(_problem(study, logs, (), values, scale, sigma, opts), states).states
    for n, x in found.items():
        if x is not None:
            scale[n] = x
    return tuple(n for n in free if found.get(n, 0.0) is not None), values, states


def _warnings(d: Identification) -> tuple[str, ...]:
    out = []
    fp = d.fit_percent()
    if fp.get("theta", 100.0) < d.options.min_fit_percent:
        out.append(
            f"the θ fit is {fp['theta']:.1f} %, below {d.options.min_fit_percent:g} %: "
            "the model does not describe these logs well"
        )
    for n in d.weak:
        out.append(
            f"{n} is poorly excited: its 95 % interval is wider than "
            f"±{d.options.weak_rel_halfwidth:.0%} of the study's value"
        )
    for n, why in d.held.items():
        if why.startswith("not identifiable"):
            out.append(f"{n} is {why}")
    if d.validated_on_estimation_logs:
        out.append("no --validate logs: the fit is measured on the estimation logs")
    return tuple(out)
