"""Reference governor (issue 13): the law tracks a shaped reference θr instead of θd.

When the valve cannot deliver the reference's peak speed, a causal feedback law tracks until
it hits the speed limit and then only lags: the error is one-signed, about one peak per
half-cycle. The ``rate`` governor replaces θd around each peak-speed instant t_c by a ramp of
the speed r̂ the actuator can actually reach, through θd(t_c)::

    θr(t) = θd(t_c) + σ·r̂·(t − t_c),   σ = sign θ̇d(t_c),

from the instant the ramp meets θd before t_c (θr leads θd) to the instant it meets θd again
after t_c (θr lags): the error splits around zero. Outside the ramp θr = θd. On the ramp
θ̇r = σ·r̂ and θ̈r = θr⁽³⁾ = 0; at its two ends θ̇r steps (θr itself is continuous). No blend:
the laws take bounded derivative steps without harm and a blend would move the crossing.

The ramp's ends are found online, sample by sample, from the sign of
d(t) = σ·(θc + σ·r̂·(t − t_c) − θd(t)): the ramp starts at the first sample before t_c where d
turns positive after having been negative in the half-cycle, and ends at the first sample
after t_c where d is positive again. This needs θd at t only, so it works for any reference
with a preview of its half-cycles (no root finding on θd).

Learning, per direction σ (a speed estimate r̂₊, r̂₋): at the end of each half-cycle, if the
peak error |θ − θr| of the half-cycle exceeded ``tolerance_deg`` while the observed peak speed
σ·ω stayed below r̂ (the actuator could not follow), r̂ moves toward ``usage`` × that observed
speed by the fraction ``down``; otherwise r̂ grows by the factor 1 + ``up``, or by
``valve_usage`` × u_max / ū when that is larger, ū the mean of σ·clip(u_cmd) on the ramp (the
flow, so the speed, scales with the command: the speed the valve could give at that usage). A
half-cycle whose spare flow alone releases its direction (r̂ ≥ |θ̇d(t_c)|) releases both: the
plant got faster (a lower load, a δ_f switch). A half-cycle
shapes only while r̂ < |θ̇d(t_c)| (released otherwise), and r̂ is kept ≥ ``floor`` × |θ̇d(t_c)|
so that the ramp meets θd inside the half-cycle (a sine needs r̂ > 2/π·a·w).

Start: r̂ is unlimited in both directions (``init_factor`` = 0), so a case with flow to spare
is never shaped. The first half-cycle that learns a limit copies it to the other direction
while that one is still unlimited (a guess, flagged in the state), so the next half-cycle is
shaped already; a guess released by its own half-cycle's spare flow releases only itself.
``init_factor`` > 0 starts r̂ at that multiple of the valve's no-load speed
kt·u_max·√((Ps − Pr)/2)/A instead: it shapes from the first half-cycle, but a start below a
milder case's peak reference speed costs that case its first half-cycles.

Preview: ``events`` (n, 4), one row per half-cycle of θ̇d: (t_start, t_c, θd(t_c), θ̇d(t_c)),
with t_start the zero of θ̇d that starts it (0 for the first) and t_c its peak-|θ̇d| instant.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numba as nb
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .plant import PlantParams
from .reference import Reference

#: The governor's parameters in the kernel row (after :meth:`Governor.row`), in order.
GOV_PARAMS: tuple[str, ...] = (
    "r0", "down", "up", "tolerance", "usage", "floor", "u_release", "u_max",
)  # fmt: skip
#: The governor's state rows: half-cycle index, r̂₊, r̂₋ [rad/s], phase, peak σ·ω [rad/s],
#: peak |θ − θr| [rad] of the current half-cycle, and the sum of σ·clip(u_cmd) [V] and the
#: number of samples on its ramp; then which estimate is a guess copied from the other
#: direction (+1: r̂₊, −1: r̂₋, 0: neither).
GOV_STATE: tuple[str, ...] = (
    "gov_index", "gov_rp", "gov_rn", "gov_phase", "gov_wpk", "gov_emax", "gov_usum", "gov_un",
    "gov_guess",
)  # fmt: skip
NGP, NGS = len(GOV_PARAMS), len(GOV_STATE)
#: Searchable parameters of the ``rate`` governor (``[search.governor]``).
SEARCHABLE: tuple[str, ...] = (
    "init_factor", "down", "up", "tolerance_deg", "usage", "floor", "valve_usage",
)  # fmt: skip

UNLIMITED = 1e9  # rad/s: r̂ of a governor that has not learnt a limit yet
# Phases of a half-cycle: waiting for d < 0, armed (d < 0 seen), on the ramp, ramp done.
_WAIT, _ARMED, _RAMP, _DONE = 0.0, 1.0, 2.0, 3.0


class Governor(BaseModel):
    """The ``[governor]`` section: ``kind = "off"`` (default) or ``"rate"`` with its parameters."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    kind: Literal["off", "rate"] = "off"
    init_factor: float = Field(0.0, ge=0.0, le=10.0, allow_inf_nan=False)  # × no-load speed
    down: float = Field(0.7, gt=0.0, le=1.0, allow_inf_nan=False)
    up: float = Field(0.05, ge=0.0, le=10.0, allow_inf_nan=False)
    tolerance_deg: float = Field(0.2, gt=0.0, le=45.0, allow_inf_nan=False)  # deg
    usage: float = Field(1.0, gt=0.0, le=2.0, allow_inf_nan=False)
    floor: float = Field(0.7, gt=0.0, lt=1.0, allow_inf_nan=False)
    valve_usage: float = Field(0.9, gt=0.0, le=1.0, allow_inf_nan=False)

    @property
    def on(self) -> bool:
        return self.kind != "off"

    def params(self) -> dict[str, float]:
        """The searchable parameters by name (what trials and gains files store)."""
        return {k: float(getattr(self, k)) for k in SEARCHABLE}

    def with_params(self, values: dict[str, float]) -> Governor:
        """A copy with some parameters replaced (validated)."""
        return Governor.model_validate({**self.model_dump(), **values})

    def row(self, plant: PlantParams) -> tuple[float, ...]:
        """The kernel row (:data:`GOV_PARAMS`) for the nominal ``plant``: SI units."""
        r0 = self.init_factor * no_load_speed(plant) if self.init_factor > 0.0 else UNLIMITED
        return (
            r0, self.down, self.up, math.radians(self.tolerance_deg), self.usage, self.floor,
            self.valve_usage * plant.u_max, plant.u_max,
        )  # fmt: skip


