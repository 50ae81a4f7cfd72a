"""Resampling a rig log to the study's sample time (``identify --resample``, SPEC §12).

Only a log sampled faster than the study, by an integer factor q (within 0.1 %), is
resampled; anything else is refused with a one-line error, because it would invent data:
upsampling makes up the samples between, and a non-integer ratio needs an interpolation
whose errors at 10 kHz are of the order of the encoder count. The method:

- the measurements (``theta``, ``omega``, ``p1``, ``p2``) by keeping the samples at the
  study's instants t_k (every q-th), without a low-pass: the model predicts the state *at*
  t_k, and the pressures answer a command within one study sample, so an anti-aliasing
  filter removes dynamics the model has. Measured on a 100 kHz log of a 10 kHz loop
  (0.3 s, q = 10, order-0 valve, 1 bar noise): scipy's zero-phase FIR decimation biased β
  by −8.2 % (its interval missed), the kept samples gave all five parameters within
  0.3 % and inside their intervals. White sensor noise stays white with the same σ when
  samples are dropped, so the study's ``[sensors]`` weights still hold (a filter would
  lower it by about √q and correlate it);
- the command ``u`` by the mean over each new sample interval [t_k, t_k + q·ts): the
  model holds ``u`` over a sample (zero-order hold); a command that the rig's controller
  held at the study's rate comes out exactly, a faster one as its average. A command that
  switches faster than the study samples (sliding-mode chattering at the log's rate) is
  not represented by any held value: identify it at the log's own sample time instead;
- ``t`` by keeping every q-th instant; an incomplete last interval is dropped.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .logs import UNIFORM_TOLERANCE, LogError, RigLog

#: Largest relative distance of the ratio of sample times from an integer.
RATIO_TOLERANCE = 1e-3


def decimation_factor(log: RigLog, sample_time: float) -> int:
    """The integer q with q·(log's sample time) = ``sample_time`` [s]; :class:`LogError`
    (column ``t``) when the log is slower or the ratio is not an integer."""
    ratio = sample_time / log.ts
    if ratio < 1.0 - UNIFORM_TOLERANCE:
        raise LogError(
            "t",
            f"sample time {log.ts:.6g} s is longer than the study's {sample_time:.6g} s: "
            "--resample does not upsample (set the study's simulation.sample_time instead)",
            log.source,
        )
    q = round(ratio)
    if abs(ratio - q) > RATIO_TOLERANCE * ratio:
        raise LogError(
            "t",
            f"sample time {log.ts:.6g} s is not an integer fraction of the study's "
            f"{sample_time:.6g} s (ratio {ratio:.6g}); --resample decimates by integers only",
            log.source,
        )
    return int(q)


def resample(log: RigLog, sample_time: float) -> RigLog:
    """``log`` at the study's ``sample_time`` [s] (see the module docstring); the log itself
    when it already has it."""
    q = decimation_factor(log, sample_time)
    if q == 1:
        return log
    n = log.n // q
    if n < 3:
        raise LogError(
            "t", f"has {n} samples after decimation by {q}; at least 3 needed", log.source
        )

    def meas(y: np.ndarray | None) -> np.ndarray | None:
        if y is None:
            return None
        return np.ascontiguousarray(y[: n * q : q])

    u = log.u[: n * q].reshape(n, q).mean(axis=1)
    theta = meas(log.theta)
    assert theta is not None
    return replace(
        log,
        t=log.t[: n * q : q].copy(),
        u=u,
        theta=theta,
        omega=meas(log.omega),
        p1=meas(log.p1),
        p2=meas(log.p2),
        ts=log.ts * q,
        resampled_from=log.ts,
    )
