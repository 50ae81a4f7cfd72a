"""Deployment effects (SPEC §10) and the deployment metrics (SPEC §11) in the compiled loops."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numba as nb
import numpy as np
import pytest
from conftest import make_fixed_set
from scipy.integrate import solve_ivp
from spec_oracle import nominal_true, spec_rhs

from ehstune.controllers import get, make_gains, names
from ehstune.sim import effects, kernel
from ehstune.sim.closedloop import record_closed_loop, record_columns, trace_metrics
from ehstune.sim.metrics import METRIC_NAMES
from ehstune.sim.plant import PlantParams
from ehstune.sim.reference import SineReference
from ehstune.sim.scenarios import Uncertainty, sample_scenarios
from ehstune.sim.sensors import Sensors
from ehstune.sim.simulation import (
    Simulation,
    effect_array,
    run_batch,
    scenario_array,
    true_plant,
)

REF = SineReference()
PLANT = PlantParams()
STABC = {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e5, "eta3": 1e7, "lambda": 1.0475}
GOLDEN_OFF = json.loads((Path(__file__).parent / "data" / "golden_effects_off.json").read_text())
ALL_ON = Sensors(
    encoder_resolution=4.848e-5, speed="difference", speed_filter_hz=800.0,
    theta_noise=1e-5, pressure_noise=1e5,
)  # fmt: skip


@pytest.mark.parametrize("case", sorted(GOLDEN_OFF["cases"]))
def test_effects_off_is_bit_identical_to_the_ideal_kernel(case: str) -> None:
    """A sweep of random gains of every controller, relative errors, the paper's switch and
    two substep counts: with every effect off, the SPEC §4 metrics are the bits that the
    kernel before the effects computed (tests/data/golden_effects_off.json, generated on
    commit 3da4251 by the same sweep)."""
    name, sub = case.split("/")
    want = GOLDEN_OFF["cases"][case]
    scen = sample_scenarios(
        Uncertainty(scenarios=6, paper_case=True, relative={"beta": 0.2, "I": 0.1}), 11
    )
    assert scen.digest() == GOLDEN_OFF["scenario_digest"]
    gains = [get(name).make_gains(v) for v in want["gains"]]
    sim = Simulation(duration=0.6, t_skip=0.05, substeps=int(sub))
    res = run_batch(PLANT, gains, scen, sim, REF)
    got = [[[float(v).hex() for v in row[:5]] for row in m] for m in res.metrics]
    assert got == want["metrics_hex"]
    assert res.diverged.tolist() == want["diverged"]


def test_inactive_effect_paths_are_exact() -> None:
    """A delay buffer with d = 0 and the effects RK4 with T_L = 0 compute the ideal bits: in
    a batch where one scenario has a delay and a load step (so both are compiled in), the
    scenarios without them equal the ideal run."""
    base = [{"friction": 20.0, "leakage_scale": 1.0}, {"delta_f_before": 0.3}]
    ideal = make_fixed_set(*base)
    mixed = make_fixed_set(*base, {"delay_samples": 2, "load_torque": 30.0, "load_time": 0.2})
    sim = Simulation(duration=0.5, t_skip=0.05)
    g = [make_gains("stabc", STABC)]
    a = run_batch(PLANT, g, ideal, sim, REF, record=[(0, 1)], decimation=3)
    b = run_batch(PLANT, g, mixed, sim, REF, record=[(0, 1)], decimation=3)
    assert np.array_equal(a.metrics[0], b.metrics[0, :2])
    assert np.array_equal(a.traces, b.traces)
    assert not np.array_equal(b.metrics[0, 2], b.metrics[0, 0])


def _ivp_valve(
    order: int, f_v: float, zeta: float, u_hold: np.ndarray, t_hold: float
) -> np.ndarray:
    """The same plant and valve by scipy's adaptive integrator, the input held per interval."""
    true = nominal_true()
    wv = 2.0 * math.pi * f_v

    def f(_t: float, y: np.ndarray, u: float) -> list[float]:
        d = spec_rhs(y[:4], y[4], true, 1.0, 0.0, 0.0)
        dv = (
            [wv * (u - y[4]), 0.0]
            if order == 1
            else [y[5], wv**2 * (u - y[4]) - 2 * zeta * wv * y[5]]
        )
        return [*d, *dv]

    pm = 0.5 * (PLANT.Ps + PLANT.Pr)
    y = np.array([0.0, 0.0, pm, pm, 0.0, 0.0])
    out = []
    for u in u_hold:
        sol = solve_ivp(f, (0.0, t_hold), y, args=(u,), method="DOP853", rtol=1e-11, atol=1e-12)
        y = sol.y[:, -1]
        out.append(y.copy())
    return np.array(out)


