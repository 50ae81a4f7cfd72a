"""What a time-domain figure draws of a long trace: every sample, or a min/max envelope.

Keeping every k-th sample of a trace (decimation) aliases: a 1.3 kHz chattering command
sampled at 10 kHz and kept at 500 Hz shows as a smooth 200 Hz wave of the wrong amplitude.
:func:`envelope` instead splits the samples into ``bins`` consecutive groups (one per pixel
column, or more) and keeps each group's minimum, maximum and mean, so every extreme survives
and a band (fill between min and max) shows how far the signal swings within each column.
:func:`trace_view` keeps a short trace at full rate (every sample its own "bin").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

#: Traces with at most this many samples are drawn at full rate (every sample a vertex).
FULL_RATE_SAMPLES = 20_000
#: Bins of an envelope: at least the pixel columns of a figure's axes (8.5 in at 150 dpi).
ENVELOPE_BINS = 2_000


@dataclass(frozen=True)
class Envelope:
    """Per-bin minimum, maximum and mean of some channels of a uniformly sampled trace.

    ``t`` (B,) is each bin's mean sample time [s]; ``lo``, ``hi``, ``mean`` are (B, C) in the
    order of ``channels``. With ``full_rate`` each bin is one sample (lo = hi = mean = it).
    """

    channels: tuple[str, ...]
    t: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    mean: np.ndarray
    n_samples: int
    full_rate: bool

    def __len__(self) -> int:
        return int(self.t.size)

    def column(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lo, hi, mean) of channel ``name``, each (B,)."""
        j = self.channels.index(name)
        return self.lo[:, j], self.hi[:, j], self.mean[:, j]

    def peak_abs(self, name: str) -> float:
        """Largest |value| of channel ``name`` over the whole trace (exact: extremes are kept)."""
        lo, hi, _ = self.column(name)
        if lo.size == 0:
            return float("nan")
        return float(max(np.nanmax(np.abs(lo)), np.nanmax(np.abs(hi))))


def envelope(t: np.ndarray, values: np.ndarray, bins: int) -> Envelope:
    """Min/max/mean of ``values`` (N,) or (N, C) over ``bins`` groups of consecutive samples.

    ``t`` (N,) are the sample times (uniform). Group sizes differ by at most one sample; with
    ``bins ≥ N`` every sample is its own group. Returns an :class:`Envelope` with channels
    ``"0"``, ``"1"``, … (see :func:`trace_view` for named channels).
    """
    if bins < 1:
        raise ValueError("bins must be >= 1")
    t = np.asarray(t, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    v = v[:, None] if v.ndim == 1 else v
    if v.ndim != 2 or v.shape[0] != t.size:
        raise ValueError(f"values must have {t.size} rows, got shape {np.shape(values)}")
    n = t.size
    names = tuple(str(j) for j in range(v.shape[1]))
    if n <= bins:
        return Envelope(names, t.copy(), v.copy(), v.copy(), v.copy(), n, True)
    starts = np.linspace(0, n, bins + 1).astype(np.int64)[:-1]
    counts = np.diff(np.append(starts, n)).astype(np.float64)
    return Envelope(
        names,
        np.add.reduceat(t, starts) / counts,
        np.minimum.reduceat(v, starts, axis=0),
        np.maximum.reduceat(v, starts, axis=0),
        np.add.reduceat(v, starts, axis=0) / counts[:, None],
        n,
        False,
    )


def trace_view(
    frame: pd.DataFrame,
    channels: Sequence[str],
    max_samples: int = FULL_RATE_SAMPLES,
    bins: int = ENVELOPE_BINS,
) -> Envelope:
    """The ``channels`` of a trace table (column ``t`` and those channels) as drawn: every
    sample when it has at most ``max_samples`` rows, else an :func:`envelope` of ``bins``."""
    t = frame["t"].to_numpy(dtype=np.float64)
    v = frame[list(channels)].to_numpy(dtype=np.float64)
    env = envelope(t, v, len(t) if len(t) <= max_samples else bins)
    return Envelope(tuple(channels), env.t, env.lo, env.hi, env.mean, env.n_samples, env.full_rate)


#: Channels of a response figure (Figs. 3–5), SI units.
RESPONSE_CHANNELS: tuple[str, ...] = ("theta", "theta_d", "e", "tau_L", "u", "u_cmd")
#: Added to a response figure's channels when the trace has it (a reference governor ran).
GOVERNED_CHANNEL = "theta_r"


def response_view(
    trace: pd.DataFrame,
    area: float | None = None,
    max_samples: int = FULL_RATE_SAMPLES,
    bins: int = ENVELOPE_BINS,
) -> Envelope:
    """The data of a response figure (``plotting.response_figure``, the report's cases):
    :data:`RESPONSE_CHANNELS` of ``trace`` at full rate or as a min/max envelope
    (:func:`trace_view`).

    ``trace`` is a kernel trace (``kernel.TRACE_CHANNELS``) or a full-rate trace table
    (:mod:`ehstune.sim.trace`); for the latter e = θ − θd and τL = A·(P1 − P2) are formed per
    sample first (``area`` A [m³/rad]), so their envelopes are those of the true signals.
    A trace with a ``theta_r`` column (a reference governor ran) keeps it as a last channel.
    """
    tr = trace
    if "e" not in tr.columns:
        tr = tr.assign(e=tr["theta"] - tr["theta_d"])
    if "tau_L" not in tr.columns:
        if area is None:
            raise ValueError("a trace without tau_L needs the piston area")
        tr = tr.assign(tau_L=area * (tr["p1"] - tr["p2"]))
    gov = (GOVERNED_CHANNEL,) if GOVERNED_CHANNEL in tr.columns else ()
    return trace_view(tr, (*RESPONSE_CHANNELS, *gov), max_samples, bins)
