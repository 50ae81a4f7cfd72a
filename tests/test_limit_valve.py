"""The physical limit with the plant effects of SPEC §10: servo-valve states and a load step.

Short horizons (0.3 s, cost from 0.1 s) on the paper's +50 % Δf phase, which is flow-limited,
so the valve's lag shows in the bound (on a case with flow to spare the bound sits at the
transcription's ~1e-5° floor with or without a valve).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import make_fixed_set
from scipy.integrate import solve_ivp
from spec_oracle import nominal_true, spec_rhs
from test_limit import PAPER_PHASE, T_END

from ehstune.analysis.limit import LimitResult, compute_limit, valve_included, valve_text
from ehstune.cli import main
from ehstune.sim import effects, kernel
from ehstune.sim.plant import PlantParams
from ehstune.sim.reference import SineReference
from ehstune.sim.simulation import effect_array, scenario_array, true_plant
from ehstune.study import Study, parse_study

#: today's limit of PAPER_PHASE on [0, 0.3] s (commit 3b43b30, before the valve entered it)
IDEAL_GOLDEN_DEG = 0.07727523115193352


def valve_study(order: int, f_v: float = 150.0, zeta: float = 0.7, **entry: Any) -> Study:
    fixed = {**PAPER_PHASE, "valve_bandwidth": f_v, "valve_damping": zeta, **entry}
    return parse_study(
        {
            "study": {"name": "limit-valve"},
            "simulation": {"duration": T_END, "t_skip": 0.1},
            "plant": {"valve_order": order},
            "uncertainty": {"scenarios": 0, "fixed": [fixed]},
        }
    )


@pytest.fixture(scope="module")
def ideal() -> LimitResult:
    return compute_limit(valve_study(0), "0")


@pytest.fixture(scope="module")
def first_order() -> LimitResult:
    return compute_limit(valve_study(1, 150.0), "0")


@pytest.fixture(scope="module")
def second_order() -> LimitResult:
    return compute_limit(valve_study(2, 150.0, 0.7), "0")


def test_order_0_is_the_limit_without_valve_bit_for_bit(ideal: LimitResult) -> None:
    # the valve factors are ignored with the ideal valve: the same problem, the same bits
    other = compute_limit(valve_study(0, 1234.0, 0.3), "0")
    assert other.rms_error_deg == ideal.rms_error_deg
    assert np.array_equal(other.u, ideal.u) and other.spool is None
    assert ideal.rms_error_deg == pytest.approx(IDEAL_GOLDEN_DEG, rel=1e-9)
    assert ideal.plant_model == {"valve_order": 0, "valve_included": False, "load_included": False}
    assert ideal.grid.substeps == 4


@pytest.mark.parametrize("which", ["first_order", "second_order"])
def test_a_dynamic_valve_does_not_lower_the_limit(
    which: str, ideal: LimitResult, request: pytest.FixtureRequest
) -> None:
    res: LimitResult = request.getfixturevalue(which)
    assert res.success, res.status
    # a 150 Hz valve lags the command by ~1 ms: clearly above the ideal valve's bound (measured
    # +17 % for order 1, +27 % for order 2 with ζ = 0.7)
    assert res.rms_error_deg > 1.1 * ideal.rms_error_deg
    assert res.plant_model["valve_included"] and res.plant_model["valve_bandwidth_hz"] == 150.0


@pytest.mark.parametrize("which", ["first_order", "second_order"])
def test_replaying_the_command_through_the_kernel_valve_reproduces_the_bound(
    which: str, request: pytest.FixtureRequest
) -> None:
    res: LimitResult = request.getfixturevalue(which)
    assert res.extra["replay_rms_error_deg"] == pytest.approx(res.rms_error_deg, rel=0.02)


def test_a_first_order_spool_is_an_average_of_past_commands(first_order: LimitResult) -> None:
    # x_v = ∫ ω_v·e^(−ω_v·s)·u(t − s) ds from rest: never beyond ±u_max, and saturated here
    assert first_order.spool is not None and first_order.spool[0] == 0.0
    peak = float(np.max(np.abs(first_order.spool)))
    assert 9.9 < peak <= 10.0 * (1 + 1e-6)


def test_the_valve_state_order_and_damping_are_the_scenarios() -> None:
    res = compute_limit(valve_study(2, 150.0, 0.5), "0")
    assert res.plant_model == {
        "valve_order": 2, "valve_included": True, "valve_bandwidth_hz": 150.0,
        "valve_damping": 0.5, "load_included": False,
    }  # fmt: skip
    # ζ = 0.5 overshoots (16 % on a step): the spool passes u_max, unlike order 1
    assert res.spool is not None and float(np.max(np.abs(res.spool))) > 10.5
    assert res.extra["replay_rms_error_deg"] == pytest.approx(res.rms_error_deg, rel=0.02)


@pytest.mark.slow
def test_a_fast_first_order_valve_approaches_the_ideal_limit(
    ideal: LimitResult, first_order: LimitResult
) -> None:
    fast = compute_limit(valve_study(1, 1000.0), "0")
    # ω_v·h ≤ 0.5: 2π·1000 Hz · 1 ms / 0.5 → 13 RK4 substeps per interval
    assert fast.grid.substeps == 13
    excess = fast.rms_error_deg / ideal.rms_error_deg - 1.0
    assert 0.0 < excess < 0.03  # measured 2.2 %
    # a lag τ = 1/ω_v costs in proportion to τ: 150 Hz costs ~1000/150 times as much
    slow = first_order.rms_error_deg / ideal.rms_error_deg - 1.0
    assert slow / excess == pytest.approx(1000.0 / 150.0, rel=0.25)  # measured 7.5
    assert fast.extra["replay_rms_error_deg"] == pytest.approx(fast.rms_error_deg, rel=0.02)


@pytest.mark.parametrize(("torque", "worse"), [(-200.0, True), (200.0, False)])
def test_a_load_step_enters_the_plant_of_the_limit(
    torque: float, worse: bool, ideal: LimitResult
) -> None:
    # ω̇ gets −T_L/I from 0.15 s, while the reference moves backwards (ω_d < 0 from 0.157 s):
    # −200 N·m opposes that motion (17 bar of the load pressure go to the load), +200 N·m
    # helps it; the flow-limited phase gets worse or better, and the replay (the kernel's load
    # step) agrees with the bound either way
    res = compute_limit(valve_study(0, load_torque=torque, load_time=0.15), "0")
    assert res.plant_model == {
        "valve_order": 0, "valve_included": False, "load_included": True,
        "load_torque_Nm": torque, "load_time_s": 0.15,
    }  # fmt: skip
    ratio = res.rms_error_deg / ideal.rms_error_deg
    assert ratio > 1.2 if worse else ratio < 0.8  # measured (+200 N·m) 0.50
    assert res.extra["replay_rms_error_deg"] == pytest.approx(res.rms_error_deg, rel=0.02)


def test_the_effects_replay_is_the_kernel_replay_without_effects() -> None:
    scen = make_fixed_set({**PAPER_PHASE, "switch_time": 0.05})
    plant, ref = PlantParams(), SineReference()
    tp, _ = true_plant(plant, scen)
    u = 8.0 * np.sin(np.linspace(0.0, 3.0, 200)) + 1.0
    args = (u, 1e-3, ref.params(), 1e-4)
    a = kernel.replay_command(plant.to_array(), tp[0], scenario_array(scen)[0], *args, 2000, 100)
    b = effects.replay_command_fx(
        plant.to_array(), tp[0], scenario_array(scen)[0], effect_array(scen)[0], 0, *args, 1,
        2000, 100,
    )  # fmt: skip
    assert b == a


def test_the_effects_replay_against_solve_ivp() -> None:
    """Order-2 valve and a load step by DOP853 from the SPEC formulas, command held 1 ms, the
    error sampled at 0.1 ms: the replay's mean squared error agrees to 1e-6 relative."""
    f_v, zeta, t_l, load = 200.0, 0.6, 0.1, 150.0
    scen = make_fixed_set(
        {"valve_bandwidth": f_v, "valve_damping": zeta, "load_torque": load, "load_time": t_l}
    )
    plant, ref = PlantParams(), SineReference()
    tp, _ = true_plant(plant, scen)
    u = 6.0 * np.sin(np.linspace(0.0, 4.0, 200))  # V, one per ms over 0.2 s
    got = effects.replay_command_fx(
        plant.to_array(), tp[0], scenario_array(scen)[0], effect_array(scen)[0], 2, u, 1e-3,
        ref.params(), 1e-4, 1, 2000, 500,
    )  # fmt: skip
    true, wv = nominal_true(), 2.0 * math.pi * f_v

    def f(t: float, y: np.ndarray, uk: float, on: float) -> list[float]:
        d = spec_rhs(y[:4], y[4], true, 1.0, 0.0, 0.0)
        d[1] -= on * load / true["I"]
        return [*d, y[5], wv**2 * (uk - y[4]) - 2 * zeta * wv * y[5]]

    pm = 0.5 * (plant.Ps + plant.Pr)
    y, th = np.array([0.0, 0.0, pm, pm, 0.0, 0.0]), []
    for i, uk in enumerate(u):
        t0 = i * 1e-3
        ts = t0 + 1e-4 * np.arange(10)
        sol = solve_ivp(f, (t0, t0 + 1e-3), y, args=(uk, float(t0 >= t_l - 1e-12)),
                        method="DOP853", rtol=1e-11, atol=1e-12, dense_output=True)  # fmt: skip
        th += list(sol.sol(ts)[0])
        y = sol.y[:, -1]
    e = np.array(th) - ref.amplitude * np.sin(ref.frequency * 1e-4 * np.arange(2000))
    assert got == pytest.approx(float(np.mean(e[500:] ** 2)), rel=1e-6)


