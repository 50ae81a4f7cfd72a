"""What a reference will do: its half-cycles (the governor's preview) and its derivative bounds.

A half-cycle is the stretch between two zeros of θ̇d where the speed keeps one sign. The first
starts at t = 0 and the last ends at the duration. :func:`events` gives one row per half-cycle,
``(t_start, t_c, θd(t_c), θ̇d(t_c))``, with t_c the instant of the largest |θ̇d| in it:

- sine: closed form (zeros at (k + ½)·π/w, peaks at k·π/w);
- trapezoid: closed form; a hold (θ̇d ≡ 0) belongs to no half-cycle, so each half-cycle is one
  ramp (t_start its start, the end of the hold before it) and t_c the ramp's middle;
- multisine, chirp: the zeros of θ̇d and of θ̈d are bracketed on a grid of
  :data:`GRID_PER_PERIOD` points per shortest period and refined with Brent's method to
  :data:`ROOT_TOL` s; t_c is the candidate (zero of θ̈d or end of the half-cycle) of largest |θ̇d|.

A peak that would fall after the duration is clipped to it (the half-cycle ends there).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.optimize import brentq

from .memory import check_memory
from .reference import MultisineReference, SineReference, TrapezoidReference

if TYPE_CHECKING:
    from .reference import ReferenceModel

#: Grid points per shortest period for the numerical root brackets and grid maxima.
GRID_PER_PERIOD = 256
#: Tolerance [s] of the refined roots.
ROOT_TOL = 1e-12
#: Relative margin added to a grid maximum (a grid of GRID_PER_PERIOD points misses a peak of
#: the fastest component by at most (2π/GRID_PER_PERIOD)²/8 ≈ 7.5e-5 of its amplitude).
GRID_MARGIN = 1e-3
_CHUNK = 1 << 20  # grid points evaluated at once
#: Memory per half-cycle row of :func:`events` (zeros, peaks, starts, the five derivative
#: rows and the (n, 4) result) and per grid point of the numerical preview (the grid, its
#: five derivative rows and the sign-change masks) [bytes].
EVENT_BYTES = 16 * 8
GRID_POINT_BYTES = 8 * 8


def _check_size(n: float, per_item: int, what: str) -> None:
    """Refuse (``ConfigError`` naming ``reference``) before allocating ``n`` items."""
    if not math.isfinite(n):
        n = float(1 << 62)
    check_memory(int(min(n, 1 << 62)) * per_item, what, "reference")


def events(ref: ReferenceModel, duration: float) -> np.ndarray:
    """Half-cycles of ``ref`` on [0, ``duration``]: shape (n, 4), float64, sorted by t_start."""
    if not (math.isfinite(duration) and duration > 0.0):
        raise ValueError(f"duration must be a finite number > 0 s (got {duration!r})")
    if isinstance(ref, SineReference):
        w = ref.frequency
        _check_size(duration * w / math.pi + 2.0, EVENT_BYTES, "the list of the sine's half-cycles")
        n = max(math.floor(duration * w / math.pi - 0.5) + 1, 0)
        zeros = (0.5 + np.arange(n)) * math.pi / w
        zeros = zeros[zeros < duration]
        peaks = np.arange(zeros.size + 1) * math.pi / w
    elif isinstance(ref, TrapezoidReference):
        tr, half = ref.ramp_time, 0.5 * ref.period()
        n_est = (duration + 0.5 * tr) / half + 2.0
        _check_size(n_est, EVENT_BYTES, "the list of the trapezoid's ramps")
        n = max(math.ceil((duration + 0.5 * tr) / half), 1)
        zeros = np.arange(1, n + 1) * half - 0.5 * tr  # ramp starts after the first
        zeros = zeros[zeros < duration]
        peaks = np.arange(zeros.size + 1) * half
    else:
        return _numeric_events(ref, duration)
    starts = np.concatenate([[0.0], zeros])
    t_c = np.minimum(peaks, duration)
    d = ref.derivatives(t_c)
    return np.column_stack([starts, t_c, d[0], d[1]])


def _grid(ref: ReferenceModel, duration: float) -> np.ndarray:
    """The preview grid: :data:`GRID_PER_PERIOD` points per shortest period over
    [0, duration]; its memory is estimated before it is allocated."""
    n_est = duration * ref.max_frequency(duration) * GRID_PER_PERIOD / (2.0 * math.pi)
    _check_size(n_est + 17.0, GRID_POINT_BYTES, f"the preview grid of {ref.label()}")
    step = 2.0 * math.pi / (ref.max_frequency(duration) * GRID_PER_PERIOD)
    n = max(math.ceil(duration / step), 16)
    return np.linspace(0.0, duration, n + 1)


def _derivs_on(ref: ReferenceModel, t: np.ndarray) -> np.ndarray:
    """θd … θd⁽⁴⁾ on ``t``, shape (5, n), evaluated in chunks."""
    return np.concatenate(
        [np.vstack(ref.derivatives(t[i : i + _CHUNK])) for i in range(0, t.size, _CHUNK)], axis=1
    )


def _roots(ref: ReferenceModel, t: np.ndarray, f: np.ndarray, order: int) -> np.ndarray:
    """Zeros of the ``order``-th derivative bracketed by sign changes of ``f`` on ``t``."""

    def g(x: float) -> float:
        return float(ref.derivatives(np.array([x]))[order][0])

    out = list(t[1:-1][(f[1:-1] == 0.0) & (f[:-2] * f[2:] < 0.0)])  # exact zeros on the grid
    for i in np.flatnonzero(f[:-1] * f[1:] < 0.0):
        out.append(brentq(g, t[i], t[i + 1], xtol=ROOT_TOL, rtol=4.0 * np.finfo(float).eps))
    return np.sort(np.asarray(out, dtype=np.float64))


def _numeric_events(ref: ReferenceModel, duration: float) -> np.ndarray:
    t = _grid(ref, duration)
    d = _derivs_on(ref, t)
    zeros = _roots(ref, t, d[1], 1)
    zeros = zeros[(zeros > ROOT_TOL) & (zeros < duration)]
    extrema = _roots(ref, t, d[2], 2)
    starts = np.concatenate([[0.0], zeros])
    ends = np.concatenate([zeros, [duration]])
    rows = []
    for a, b in zip(starts, ends, strict=True):
        cand = np.concatenate([[a, b], extrema[(extrema > a) & (extrema < b)]])
        v = ref.derivatives(cand)[1]
        k = int(np.argmax(np.abs(v)))
        rows.append((a, cand[k]))
    out = np.array(rows, dtype=np.float64).reshape(-1, 2)
    dc = ref.derivatives(out[:, 1])
    return np.column_stack([out, dc[0], dc[1]])


def derivative_bounds(ref: ReferenceModel, duration: float) -> dict[str, Any]:
    """max |θ̇d| [rad/s], |θ̈d| [rad/s²], |θd⁽³⁾| [rad/s³] of ``ref`` and the method.

    Sine and trapezoid: closed form (the supremum over all t). Multisine and chirp: the maximum
    on the grid over [0, duration] times 1 + :data:`GRID_MARGIN`, capped for the multisine by
    the closed-form Σ a_i·w_i^k (which holds for every t)."""
    if isinstance(ref, SineReference):
        a, w = ref.amplitude, ref.frequency
        vals, method = [a * w, a * w * w, a * w**3], "analytic"
    elif isinstance(ref, TrapezoidReference):
        v, tc = ref.speed, ref.corner_time
        # max b' = b'(½) = 15/8; max |b''| = b''((3 − √3)/6) = 10/√3
        vals, method = [v, v * 1.875 / tc, v * 10.0 / (math.sqrt(3.0) * tc * tc)], "analytic"
    else:
        d = _derivs_on(ref, _grid(ref, duration))
        vals = [float(np.max(np.abs(d[k]))) * (1.0 + GRID_MARGIN) for k in (1, 2, 3)]
        method = f"grid maximum ({GRID_PER_PERIOD} points per shortest period) + {GRID_MARGIN:g}"
        if isinstance(ref, MultisineReference):
            amps = [(math.radians(c.amplitude_deg), c.frequency) for c in ref.components]
            cap = [sum(a * w**k for a, w in amps) for k in (1, 2, 3)]
            vals = [min(v, c) for v, c in zip(vals, cap, strict=True)]
    return {
        "max_speed_rad_s": vals[0],
        "max_acceleration_rad_s2": vals[1],
        "max_jerk_rad_s3": vals[2],
        "method": method,
    }
