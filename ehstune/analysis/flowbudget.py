"""Flow budget of the valve at peak speed: why a tracking limit is positive.

At the reference's peak speed ω_p (a·w for a sine; θ = 0, zero acceleration) the valve must pass the
displacement flow (1 + δ_f)·A·ω_p plus the leakage, at the load pressure that viscous and
Coulomb friction need. When that demand exceeds what u_max passes, no command tracks the peak
speed and the physical limit of :mod:`ehstune.analysis.limit` is above zero (SPEC §9).

Such a scenario is *untrackable* (:func:`flow_ratios` above 1). The decision leaves it out of
its validated numbers by default (``[requirements] untrackable``), and so does the tuning
objective with ``[objectives] untrackable = "exclude"`` (:func:`counted`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ..errors import EhstuneError
from ..sim.plant import PlantParams
from ..sim.reference import Reference
from ..sim.scenarios import ScenarioSet
from ..sim.simulation import true_plant

if TYPE_CHECKING:
    from ..study import Study


def flow_demand(
    plant: PlantParams, ref: Reference, scen: ScenarioSet, i: int, duration: float = 10.0
) -> dict[str, float]:
    """Peak-speed flow balance of scenario ``i`` at θ = 0 (zero acceleration) [m³/s].

    The peak speed is the reference's largest |θ̇d| over [0, ``duration``] (a·w for a sine).

    Demand (1 + max δ_f)·A·ω_p plus leakage; capacity kt·u_max·√(Ps − P_high) at the load
    pressure that viscous and Coulomb friction need. Ratio > 1: no command tracks the peak speed.
    """
    tp, _ = true_plant(plant, scen.subset([i]))
    w_p = ref.derivative_bounds(duration)["max_speed_rad_s"]
    pl = (tp[0, 1] * w_p + tp[0, 0] * float(scen.friction[i])) / plant.A
    pm = 0.5 * (plant.Ps + plant.Pr)
    df = max(float(scen.delta_f_before[i]), float(scen.delta_f_after[i]))
    q_li = [  # ω > 0: chamber 2 is the low one; ω < 0: chamber 2 is the high one
        sign * float(scen.leakage_scale[i]) * (plant.c1 * pl**2 + plant.c2 * p2 + plant.c3)
        for sign, p2 in ((1.0, pm - pl / 2), (-1.0, pm + pl / 2))
    ]
    demand = (1.0 + df) * plant.A * w_p + max(q_li)
    cap = tp[0, 4] * plant.u_max * math.sqrt(max(plant.Ps - pm - pl / 2, 0.0))
    return {
        "demand_m3_s": demand,
        "capacity_m3_s": cap,
        "ratio": demand / cap if cap > 0.0 else math.inf,
    }


def pick_scenario(
    plant: PlantParams, ref: Reference, scen: ScenarioSet, duration: float = 10.0
) -> int:
    """Index of the scenario with the largest peak-speed flow-demand ratio (the worst δ_f)."""
    return int(np.argmax(ratios(plant, ref, scen, duration)))


def ratios(plant: PlantParams, ref: Reference, scen: ScenarioSet, duration: float) -> np.ndarray:
    """Peak-speed flow-demand ratio of every scenario (S,) over [0, ``duration``] [s]."""
    return np.array([flow_demand(plant, ref, scen, i, duration)["ratio"] for i in range(len(scen))])


def flow_ratios(study: Study, scen: ScenarioSet) -> np.ndarray:
    """Peak-speed flow-demand ratio of every scenario (S,) of ``study``; above 1: untrackable."""
    return ratios(study.plant, study.reference, scen, study.simulation.duration)


def counted(study: Study, scen: ScenarioSet) -> np.ndarray | None:
    """The scenarios the tuning objective aggregates over (S,) bool, or None for all of them
    (``[objectives] untrackable = "include"``, the default: no flow ratio is computed).

    With ``"exclude"`` a scenario counts when its flow ratio is at most 1; EhstuneError when
    none of ``scen`` does (no scenario of the set is trackable).
    """
    if study.objectives.untrackable == "include":
        return None
    keep = flow_ratios(study, scen) <= 1.0
    if not keep.any():
        raise EhstuneError(
            f'[objectives] untrackable = "exclude" leaves no scenario: all {len(scen)} '
            "scenarios of the tuning set are untrackable (flow ratio above 1; see "
            '`ehstune limit`); widen the box\'s trackable part or set untrackable = "include"'
        )
    return keep


def objective_scenarios(study: Study, scen: ScenarioSet) -> dict[str, object]:
    """``study.json``'s ``objective_scenarios``: which scenarios of the results' set ``scen``
    the objectives aggregate over (flow ratio at most 1 with ``untrackable = "exclude"``,
    every one with ``"include"``), and every scenario's flow ratio."""
    ratio = flow_ratios(study, scen)
    keep = ratio <= 1.0 if study.objectives.untrackable == "exclude" else np.ones(len(scen), bool)
    return {
        "untrackable": study.objectives.untrackable,
        "counted": int(np.count_nonzero(keep)),
        "excluded": [int(i) for i in np.flatnonzero(~keep)],
        "flow_ratio": [round(float(r), 6) if math.isfinite(r) else None for r in ratio],
    }
