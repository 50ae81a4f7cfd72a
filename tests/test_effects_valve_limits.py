"""Spool stops and the valve's slew-rate limit (SPEC §10, ``[plant] spool_limit`` and
``valve_rate_limit``) in the compiled loops, against the hybrid model of the SPEC."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import make_fixed_set
from pydantic import ValidationError
from spec_oracle import limited_valve_ivp

from ehstune.controllers import make_gains
from ehstune.sim import effects
from ehstune.sim.closedloop import record_closed_loop, record_columns, trace_metrics
from ehstune.sim.metrics import METRIC_NAMES
from ehstune.sim.plant import PlantParams
from ehstune.sim.reference import SineReference
from ehstune.sim.simulation import (
    Simulation,
    effect_array,
    run_batch,
    scenario_array,
    true_plant,
)

REF = SineReference()
#: STABC gains that chatter the command between the rails (the paper's η2 class)
CHATTER = {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e7, "eta3": 5e7, "lambda": 1.0475}
U_HOLD = np.array([10.0, 10.0, -10.0, -10.0, 4.0, -2.0, 10.0, 10.0])  # V, each held 5 ms


def _held(plant: PlantParams, f_v: float, zeta: float, h: float, limits: bool) -> np.ndarray:
    scen = make_fixed_set({"leakage_scale": 1.0, "valve_bandwidth": f_v, "valve_damping": zeta})
    tp, _ = true_plant(plant, scen)
    fx = effect_array(scen, plant if limits else None)[0]
    return effects.integrate_held(
        plant.to_array(), tp[0], scenario_array(scen)[0], fx, plant.valve_order, U_HOLD, h,
        round(0.005 / h),
    )  # fmt: skip


@pytest.mark.parametrize(
    ("order", "f_v", "zeta", "stop", "rate"),
    [(1, 150.0, 0.7, 10.0, 3000.0), (2, 150.0, 0.3, 10.0, 5000.0), (2, 250.0, 0.5, 10.5, 4000.0)],
)
def test_limited_valve_matches_the_hybrid_model(
    order: int, f_v: float, zeta: float, stop: float, rate: float
) -> None:
    """The kernel's RK4 with the valve's stage projection (10 µs steps) against the hybrid
    system (free / rate-limited / at a stop, switches as events) by DOP853 at rtol 1e-11,
    over 40 ms of full-stroke steps and reversals: θ within 2e-6 rad and 1e-3 of what the
    limits change, x_v within 2e-3 V. (At the kernel's 0.1 ms the errors are ~10x larger:
    the projection is first to second order at a switch, measured 1e-5-3e-5 rad on θ.)"""
    plant = PlantParams(valve_order=order, spool_limit=stop, valve_rate_limit=rate)
    got = _held(plant, f_v, zeta, 1e-5, True)
    want = limited_valve_ivp(order, f_v, zeta, stop, rate, U_HOLD, 0.005)
    free = _held(plant, f_v, zeta, 1e-5, False)
    effect = np.max(np.abs(free[:, 0] - want[:, 0]))
    err = np.max(np.abs(got[:, 0] - want[:, 0]))
    assert effect > 1e-3  # the limits change the motion by milliradians
    assert err <= 2e-6 and err <= 1e-3 * effect
    assert np.max(np.abs(got[:, 4] - want[:, 4])) <= 2e-3
    assert np.abs(got[:, 4]).max() <= stop


def test_limits_that_never_engage_are_bit_identical() -> None:
    """Limits far outside the motion compute the unlimited bits (the projection is a select
    that returns its input), in the held-input integrator and in a closed-loop batch."""
    plant = PlantParams(valve_order=2, spool_limit=1e6, valve_rate_limit=1e12)
    a = _held(plant, 150.0, 0.5, 1e-4, True)
    b = _held(plant, 150.0, 0.5, 1e-4, False)
    assert np.array_equal(a, b)
    scen = make_fixed_set({"valve_bandwidth": 200.0, "valve_damping": 0.6, "friction": 20.0})
    sim = Simulation(duration=0.2, t_skip=0.05)
    g = [make_gains("stabc", CHATTER)]
    on = run_batch(plant, g, scen, sim, REF, record=[(0, 0)], decimation=1)
    off = run_batch(PlantParams(valve_order=2), g, scen, sim, REF, record=[(0, 0)], decimation=1)
    assert np.array_equal(on.metrics, off.metrics) and np.array_equal(on.traces, off.traces)


def test_underdamped_spool_stays_inside_its_stops_and_rate() -> None:
    """ζ = 0.3 and a chattering law: without stops the spool overshoots ±10 V on many
    samples; with spool_limit 10 V and valve_rate_limit 5000 V/s it never leaves ±10 V and
    moves at most 5000 V/s·Ts per sample, and the recorder's metrics equal run_batch's."""
    scen = make_fixed_set({"valve_bandwidth": 150.0, "valve_damping": 0.3, "friction": 20.0})
    sim = Simulation(duration=0.3, t_skip=0.05)
    g = make_gains("stabc", CHATTER)
    col = record_columns("stabc").index("x_v")
    free, div0 = record_closed_loop(PlantParams(valve_order=2), g, scen, 0, sim, REF)
    plant = PlantParams(valve_order=2, spool_limit=10.0, valve_rate_limit=5000.0)
    tr, div = record_closed_loop(plant, g, scen, 0, sim, REF)
    assert not div0 and not div and tr.shape[0] == sim.n_steps
    over = np.mean(np.abs(free[:, col]) > 10.0)
    assert over > 0.05  # the unlimited spool overshoots the stroke
    xv = tr[:, col]
    assert np.abs(xv).max() <= 10.0
    assert np.mean(np.abs(xv) == 10.0) > 0.01  # and sits on the stops for a while
    assert np.abs(np.diff(xv)).max() <= 5000.0 * sim.sample_time * (1.0 + 1e-12)
    res = run_batch(plant, [g], scen, sim, REF)
    got = trace_metrics(tr, sim, plant.u_max)
    np.testing.assert_allclose([got[n] for n in METRIC_NAMES], res.metrics[0, 0], rtol=1e-9)


@pytest.mark.parametrize("order", [1, 2])
def test_rate_limit_holds_on_every_sample(order: int) -> None:
    """The rate limit alone (no stops): |x_v,k − x_v,k−1| ≤ R·Ts on every sample of a
    chattering closed loop, for both valve orders, where the free valve moves faster."""
    rate = 3000.0
    scen = make_fixed_set({"valve_bandwidth": 250.0, "valve_damping": 0.5})
    sim = Simulation(duration=0.15, t_skip=0.05)
    g = make_gains("stabc", CHATTER)
    col = record_columns("stabc").index("x_v")
    free, _ = record_closed_loop(PlantParams(valve_order=order), g, scen, 0, sim, REF)
    plant = PlantParams(valve_order=order, valve_rate_limit=rate)
    tr, div = record_closed_loop(plant, g, scen, 0, sim, REF)
    assert not div
    assert np.abs(np.diff(free[:, col])).max() > 1.5 * rate * sim.sample_time
    assert np.abs(np.diff(tr[:, col])).max() <= rate * sim.sample_time * (1.0 + 1e-12)


def test_plant_validation_of_the_limits() -> None:
    ok = PlantParams(valve_order=2, spool_limit=12.0, valve_rate_limit=5000.0)
    assert ok.valve_limits == (12.0, 5000.0)
    assert PlantParams(valve_order=1, valve_rate_limit=1e3).valve_limits == (math.inf, 1e3)
    assert PlantParams(valve_order=2).valve_limits is None
    assert "spool_limit" not in PlantParams(valve_order=2).model_dump()  # files keep bytes
    assert ok.model_dump()["spool_limit"] == 12.0
    for bad, msg in [
        ({"spool_limit": 10.0}, "needs a dynamic valve"),
        ({"valve_order": 2, "spool_limit": 9.0}, "at least u_max"),
        ({"valve_order": 1, "valve_rate_limit": 0.0}, "greater than 0"),
        ({"valve_order": 1, "valve_rate_limit": math.inf}, "finite"),
        ({"valve_order": 2, "spool_limit": math.nan}, "finite"),
    ]:
        with pytest.raises(ValidationError, match=msg):
            PlantParams(**bad)  # type: ignore[arg-type]
