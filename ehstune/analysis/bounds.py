"""Perturbation bounds of SPEC §6 over a scenario set, and the jumps excluded from them.

The perturbations themselves are computed in closed form along the reference trajectory by
:mod:`ehstune.analysis.perturbations`. Each "auto" bound is the safety factor × the maximum over the
scenario set and [0, duration]. Jumps of d2 — the δ_f switch and, through the leakage, each
friction reversal θ̇d = 0 — are not part of ḋ22 and so not of δ2; they are listed as
:class:`BoundEvent`. δ1 cannot be seen along the reference (s2 = 0 there): "auto" gives 0.

Time grid: between jumps everything depends on t only through the reference phase w·t, so
each constant-δ_f piece [t_a, t_b] of a run is evaluated at the phases of one period that occur
in it (:data:`POINTS_PER_PERIOD` = 2048 per period) plus its two end points — the cost does
not grow with the duration. For the sine the quantities are smooth in the phase with
harmonics of w that decay fast (products of sin/cos of order ≤ 3 and 1/V(θ), whose expansion
decays like (A·a/V0)^2k ≈ 0.1^k), so the grid underestimates the peak of a harmonic m·w by at
most (π·m/2048)²/2 < 1e-4 for m ≤ 8, far below the safety factor. ``tests/test_bounds.py``
checks the result against a dense evaluation at every controller sample.

The other kinds: a trapezoid is periodic too (one rise, hold, fall and hold); a reference
without a period (multisine, chirp) is evaluated over the whole run at
:data:`POINTS_PER_SHORTEST` points per period of its fastest frequency (the chirp's largest
φ'(t) in the run), so its cost grows with the duration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from ..sim.plant import PlantParams
from ..sim.reference import Reference, SineReference
from ..sim.scenarios import ScenarioSet
from ..sim.simulation import Simulation, true_plant
from .perturbations import along_reference

if TYPE_CHECKING:
    from ..study import StabilityConfig, Study

#: Samples per reference period of the evaluation grid (see the module docstring).
POINTS_PER_PERIOD = 2048
#: Samples per period of the fastest frequency of a reference without a period.
POINTS_PER_SHORTEST = 512

#: Largest number of (scenario, phase) points evaluated at once (bounds the memory).
_CHUNK_POINTS = 1 << 20
_MAX_KEYS = ("delta0", "D2", "delta2", "u")  # d1, d2, ḋ2, reference command

BOUND_NAMES: tuple[str, ...] = ("delta0", "delta1", "delta2", "D2")
#: Unit of each bound (SPEC §6): d1 [rad/s²], d2 [rad/s³], ḋ22 [rad/s⁴], |d21|/|s2|^½.
BOUND_UNITS: dict[str, str] = {
    "delta0": "rad/s^2",
    "delta1": "rad^0.5/s^2",
    "delta2": "rad/s^4",
    "D2": "rad/s^3",
}


class BoundEvent(NamedTuple):
    """A jump of d2 that is excluded from δ2.

    ``kind`` is ``"delta_f_switch"`` (one per scenario that switches inside the run) or
    ``"friction_reversal"`` (one summary for the set: ``occurrences`` reversals θ̇d = 0 per run, the
    first at ``time_s``, ``jump`` the largest over the set, found in ``scenario``).
    ``jump`` is d2(t⁺) − d2(t⁻) [rad/s³].
    """

    kind: str
    scenario: int
    time_s: float
    jump: float
    occurrences: int = 1

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "scenario": self.scenario,
            "time_s": self.time_s,
            "jump_rad_s3": self.jump,
            "occurrences": self.occurrences,
        }


@dataclass(frozen=True)
class PerturbationBounds:
    """The bounds of SPEC §6 used by the stability checks, SI units.

    ``delta0`` ≥ sup|d1| [rad/s²]; ``delta1``: |d21| ≤ δ1·|s2|^½ [rad^½/s²]; ``delta2`` ≥
    sup|ḋ22| [rad/s⁴]; ``D2`` ≥ sup|d2| [rad/s³]. An "auto" bound is ``safety`` × the
    estimate in ``estimated`` (which is always computed, also for user values); ``origin``
    says "auto" or "user" per bound. ``worst`` gives (scenario index, time [s]) of each
    estimate's maximum. ``reference_command_peak_V`` is the largest valve command the
    reference needs on the true plant (unclipped; +inf if |PL| would reach Ps − Pr).
    ``reference_bounds`` holds the reference's max |θ̇d|, |θ̈d|, |θd⁽³⁾| and how they were
    found (:func:`ehstune.sim.preview.derivative_bounds`).
    """

    delta0: float
    delta1: float
    delta2: float
    D2: float
    safety: float
    origin: dict[str, str]
    events: list[BoundEvent] = field(default_factory=list)
    estimated: dict[str, float] = field(default_factory=dict)
    worst: dict[str, tuple[int, float]] = field(default_factory=dict)
    reference_command_peak_V: float = math.nan
    grid_step_s: float = math.nan
    n_scenarios: int = 0
    reference_bounds: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (non-finite numbers as ``None``); inverse of :meth:`from_dict`."""

        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        return {
            **{k: float(getattr(self, k)) for k in BOUND_NAMES},
            "safety": self.safety,
            "units": dict(BOUND_UNITS),
            "origin": dict(self.origin),
            "estimated": {k: float(v) for k, v in self.estimated.items()},
            "worst": {k: {"scenario": s, "time_s": t} for k, (s, t) in self.worst.items()},
            "events": [e.to_dict() for e in self.events],
            "reference_command_peak_V": num(self.reference_command_peak_V),
            "grid_step_s": num(self.grid_step_s),
            "n_scenarios": self.n_scenarios,
            "reference_bounds": dict(self.reference_bounds),
        }

    def to_table(self, u_max: float | None = None) -> str:
        """A readable table of the bounds (units, origin, estimate, worst case) and events."""
        lines = [
            f"perturbation bounds over {self.n_scenarios} scenario(s) along the reference "
            f"(safety {self.safety:g} on auto bounds)",
            f"{'bound':<7} {'value':>11} {'unit':<12} {'origin':<6} {'estimate':>11}  worst at",
        ]
        for k in BOUND_NAMES:
            est = self.estimated.get(k, math.nan)
            at = self.worst.get(k)
            where = f"scenario {at[0]}, t = {at[1]:.4g} s" if at and est > 0.0 else "-"
            lines.append(
                f"{k:<7} {getattr(self, k):>11.4g} {BOUND_UNITS[k]:<12} "
                f"{self.origin.get(k, '?'):<6} {est:>11.4g}  {where}"
            )
        lim = f" (u_max = {u_max:g} V)" if u_max is not None else ""
        lines.append(
            f"the reference needs a valve command up to {self.reference_command_peak_V:.4g} V{lim}"
        )
        rb = self.reference_bounds
        if rb:
            lines.append(
                f"the reference moves at most {rb['max_speed_rad_s']:.4g} rad/s, "
                f"{rb['max_acceleration_rad_s2']:.4g} rad/s^2, {rb['max_jerk_rad_s3']:.4g} "
                f"rad/s^3 ({rb['method']})"
            )
        if not self.events:
            lines.append("events: none (no jump of d2 in the runs)")
        else:
            lines.append("events (jumps of d2, excluded from delta2):")
        for e in self.events:
            many = f" (largest of {e.occurrences} per run)" if e.occurrences > 1 else ""
            lines.append(
                f"  {e.kind:<18} scenario {e.scenario:<4} t = {e.time_s:<8.4g} s  "
                f"jump {e.jump:+.4g} rad/s^3{many}"
            )
        return "\n".join(lines)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PerturbationBounds:
        """Rebuild from :meth:`to_dict` output (e.g. ``study.json["bounds"]``)."""
        events = [
            BoundEvent(
                str(e["kind"]),
                int(e["scenario"]),
                float(e["time_s"]),
                float(e["jump_rad_s3"]),
                int(e.get("occurrences", 1)),
            )
            for e in d.get("events", [])
        ]
        peak = d.get("reference_command_peak_V")
        step = d.get("grid_step_s")
        return cls(
            delta0=float(d["delta0"]),
            delta1=float(d["delta1"]),
            delta2=float(d["delta2"]),
            D2=float(d["D2"]),
            safety=float(d.get("safety", 1.0)),
            origin={str(k): str(v) for k, v in d.get("origin", {}).items()},
            events=events,
            estimated={str(k): float(v) for k, v in d.get("estimated", {}).items()},
            worst={
                str(k): (int(v["scenario"]), float(v["time_s"]))
                for k, v in d.get("worst", {}).items()
            },
            reference_command_peak_V=math.inf if peak is None else float(peak),
            grid_step_s=math.nan if step is None else float(step),
            n_scenarios=int(d.get("n_scenarios", 0)),
            reference_bounds=dict(d.get("reference_bounds", {})),
        )