def test_cli_says_whether_the_valve_is_in_the_limit(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    study_file = tmp_path / "s.toml"
    study_file.write_text(
        '[study]\nname = "limv"\n[simulation]\nduration = 0.2\n[plant]\nvalve_order = 2\n'
        "[sensors]\nencoder_resolution = 4.848e-5\ndelay_samples = 1\n"
        "[uncertainty]\nscenarios = 0\npaper_case = true\nvalve_bandwidth = [200.0, 300.0]\n",
        encoding="utf-8",
    )
    out = tmp_path / "limit.json"
    assert main(["limit", str(study_file), "--scenario", "paper", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "plant model     servo valve included: order 2, 200 Hz, ζ 0.7; not in" in text
    assert "not in the limit (it bounds every command sequence): encoder_resolution" in text
    d = json.loads(out.read_text(encoding="utf-8"))
    # the paper's case gets the study's valve (the low end, like a fixed entry) and is found
    assert d["scenario_index"] == 0 and d["scenario"]["valve_bandwidth"] == 200.0
    assert d["plant_model"]["valve_included"] and d["plant_model"]["valve_bandwidth_hz"] == 200.0
    assert d["measurement_effects_excluded"] == ["encoder_resolution", "delay_samples"]
    assert d["replay_rms_error_deg"] == pytest.approx(d["rms_error_deg"], rel=0.02)
    assert valve_text(d, 2) == "servo valve included: order 2, 200 Hz, ζ 0.7"
    args = ["limit", str(study_file), "--scenario", "paper", "--ideal-valve", "--json"]
    assert main(args) == 0
    ideal = json.loads(capsys.readouterr().out)
    assert not valve_included(ideal) and ideal["plant_model"]["valve_order"] == 0
    assert ideal["rms_error_deg"] < d["rms_error_deg"]
    assert valve_text(ideal, 2) == "ideal valve; the study's order-2 valve is not in it"


def test_report_text_of_older_and_ideal_limits() -> None:
    assert valve_text({"rms_error_deg": 0.1}) == "ideal valve"
    assert valve_text({"rms_error_deg": 0.1}, 1) == (
        "ideal valve; the study's order-1 valve is not in it "
        "(limit.json predates the valve in the limit)"
    )
    pm = {"valve_order": 1, "valve_included": True, "valve_bandwidth_hz": 150.0}
    pm |= {"load_included": True, "load_torque_Nm": 20.0, "load_time_s": 1.0}
    assert valve_text({"plant_model": pm}) == (
        "servo valve included: order 1, 150 Hz; load step 20 N·m included"
    )


def _limited(order: int, **plant: float) -> Study:
    d = valve_study(order, 150.0, 0.3).model_dump(mode="json", by_alias=True)
    d["plant"].update(plant)
    return parse_study(d)


@pytest.mark.parametrize("order", [1, 2])
def test_the_limit_honours_spool_stops_and_rate_limit(order: int, first_order: LimitResult) -> None:
    """[plant] spool_limit and valve_rate_limit (SPEC §10) bound x_v and ẋ_v in the OCP: the
    optimal spool stays within ±10 V at every node, its rate within 2000 V/s (order 1:
    ω_v(u − x_v) at each interval's start, its largest on the interval; order 2: the rate
    state), where the unbounded optimum moves several times faster; the bound is not lower."""
    rate = 2000.0
    free = compute_limit(valve_study(order, 150.0, 0.3), "0") if order == 2 else first_order
    res = compute_limit(_limited(order, spool_limit=10.0, valve_rate_limit=rate), "0")
    assert res.success and free.success, res.status
    assert res.spool is not None and free.spool is not None
    wv = 2.0 * math.pi * 150.0
    if order == 1:
        got, was = wv * (res.u - res.spool[:-1]), wv * (free.u - free.spool[:-1])
    else:
        assert res.spool_rate is not None and free.spool_rate is not None
        got, was = res.spool_rate, free.spool_rate
    assert np.abs(was).max() > 2.0 * rate  # the bound is active
    assert np.abs(got).max() <= rate * (1.0 + 1e-6)
    assert np.abs(res.spool).max() <= 10.0 + 1e-6
    assert res.rms_error_deg >= free.rms_error_deg * (1.0 - 1e-6)
    assert res.plant_model["spool_limit_V"] == 10.0
    assert res.plant_model["valve_rate_limit_V_s"] == rate
