"""Start values of the valve's stops and rate limit for ``identify`` (SPEC §10, §12).

The spool stop S [V] and the slew limit R [V/s] are not smooth parameters: a sample's
residual depends on S only while the valve is at its stop, and not at all where it never
gets there. The model keeps them exact (the kernel's projection, no smoothed saturation: a
smoothed stop would act below S and bias the estimate), which leaves the sum of squares
continuous and piecewise smooth in S and R, so Levenberg–Marquardt and the Gauss–Newton
intervals apply near a solution at which some samples are at the limit. Two things are
not local, and this module does them: where to start (a limit set above every excursion of
the valve has a zero gradient, a limit far below it is a poor start), and whether the logs
show the limit at all. With the other parameters and the segment states of a fit without
the limit free, the cost is evaluated on a grid between where the limit would act on every
large excursion and where it would act on none (one simulation per point): the best point
is the start; when the best is "never reached", the logs do not show the limit and it is
reported as not identifiable. After the fit the flat-direction test of
:mod:`ehstune.identify.intervals` catches a limit that no sample reaches at the estimate.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np

from .problem import Problem, cost

#: Grid of the scan, as fractions of the way from the lowest admissible limit (u_max for the
#: stop, 0 for the rate limit) to the unlimited valve's peak excursion.
#: Finer grids after the first, and their points a side.
ZOOM_LEVELS = 4
ZOOM_POINTS = 7
SCAN_FRACTIONS: tuple[float, ...] = tuple(np.round(np.linspace(0.0, 0.96, 13), 4))


def peak(pb: Problem, name: str) -> float:
    """Largest |x_v| [V] (``spool_limit``) or |ẋ_v| [V/s] (``valve_rate_limit``) of the
    valve without that limit over the logs of ``pb``, at its parameters."""
    vals = {**pb.values, name: math.inf}
    peaks = [pb.model.valve_peaks(vals, g.u) for g in pb.logs]
    j = 0 if name == "spool_limit" else 1
    return max(p[j] for p in peaks)


def _grid(pb: Problem, name: str, lowest: float) -> list[float]:
    """Candidate values of the limit ``name``, ascending, +inf ("never reached") last."""
    top = peak(pb, name)
    if top <= lowest * (1.0 + 1e-9):
        return [math.inf]
    xs = sorted({float(lowest + f * (top - lowest)) for f in SCAN_FRACTIONS} - {0.0})
    return [*xs, math.inf]


def scan_limits(
    pb: Problem, lowest: dict[str, float], states: list[np.ndarray]
) -> dict[str, float | None]:
    """Start values of the valve limits named in ``lowest`` (name → smallest admissible
    value) at the parameters of ``pb`` and the segment states ``states``: the cost on the
    product of the limits' grids (the stop and the rate limit act together: a slower spool
    reaches its stop later), then :data:`ZOOM_LEVELS` finer product grids of
    :data:`ZOOM_POINTS` points a side, each spanning two steps of the previous one either
    side of its best point (the basin of a limit the valve sits at is narrow: ±0.5 % of
    the stop, ±1 % of the rate limit on a 0.3 s log). None for a limit whose best value is
    "never reached". Costs a few hundred simulations."""
    names = list(lowest)
    base = {**pb.values, **{n: math.inf for n in names}}
    grids = [_grid(replace(pb, values=base), n, lowest[n]) for n in names]

    def best_of(grids: list[list[float]]) -> tuple[dict[str, float], float]:
        best, best_c = {n: math.inf for n in names}, math.inf
        for combo in itertools.product(*grids):
            x = dict(zip(names, combo, strict=True))
            c = cost(replace(pb, values={**pb.values, **x}), states)
            if c < best_c:
                best, best_c = x, c
        return best, best_c

    best, _ = best_of(grids)
    steps = {n: (g[-2] - g[0]) / max(len(g) - 2, 1) if len(g) > 2 else 0.0
             for n, g in zip(names, grids, strict=True)}  # fmt: skip
    for _ in range(ZOOM_LEVELS):
        if all(math.isinf(best[n]) for n in names):
            break
        zoom = []
        for n in names:
            x, h = best[n], 2.0 * steps[n]
            if math.isinf(x) or h <= 0.0:
                zoom.append([x])
                continue
            pts = np.linspace(max(x - h, lowest[n]), x + h, ZOOM_POINTS)
            zoom.append(sorted({float(v) for v in pts if v > 0.0} | {x}))
            steps[n] = (pts[-1] - pts[0]) / (ZOOM_POINTS - 1)
        best, _ = best_of(zoom)
    return {n: (None if math.isinf(x) else x) for n, x in best.items()}