@pytest.mark.parametrize(
    ("order", "f_v", "zeta"), [(1, 150.0, 0.7), (2, 150.0, 0.5), (2, 250.0, 1.2)]
)
def test_valve_dynamics_match_solve_ivp(order: int, f_v: float, zeta: float) -> None:
    """Valve order 1 and 2 (SPEC §10) integrated by the kernel's RK4 at 0.1 ms under a held
    input agree with DOP853 at rtol 1e-11 to 1e-6 rad over 60 ms of steps and reversals."""
    scen = make_fixed_set({"leakage_scale": 1.0, "valve_bandwidth": f_v, "valve_damping": zeta})
    tp, _ = true_plant(PLANT, scen)
    u_hold = np.array([2.0, 2.0, -1.5, -1.5, 0.5, 3.0])  # V, each held 10 ms
    got = effects.integrate_held(
        PLANT.to_array(), tp[0], scenario_array(scen)[0], effect_array(scen)[0], order,
        u_hold, 1e-4, 100,
    )  # fmt: skip
    want = _ivp_valve(order, f_v, zeta, u_hold, 0.01)
    assert np.max(np.abs(got[:, 0] - want[:, 0])) <= 1e-6
    assert np.max(np.abs(got[:, 4] - want[:, 4])) <= 1e-6  # spool [V]
    assert np.abs(want[:, 0]).max() > 1e-3  # the actuator really moved


def _record(
    scen_entry: dict[str, float], sensors: Sensors, order: int = 0, n: int = 400
) -> tuple[np.ndarray, dict[str, int]]:
    plant = PlantParams(valve_order=order)
    scen = make_fixed_set(scen_entry)
    tr, div = record_closed_loop(
        plant, make_gains("stabc", STABC), scen, 0, Simulation(duration=1.0), REF, n, sensors
    )
    assert not div
    return tr, {c: j for j, c in enumerate(record_columns("stabc"))}


def test_quantisation_speed_difference_and_delay_by_hand() -> None:
    """On a real closed-loop run: θm = q·round(θ/q), ωm the low-pass of the differences of θm
    (ωm_0 = 0, θm_{-1} = θm_0), and the acting command is the one computed d samples before
    (0 before t_d); recomputed by hand on the recorded samples."""
    q, f_w, d, ts = 1e-4, 500.0, 3, 1e-4
    sensors = Sensors(encoder_resolution=q, speed="difference", speed_filter_hz=f_w)
    tr, c = _record({"delay_samples": d, "friction": 10.0}, sensors)
    th, thm, omm = tr[:, c["theta_true"]], tr[:, c["theta"]], tr[:, c["omega"]]
    for k in (0, 1, 5, 50, 399):
        assert thm[k] == q * math.copysign(math.floor(abs(th[k]) / q + 0.5), th[k])
    assert np.unique(np.round(thm / q, 9) % 1.0).tolist() == [0.0]  # on the grid
    alpha = 1.0 - math.exp(-2.0 * math.pi * f_w * ts)
    om = 0.0
    for k in range(60):
        raw = (thm[k] - thm[max(k - 1, 0)]) / ts
        om = om + alpha * (raw - om)
        assert omm[k] == pytest.approx(om, rel=1e-12, abs=1e-12)
    u, ua = tr[:, c["u"]], tr[:, c["u_act"]]
    assert ua[:d].tolist() == [0.0] * d
    assert np.array_equal(ua[d:], u[:-d])
    assert np.abs(u).max() > 0.1