def evaluation_phases(reference: Reference, duration: float) -> np.ndarray:
    """Times [s] of one reference period at :data:`POINTS_PER_PERIOD` phases, shape (N,), or
    of the whole run [0, ``duration``] for a reference without a period."""
    step = phase_step(reference, duration)
    if reference.period() is None:
        return np.arange(math.floor(duration / step) + 1) * step
    return np.arange(POINTS_PER_PERIOD) * step


def phase_step(reference: Reference, duration: float) -> float:
    """Step [s] of the phase grid of :func:`evaluation_phases`."""
    if isinstance(reference, SineReference):
        return 2.0 * math.pi / (reference.frequency * POINTS_PER_PERIOD)
    period = reference.period()
    if period is None:
        return 2.0 * math.pi / (reference.max_frequency(duration) * POINTS_PER_SHORTEST)
    return period / POINTS_PER_PERIOD


def _switch_sample_time(switch_time: np.ndarray, simulation: Simulation) -> np.ndarray:
    """Time [s] of the first controller sample t_k ≥ switch time (SPEC §1 semantics)."""
    ts = simulation.sample_time
    with np.errstate(invalid="ignore"):
        k = np.ceil(switch_time / ts - 1e-9)
    return np.where(np.isfinite(switch_time), k * ts, np.inf)