def no_load_speed(plant: PlantParams) -> float:
    """Largest speed the valve can drive [rad/s]: kt·u_max·√((Ps − Pr)/2)/A (P1 = P2)."""
    return plant.kt * plant.u_max * math.sqrt(0.5 * (plant.Ps - plant.Pr)) / plant.A


def sine_events(amp: float, w: float, duration: float) -> np.ndarray:
    """Preview of θd = amp·sin(w·t) on [0, duration]: one row per half-cycle of θ̇d,
    (t_start, t_c, θd(t_c), θ̇d(t_c)); shape (n, 4). The first half-cycle starts at 0 with
    its peak speed there; half-cycle k ≥ 1 starts at (2k − 1)·π/(2w) and peaks at k·π/w."""
    n = math.floor(duration * w / math.pi + 0.5) + 2
    out = np.empty((n, 4))
    for k in range(n):
        t_c = k * math.pi / w
        out[k, 0] = 0.0 if k == 0 else (2 * k - 1) * math.pi / (2.0 * w)
        out[k, 1] = t_c
        out[k, 2] = amp * math.sin(w * t_c)
        out[k, 3] = amp * w * math.cos(w * t_c)
    return out


NO_EVENTS = np.zeros((0, 4))  # the preview of a loop without governor
OFF = Governor()  # the governor switched off: the law tracks θd


@nb.njit(cache=True, inline="always")
def _learn(
    r: float, wc: float, wpk: float, emax: float, usum: float, un: float, gp: tuple
) -> tuple[float, bool]:
    """r̂ of one direction after a half-cycle with peak reference speed |wc|, observed peak
    speed ``wpk``, peak error ``emax`` and, on its ramp, ``un`` samples of σ·clip(u_cmd)
    summing to ``usum`` (see the module docstring); and whether the valve had spare flow."""
    r_eff = min(r, abs(wc))
    if emax > gp[3] and wpk < r_eff:
        return min(max(r_eff + gp[1] * (gp[4] * wpk - r_eff), 0.0), UNLIMITED), False
    if r >= abs(wc):
        return r, False  # released: stays released
    f = 1.0 + gp[2]
    if un > 0.0:  # the speed the valve could give at valve_usage·u_max, flow ∝ mean command
        f = max(f, gp[6] * un / usum) if usum > 0.0 else UNLIMITED
    r_new = min(r_eff * f, UNLIMITED)
    return r_new, r_new >= abs(wc) and f > 1.0 + gp[2]


@nb.njit(cache=True, inline="always")
def gov_init(gp: tuple) -> tuple:
    """Initial governor state (:data:`GOV_STATE`) for the kernel row ``gp``."""
    return (0.0, gp[0], gp[0], _WAIT, -UNLIMITED, 0.0, 0.0, 0.0, 0.0)