def test_pressure_noise_and_streams() -> None:
    """P_m − P is σ_P·n with n from the scenario's stream: mean and σ within 3 standard
    errors; the ω read is exact without ω noise; other scenarios get other streams."""
    sig = 1e5
    sensors = Sensors(pressure_noise=sig)
    tr, c = _record({}, sensors, n=4000)
    ideal, _ = _record({}, Sensors(), n=1)
    assert tr[0, c["p1"]] != ideal[0, c["p1"]]
    # the true pressures at t_0 are (Ps + Pr)/2: the first sample's noise is exactly visible
    scen = make_fixed_set({}, {})
    keys = scen.keys
    assert keys[0] != keys[1]
    from ehstune.sim.noise import normal_block

    n = normal_block(keys[0], 0, 4)
    pm = 0.5 * (PLANT.Ps + PLANT.Pr)
    assert tr[0, c["p1"]] == pm + sig * n[2] and tr[0, c["p2"]] == pm + sig * n[3]
    draws = normal_block(keys[1], 0, 100_000)
    assert abs(draws.mean()) < 3.0 / math.sqrt(draws.size)
    assert abs(draws.std() - 1.0) < 3.0 * math.sqrt(0.5 / draws.size)
    assert abs(np.corrcoef(normal_block(keys[0], 0, 10_000), draws[:10_000])[0, 1]) < 0.05


def test_noise_does_not_depend_on_the_batch() -> None:
    """Same scenario, two batch compositions (other scenarios, other gain sets, another lane
    position): bit-identical metrics and traces with every effect on."""
    plant = PlantParams(valve_order=2)
    u = Uncertainty(
        scenarios=6, valve_bandwidth=[150.0, 250.0], delay_samples=[0, 1], load_torque=[0.0, 20.0],
        load_time=[0.1, 0.3],
    )  # fmt: skip
    scen = sample_scenarios(u, 4)
    sim = Simulation(duration=0.4, t_skip=0.05)
    g1 = make_gains("stabc", STABC)
    g2 = make_gains("stabc", {**STABC, "eta2": 3e5})
    a = run_batch(plant, [g1], scen, sim, REF, record=[(0, 4)], decimation=5, sensors=ALL_ON)
    sub = scen.subset([5, 2, 4])
    b = run_batch(plant, [g2, g1], sub, sim, REF, record=[(1, 2)], decimation=5, sensors=ALL_ON)
    assert np.array_equal(a.metrics[0, 4], b.metrics[1, 2])
    assert np.array_equal(a.traces[0], b.traces[0])
    assert len(set(scen.keys.tolist())) == len(scen)
    assert not np.array_equal(a.metrics[0, 4], a.metrics[0, 3])


def test_recorder_metrics_equal_run_batch_with_effects_on() -> None:
    """The recorder replays the batch loop with every effect on: its metrics (SPEC §4, §11)
    from the recorded true θ, acting command and spool position equal run_batch's."""
    plant = PlantParams(valve_order=2)
    entry = {"valve_bandwidth": 180.0, "valve_damping": 0.6, "delay_samples": 1,
             "load_torque": 15.0, "load_time": 0.15, "friction": 20.0}  # fmt: skip
    scen = make_fixed_set(entry)
    sim = Simulation(duration=0.4, t_skip=0.05)
    g = make_gains("stabc", STABC)
    res = run_batch(plant, [g], scen, sim, REF, sensors=ALL_ON, hf_cutoff_hz=80.0)
    tr, div = record_closed_loop(plant, g, scen, 0, sim, REF, sensors=ALL_ON, hf_cutoff_hz=80.0)
    assert not div and not res.diverged[0, 0]
    got = trace_metrics(tr, sim, plant.u_max, hf_cutoff_hz=80.0)
    np.testing.assert_allclose([got[n] for n in METRIC_NAMES], res.metrics[0, 0], rtol=1e-9)


@nb.njit(cache=False)
def _drive(u: np.ndarray, xv: np.ndarray, k_skip: int, hf_a: float, ts: float) -> np.ndarray:
    w = np.zeros(kernel.CTRL_ROW)
    for k in range(u.size):
        kernel.accumulate(w, 0, 1, 0.0, u[k], u[k], xv[k], 1.0 if k >= k_skip else 0.0, 10.0,
                          hf_a if k > 0 else 0.0)  # fmt: skip
        w[kernel._U] = u[k]
    out = np.empty(len(kernel.METRIC_COLUMNS))
    kernel.finish_lane(w, 0, 1, u.size - k_skip, ts, out)
    return out