class _Pieces(NamedTuple):
    """The (at most two) constant-δ_f pieces [t_a, t_b] of each run, each shape (S, 2)."""

    t_a: np.ndarray
    t_b: np.ndarray
    delta_f: np.ndarray
    valid: np.ndarray


def _pieces(sc: ScenarioSet, simulation: Simulation) -> _Pieces:
    t_sw = _switch_sample_time(sc.switch_time, simulation)
    dur = simulation.duration
    t_a = np.column_stack([np.zeros(len(sc)), np.minimum(np.maximum(t_sw, 0.0), dur)])
    t_b = np.column_stack([np.minimum(t_sw, dur), np.full(len(sc), dur)])
    valid = np.column_stack([t_sw > 0.0, t_sw < dur])
    return _Pieces(t_a, t_b, np.column_stack([sc.delta_f_before, sc.delta_f_after]), valid)


def _events(
    plant: PlantParams, reference: Reference, simulation: Simulation, sc: ScenarioSet
) -> list[BoundEvent]:
    """δ_f switch events (one per switching scenario) and a friction-reversal summary."""
    out: list[BoundEvent] = []
    pc = _pieces(sc, simulation)
    t_sw = pc.t_a[:, 1:]
    jump = (
        along_reference(plant, reference, sc, t_sw, pc.delta_f[:, 1:]).d2
        - along_reference(plant, reference, sc, t_sw, pc.delta_f[:, :1]).d2
    )[:, 0]
    for i in np.flatnonzero(pc.valid.all(axis=1) & (pc.delta_f[:, 0] != pc.delta_f[:, 1])):
        out.append(BoundEvent("delta_f_switch", int(i), float(t_sw[i, 0]), float(jump[i])))
    # the starts of the reference's half-cycles after the first (zeros of θ̇d; a trapezoid's
    # ramp starts, where the speed leaves a hold: counted as a whole reversal, an upper bound)
    half = reference.events(simulation.duration)
    t_rev = half[1:, 0]
    if t_rev.size and np.any((sc.friction > 0.0) & (sc.leakage_scale > 0.0)):
        s_after = np.sign(half[1:, 3])  # sgn θ̇d after t_rev
        best = (-1.0, 0, 0.0)  # (|jump|, scenario, jump)
        # S × reversals grows with the duration: evaluate it in chunks of scenarios so that
        # the memory stays bounded (65 536 scenarios × 3600 s would otherwise take 5.6 GiB)
        per = max(1, _CHUNK_POINTS // t_rev.size)
        for start in range(0, len(sc), per):
            idx = np.arange(start, min(start + per, len(sc)))
            part = sc.subset(idx)
            df = np.where(t_rev[None, :] < t_sw[idx], pc.delta_f[idx, :1], pc.delta_f[idx, 1:])
            d2_jump = (
                along_reference(plant, reference, part, t_rev, df, s_after).d2
                - along_reference(plant, reference, part, t_rev, df, -s_after).d2
            )
            i_s, i_t = np.unravel_index(int(np.argmax(np.abs(d2_jump))), d2_jump.shape)
            if abs(d2_jump[i_s, i_t]) > best[0]:
                best = (abs(float(d2_jump[i_s, i_t])), int(idx[i_s]), float(d2_jump[i_s, i_t]))
        out.append(
            BoundEvent("friction_reversal", best[1], float(t_rev[0]), best[2], int(t_rev.size))
        )
    return out


def _maxima(
    plant: PlantParams, reference: Reference, simulation: Simulation, sc: ScenarioSet
) -> dict[str, tuple[float, int, float]]:
    """Key → (max |value|, scenario, time [s]) for d1, d2, ḋ2 and the reference command.

    Each constant-δ_f piece [t_a, t_b] is evaluated on the phase grid restricted to the
    phases that occur in it, plus its two end points (the one-sided limits at jumps).
    """
    tau = evaluation_phases(reference, simulation.duration)
    period = reference.period()
    if isinstance(reference, SineReference):
        period = 2.0 * math.pi / reference.frequency
    pc = _pieces(sc, simulation)
    best = {k: (-1.0, 0, 0.0) for k in _MAX_KEYS}
    for j in range(2):
        ta, tb = pc.t_a[:, j, None], pc.t_b[:, j, None]
        if period is None:  # the grid covers the run: each piece takes its own times
            t_first = np.broadcast_to(tau[None, :], (len(sc), tau.size))
            ok = pc.valid[:, j, None] & (t_first >= ta) & (t_first <= tb)
        else:
            # first time ≥ t_a at which each phase occurs; covered if that is ≤ t_b
            t_first = ta + np.mod(tau[None, :] - ta, period)
            ok = pc.valid[:, j, None] & (t_first <= tb)
        ends = np.column_stack([ta[:, 0], tb[:, 0]])
        for t, mask, grid in ((tau, ok, t_first), (ends, pc.valid[:, j, None], ends)):
            al = along_reference(plant, reference, sc, t, pc.delta_f[:, j, None])
            for key, arr in zip(_MAX_KEYS, (al.d1, al.d2, al.d2_dot, al.u_ref), strict=True):
                a = np.where(mask, np.abs(arr), -1.0)
                i = int(np.argmax(a))
                i_s, i_t = np.unravel_index(i, a.shape)
                if a.flat[i] > best[key][0]:
                    best[key] = (float(a.flat[i]), int(i_s), float(grid[i_s, i_t]))
    return best


def estimate_bounds(
    plant: PlantParams,
    reference: Reference,
    simulation: Simulation,
    scenarios: ScenarioSet,
    config: StabilityConfig,
) -> PerturbationBounds:
    """δ0, δ1, δ2, D2 over ``scenarios`` along the reference (SPEC §6), SI units.

    Each "auto" bound is ``config.safety`` × the maximum over scenarios and time [0, duration]
    of |d1| (δ0), |d2| (D2, jumps included) or |ḋ22| (δ2, jumps excluded and listed in
    ``events``); δ1 "auto" is 0. User values are taken as given (no safety factor).
    """
    if len(scenarios) == 0:
        raise ValueError("the scenario set is empty")
    n_grid = evaluation_phases(reference, simulation.duration).size
    per = max(1, _CHUNK_POINTS // n_grid)
    best = {k: (-1.0, 0, 0.0) for k in _MAX_KEYS}
    for start in range(0, len(scenarios), per):
        idx = np.arange(start, min(start + per, len(scenarios)))
        for k, (v, i_s, t) in _maxima(plant, reference, simulation, scenarios.subset(idx)).items():
            if v > best[k][0]:
                best[k] = (v, int(idx[i_s]), t)
    # SPEC §10: a load-torque step adds |T_L|/I (true inertia) to d1; the largest load is
    # added to the largest friction term, an upper bound when they sit in different scenarios
    inertia = true_plant(plant, scenarios)[0][:, 0]
    load = float(np.max(np.abs(scenarios.effect("load_torque")) / inertia, initial=0.0))
    estimated = {
        "delta0": best["delta0"][0] + load,
        "delta1": 0.0,
        "delta2": best["delta2"][0],
        "D2": best["D2"][0],
    }
    values: dict[str, float] = {}
    origin: dict[str, str] = {}
    for k in BOUND_NAMES:
        given = getattr(config, k)
        auto = isinstance(given, str)  # the only string a bound may hold is "auto"
        values[k] = config.safety * estimated[k] if auto else float(given)
        origin[k] = "auto" if auto else "user"
    return PerturbationBounds(
        delta0=values["delta0"],
        delta1=values["delta1"],
        delta2=values["delta2"],
        D2=values["D2"],
        safety=config.safety,
        origin=origin,
        events=_events(plant, reference, simulation, scenarios),
        estimated=estimated,
        worst={k: (best[k][1], best[k][2]) for k in ("delta0", "delta2", "D2")},
        reference_command_peak_V=best["u"][0],
        grid_step_s=phase_step(reference, simulation.duration),
        reference_bounds=reference.derivative_bounds(simulation.duration),
        n_scenarios=len(scenarios),
    )


def estimate_study_bounds(study: Study) -> PerturbationBounds:
    """:func:`estimate_bounds` for a study's plant, reference, grid, scenario set and config."""
    return estimate_bounds(
        study.plant, study.reference, study.simulation, study.scenario_set(), study.stability
    )