@nb.njit(cache=True, inline="always")
def gov_step(
    t: float,
    rd: tuple[float, float, float, float],
    th: float,
    om: float,
    uc: float,
    events: np.ndarray,
    gs: tuple,
    gp: tuple,
) -> tuple:
    """One sample of the governor: θd and its derivatives ``rd`` at ``t`` [s], the measured
    θ [rad] and ω [rad/s], the law's last command ``uc`` [V], the preview ``events``, the
    state ``gs`` (:data:`GOV_STATE`) and the kernel row ``gp`` (:data:`GOV_PARAMS`).
    Returns ((θr, θ̇r, θ̈r, θr⁽³⁾), state after)."""
    idx, rp, rn, phase, wpk, emax, usum, un, guess = gs
    n_ev = events.shape[0]
    i = int(idx)
    # advance to the half-cycle that contains t, learning at the end of each one
    while i + 1 < n_ev and t >= events[i + 1, 0]:
        wc = events[i, 3]
        if wc != 0.0:
            sg = 1.0 if wc > 0.0 else -1.0
            r_old, r_oth = (rp, rn) if wc > 0.0 else (rn, rp)
            r_new, spare = _learn(r_old, wc, wpk, emax, usum, un, gp)
            was_guess = guess == sg
            if was_guess:
                guess = 0.0  # its own half-cycle has tested it
            if spare:  # the plant got faster (a lower load, a δ_f switch): release both,
                r_new = UNLIMITED  # unless this estimate was only the other one's guess
                if not was_guess:
                    r_oth = UNLIMITED
                    guess = 0.0
            elif r_new < abs(wc) <= r_old and r_oth >= UNLIMITED:
                r_oth, guess = r_new, -sg  # a first limit: the other direction starts there
            rp, rn = (r_new, r_oth) if wc > 0.0 else (r_oth, r_new)
        i += 1
        phase, wpk, emax, usum, un = _WAIT, -UNLIMITED, 0.0, 0.0, 0.0
    if n_ev == 0:
        return rd, gs
    t_c, th_c, wc = events[i, 1], events[i, 2], events[i, 3]
    sg = 1.0 if wc >= 0.0 else -1.0
    r = max(rp if wc >= 0.0 else rn, gp[5] * abs(wc))
    ramp = th_c + sg * r * (t - t_c)
    d = sg * (ramp - rd[0])
    if r < abs(wc):
        if phase == _WAIT and (d < 0.0 or t_c <= events[i, 0]):
            phase = _ARMED
        if phase == _ARMED and ((t < t_c and d > 0.0) or (t >= t_c and t_c <= events[i, 0])):
            phase = _RAMP
        elif phase == _RAMP and t > t_c and d > 0.0:
            phase = _DONE
        elif phase == _ARMED and t >= t_c:
            phase = _DONE  # the ramp never met θd before t_c: no shaping this half-cycle
    if phase == _RAMP:
        out = (ramp, sg * r, 0.0, 0.0)
        usum += sg * min(max(uc, -gp[7]), gp[7])
        un += 1.0
    else:
        out = rd
    wpk = max(wpk, sg * om)
    emax = max(emax, abs(th - out[0]))
    return out, (float(i), rp, rn, phase, wpk, emax, usum, un, guess)


@nb.njit(cache=True, inline="always")
def gov_init_rows(w: np.ndarray, l: int, L: int, v0: int, gp: np.ndarray) -> None:
    """Lane ``l``'s governor rows of a workspace (see :mod:`ehstune.sim.kernel`): the state
    (:data:`GOV_STATE`, from :func:`gov_init`) at rows ``v0`` …, then the kernel row ``gp``
    (:data:`GOV_PARAMS`)."""
    for j in range(NGP):
        w[(v0 + NGS + j) * L + l] = gp[j]
    w[v0 * L + l] = 0.0
    w[(v0 + 1) * L + l] = gp[0]
    w[(v0 + 2) * L + l] = gp[0]
    w[(v0 + 3) * L + l] = _WAIT
    w[(v0 + 4) * L + l] = -UNLIMITED
    w[(v0 + 5) * L + l] = 0.0
    w[(v0 + 6) * L + l] = 0.0
    w[(v0 + 7) * L + l] = 0.0
    w[(v0 + 8) * L + l] = 0.0


def preview(ref: Reference, duration: float) -> np.ndarray:
    """The governor's preview (``events``) of the reference ``ref`` over [0, duration] [s]:
    the reference's own ``events`` (any kind), shape (n, 4), computed one period (a tenth of
    the run for a reference without period) past ``duration``: the reference goes on after
    the run, and the last half-cycle's true peak may lie beyond it (``events`` clips a peak
    to its horizon)."""
    period = ref.period()
    margin = period if period is not None else 0.1 * duration
    return np.ascontiguousarray(ref.events(duration + margin), dtype=np.float64)


def governor_rows(
    governors: Governor | Sequence[Governor] | None, n_rows: int, plant: PlantParams
) -> tuple[bool, np.ndarray]:
    """Whether a batch of ``n_rows`` gain rows runs a governor, and the kernel rows
    (n_rows, :data:`NGP`): one governor for all rows or one per row (of one kind)."""
    if governors is None:
        return False, np.zeros((n_rows, NGP))
    gs = [governors] * n_rows if isinstance(governors, Governor) else list(governors)
    if len(gs) != n_rows:
        raise ValueError(f"{len(gs)} governor settings for {n_rows} gain rows")
    if len({g.kind for g in gs}) > 1:
        raise ValueError("one governor kind per batch")
    on = bool(gs) and gs[0].on
    rows = np.array([g.row(plant) for g in gs], dtype=np.float64) if on else np.zeros((n_rows, NGP))
    return on, np.ascontiguousarray(rows.reshape(n_rows, NGP))