@pytest.mark.parametrize("f_hz", [20.0, 50.0, 400.0, 2000.0])
def test_hf_power_of_a_sine_matches_the_filter_gain(f_hz: float) -> None:
    """The kernel's hf_power of u = A·sin(2πft) is A²/2·|H(e^{jωTs})|², H(z) = a(1 − z⁻¹)/
    (1 − a·z⁻¹), within 1 % (the window starts after the filter's transient)."""
    ts, fc, amp = 1e-4, 50.0, 2.0
    a = 1.0 / (1.0 + 2.0 * math.pi * fc * ts)
    n, k0 = 40_000, 4_000
    t = np.arange(n) * ts
    u = amp * np.sin(2.0 * math.pi * f_hz * t)
    m = dict(zip(kernel.METRIC_COLUMNS, _drive(u, u, k0, a, ts), strict=True))
    z = np.exp(1j * 2.0 * math.pi * f_hz * ts)
    gain2 = abs(a * (1.0 - 1.0 / z) / (1.0 - a / z)) ** 2
    assert m["hf_power"] == pytest.approx(amp**2 / 2.0 * gain2, rel=0.01)


def test_travel_of_a_square_wave() -> None:
    """travel = Σ|x_v,k − x_v,k−1| over the window / its length: a ±1.5 V square wave of
    period 20 samples changes by 3 V ten times per 100 samples, i.e. 3000 V/s at 0.1 ms."""
    ts, n, k0 = 1e-4, 10_000, 1_000
    xv = np.where((np.arange(n) // 10) % 2 == 0, 1.5, -1.5)
    m = dict(zip(kernel.METRIC_COLUMNS, _drive(xv, xv, k0, 0.5, ts), strict=True))
    assert m["travel"] == pytest.approx(3.0 * (n - k0) / 10 / ((n - k0) * ts), rel=1e-12)
    slow = np.zeros(n)  # x_v at rest while the command chatters: no travel
    assert _drive(xv, slow, k0, 0.5, ts)[METRIC_NAMES.index("travel")] == 0.0


@pytest.mark.parametrize("controller", list(names()))
def test_every_controller_runs_with_all_effects(controller: str) -> None:
    spec = get(controller)
    assert spec.example is not None
    plant = PlantParams(valve_order=2)
    scen = make_fixed_set({"delay_samples": 1, "load_torque": 10.0, "valve_bandwidth": 200.0})
    res = run_batch(plant, [spec.make_gains(spec.example)], scen, Simulation(duration=0.2),
                    REF, sensors=ALL_ON)  # fmt: skip
    assert res.metrics.shape == (1, 1, len(METRIC_NAMES))


def test_load_torque_enters_delta0() -> None:
    """SPEC §10: a load step adds |T_L|/I (true inertia) to δ0 = safety·sup|d1|."""
    from ehstune.analysis.bounds import estimate_bounds
    from ehstune.study import StabilityConfig

    grid, cfg = Simulation(duration=1.0), StabilityConfig(safety=1.5)
    base = make_fixed_set({"friction": 30.0}, {"friction": 10.0, "relative": {"I": 0.5}})
    loaded = make_fixed_set(
        {"friction": 30.0}, {"friction": 10.0, "relative": {"I": 0.5}, "load_torque": -40.0}
    )
    b0 = estimate_bounds(PLANT, REF, grid, base, cfg)
    b1 = estimate_bounds(PLANT, REF, grid, loaded, cfg)
    assert b0.delta0 == pytest.approx(1.5 * 30.0)
    assert b1.delta0 == pytest.approx(1.5 * (30.0 + 40.0 / (PLANT.I * 1.5)))


def test_randomised_effects_are_factors_of_the_box() -> None:
    """Ranged deployment factors are free factors of the sensitivity/worst-case box; the delay
    comes out as an integer, and a box point's scenario carries the factors to the kernel."""
    from ehstune.sim.factors import factor_box

    u = Uncertainty(valve_bandwidth=[150.0, 250.0], delay_samples=[0, 2], load_torque=5.0)
    box = factor_box(u)
    assert {"valve_bandwidth", "delay_samples"} <= set(box.names)
    assert "load_torque" not in box.names and ("load_torque", 5.0) in box.held
    x = np.array([[0.5 * (lo + hi) for lo, hi in box.bounds], [lo for lo, _ in box.bounds]])
    x[0, box.names.index("delay_samples")] = 1.4
    scen = box.scenarios(x)
    assert scen.effect("delay_samples").tolist() == [1.0, 0.0]
    assert scen.effect("valve_bandwidth").tolist() == [200.0, 150.0]
    pts, ok = box.points(scen)
    assert pts.shape == (2, len(box))
    assert ok.all()
    sampled = sample_scenarios(Uncertainty(scenarios=32, delay_samples=[0, 2]), 1)
    d = sampled.effect("delay_samples")
    assert set(d.tolist()) == {0.0, 1.0, 2.0} and np.all(d == np.round(d))
