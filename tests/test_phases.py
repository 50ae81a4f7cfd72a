"""Metrics by phase (δ_f switch, load step): hand-computed values, the numpy reference on
full-rate recorded traces, the partition of the window, and the ``simulate`` outputs."""

from __future__ import annotations

import json
import math

import numba as nb
import numpy as np
import pytest
from conftest import make_fixed_set

from ehstune.controllers import make_gains
from ehstune.sim import kernel, phases
from ehstune.sim.closedloop import record_closed_loop, trace_metrics
from ehstune.sim.metrics import METRIC_NAMES
from ehstune.sim.plant import PlantParams
from ehstune.sim.reference import SineReference
from ehstune.sim.simulation import Simulation, run_batch, simulate_study
from ehstune.study import parse_study

REF = SineReference()
PLANT = PlantParams()
STABC = {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e5, "eta3": 1e7, "lambda": 1.0475}
SIM = Simulation(duration=0.4, t_skip=0.05)
#: Switches inside the window, before t_skip, at T and never; the paper's case is ±50 %.
SWITCHES = [
    {"friction": 50.0, "delta_f_before": 0.5, "delta_f_after": -0.5, "switch_time": 0.2},
    {"friction": 20.0, "delta_f_before": -0.3, "delta_f_after": 0.3, "switch_time": 0.02},
    {"friction": 50.0, "delta_f_before": 0.4, "delta_f_after": -0.4, "switch_time": 0.4},
    {"leakage_scale": 2.0, "friction": 10.0, "delta_f_before": 0.2, "delta_f_after": 0.2},
]


@nb.njit(cache=False)
def _drive(t: np.ndarray, e: np.ndarray, u: np.ndarray, t_sw: float, k_skip: int) -> np.ndarray:
    """The kernel's and the phase accumulators of a given sequence (one lane, ideal valve,
    u_max 10 V, no high-pass), finished: (whole-window metrics, phase columns)."""
    w = np.zeros(kernel.CTRL_ROW + phases.ROWS)
    w[(kernel._SC + kernel._SSW)] = t_sw
    p0 = kernel.CTRL_ROW
    for k in range(t.size):
        wk = 1.0 if k >= k_skip else 0.0
        phases.accumulate(w, 0, 1, p0, t[k], e[k], u[k], min(max(u[k], -10.0), 10.0),
                          min(max(u[k], -10.0), 10.0), wk, 10.0, 0.0)  # fmt: skip
        kernel.accumulate(w, 0, 1, e[k], u[k], min(max(u[k], -10.0), 10.0),
                          min(max(u[k], -10.0), 10.0), wk, 10.0, 0.0)  # fmt: skip
        w[kernel._U] = min(max(u[k], -10.0), 10.0)
    whole = np.empty(kernel.N_METRIC_COLUMNS)
    kernel.finish_lane(w, 0, 1, t.size - k_skip, 1.0, whole)
    ph = np.empty(phases.N_OUT)
    phases.finish(w, 0, 1, p0, 1.0, ph)
    return np.concatenate((whole, ph))


def test_phase_accumulators_of_a_hand_computed_sequence() -> None:
    """Six samples (Ts = 1 s), window from k = 1, switch at t = 3: before = samples 1, 2,
    after = 3, 4, 5. Every metric by hand; the load slots (no load) hold the whole window."""
    t = np.arange(6.0)
    e = np.radians([9.0, 1.0, -2.0, 3.0, -4.0, 0.5])  # degrees, so the rms is readable
    u = np.array([0.0, 2.0, 12.0, -11.0, 1.0, 1.0])  # applied: 0, 2, 10, -10, 1, 1
    out = _drive(t, e, u, 3.0, 1)
    whole = dict(zip(kernel.METRIC_COLUMNS, out[: kernel.N_METRIC_COLUMNS], strict=True))
    slot = out[kernel.N_METRIC_COLUMNS :].reshape(4, len(phases.SLOT_COLUMNS))
    before, after, off, on = (dict(zip(phases.SLOT_COLUMNS, s, strict=True)) for s in slot)
    # before: e = 1, -2; Δu = 2, 8; |u_cmd| = 2, 12 (one saturated); Δx_v = Δu
    assert before["samples"] == 2
    assert before["rms_error_deg"] == pytest.approx(math.sqrt((1 + 4) / 2), rel=1e-14)
    assert before["max_error_deg"] == pytest.approx(2.0, rel=1e-14)
    assert before["chattering"] == pytest.approx((4 + 64) / 2, rel=1e-14)
    assert before["saturation"] == 0.5 and before["peak_command_V"] == 12.0
    assert before["travel"] == pytest.approx((2 + 8) / 2, rel=1e-14)
    # after: e = 3, -4, 0.5; Δu = -20, 11, 0; |u_cmd| = 11, 1, 1
    assert after["samples"] == 3
    assert after["rms_error_deg"] == pytest.approx(math.sqrt((9 + 16 + 0.25) / 3), rel=1e-14)
    assert after["max_error_deg"] == pytest.approx(4.0, rel=1e-14)
    assert after["chattering"] == pytest.approx((400 + 121) / 3, rel=1e-14)
    assert after["saturation"] == pytest.approx(1 / 3) and after["peak_command_V"] == 11.0
    assert after["travel"] == pytest.approx(31 / 3, rel=1e-14)
    assert before["hf_power"] == after["hf_power"] == 0.0  # a = 0: no high-pass output
    # the whole window (sample 0, e = 9°, is outside it) and the load slots without a load
    assert whole["max_error_deg"] == pytest.approx(4.0) and whole["peak_command_V"] == 12.0
    assert on["samples"] == 0 and all(math.isnan(on[m]) for m in METRIC_NAMES)
    for m in METRIC_NAMES:
        assert off[m] == pytest.approx(whole[m], rel=1e-14), m


def _masks(tr: np.ndarray, t_sw: float, t_l: float, load: bool) -> dict[str, np.ndarray]:
    t = tr[:, kernel.R_T]
    on = (t >= t_l) if load else np.zeros(t.size, bool)
    return {"df_before": t < t_sw, "df_after": t >= t_sw, "load_off": ~on, "load_on": on}


@pytest.mark.parametrize("effects", [False, True], ids=["ideal", "valve+load"])
def test_phases_equal_numpy_on_full_rate_traces(effects: bool) -> None:
    """Per-phase metrics of run_batch(phases=True) equal the numpy metrics of the recorder's
    full-rate trace over the phase's samples (trace_metrics with a mask), to 1e-12; the
    whole-window metrics are the same bits as without the phase accumulators."""
    plant = PlantParams(valve_order=1) if effects else PLANT
    load = {"load_torque": 15.0, "load_time": 0.3} if effects else {}
    scen = make_fixed_set(*({**s, **load} for s in SWITCHES))
    g = make_gains("stabc", STABC)
    plain = run_batch(plant, [g], scen, SIM, REF)
    res = run_batch(plant, [g], scen, SIM, REF, phases=True)
    assert np.array_equal(plain.metrics, res.metrics)  # whole window unchanged, bit for bit
    assert res.phases is not None and plain.phases is None
    pm = res.phases[0]
    assert pm.names == (phases.PHASE_SLOTS if effects else phases.DF_PHASES)
    n_b = [1500, 0, 3500, 3500]  # samples before the switch: [0.05, 0.2), none, all, all
    assert pm.samples[:, 0].tolist() == n_b
    assert (pm.samples[:, 0] + pm.samples[:, 1] == SIM.n_steps - SIM.k_skip).all()
    if effects:
        assert pm.samples[:, 3].tolist() == [1000] * 4  # [0.3, 0.4)
    for i in range(len(scen)):
        tr, div = record_closed_loop(plant, g, scen, i, SIM, REF)
        assert not div
        sw = float(scen.switch_time[i])
        for p, mask in _masks(tr, sw, 0.3, effects).items():
            if p not in pm.names:
                continue
            want = trace_metrics(tr, SIM, plant.u_max, mask=mask)
            got = pm.values[i, pm.names.index(p)]
            if not mask[SIM.k_skip :].any():
                assert np.isnan(got).all() and all(math.isnan(v) for v in want.values())
                continue
            np.testing.assert_allclose(got, [want[m] for m in METRIC_NAMES], rtol=1e-12)


def test_phases_partition_the_window() -> None:
    """Sums over the phases of each partition give the whole window's sums (n·rms², n·mean),
    the whole window's maxima are the larger phase maxima, for random scenarios with a load."""
    plant = PLANT
    entries = [
        {"delta_f_before": 0.3 * s, "delta_f_after": -0.3 * s, "switch_time": t_sw,
         "load_torque": 10.0 * s, "load_time": t_l}
        for s, t_sw, t_l in [(1, 0.15, 0.25), (-1, 0.33, 0.1), (1, 0.3, 0.0), (1, 0.07, 0.39)]
    ]  # fmt: skip
    scen = make_fixed_set(*entries)
    g = make_gains("bsmc", {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e6, "k2": 20.0})
    res = run_batch(plant, [g], scen, SIM, REF, phases=True)
    assert not res.diverged.any()
    pm = res.phases[0]  # type: ignore[index]
    whole = res.metrics[0]
    n = SIM.n_steps - SIM.k_skip
    j = {m: METRIC_NAMES.index(m) for m in METRIC_NAMES}
    for a, b in ((0, 1), (2, 3)):
        na, nb_ = pm.samples[:, a], pm.samples[:, b]
        assert (na + nb_ == n).all()
        va, vb = (np.where(np.isnan(v), 0.0, v) for v in (pm.values[:, a], pm.values[:, b]))
        sq = na * va[:, j["rms_error_deg"]] ** 2 + nb_ * vb[:, j["rms_error_deg"]] ** 2
        np.testing.assert_allclose(sq, n * whole[:, j["rms_error_deg"]] ** 2, rtol=1e-12)
        for m in ("chattering", "saturation", "hf_power", "travel"):
            np.testing.assert_allclose(
                na * va[:, j[m]] + nb_ * vb[:, j[m]], n * whole[:, j[m]], rtol=1e-12
            )
        for m in ("max_error_deg", "peak_command_V"):
            assert np.array_equal(np.maximum(va[:, j[m]], vb[:, j[m]]), whole[:, j[m]]), m
    assert pm.samples[2].tolist() == [2500, 1000, 0, 3500]  # load from t = 0: "off" is empty


def test_diverged_run_is_inf_in_its_phases_and_empty_phases_stay_nan() -> None:
    scen = make_fixed_set(SWITCHES[0], SWITCHES[2])
    g = make_gains("stabc", {**STABC, "c": 1e6, "k1": 1e6})  # absurd: blows up (test_kernel)
    res = run_batch(PlantParams(u_max=1e9), [g], scen, SIM, REF, phases=True)
    pm = res.phases[0]  # type: ignore[index]
    assert res.diverged[0].all()
    assert np.isinf(pm.values[0]).all()  # both phases had samples
    assert np.isinf(pm.values[1, 0]).all() and np.isnan(pm.values[1, 1]).all()
    agg = pm.aggregate("max")
    assert agg["df_before"]["rms_error_deg"] == math.inf and agg["df_after"]["scenarios"] == 1


def _study(**extra: object) -> object:
    return parse_study(
        {
            "study": {"name": "ph", "seed": 1},
            "simulation": {"duration": 0.4, "t_skip": 0.05},
            "uncertainty": {"scenarios": 0, "fixed": SWITCHES, **extra},
        }
    )


def test_simulate_result_has_the_phases_in_json_and_table() -> None:
    st = _study()
    res = simulate_study(st, "stabc", make_gains("stabc", STABC))  # type: ignore[arg-type]
    out = json.loads(res.to_json())
    assert list(out) == ["controller", "gains", "scenarios", "aggregate", "phases"]
    ph = out["phases"]
    assert ph["names"] == ["df_before", "df_after"] and len(ph["scenarios"]) == 4
    s0 = ph["scenarios"][0]["df_after"]
    assert (s0["t_start"], s0["t_end"], s0["samples"]) == (pytest.approx(0.2), 0.4, 2000)
    empty = ph["scenarios"][1]["df_before"]
    assert empty["samples"] == 0 and all(empty[m] is None for m in METRIC_NAMES)
    # the aggregate of a phase is over the scenarios that enter it (max here)
    after = [s["df_after"]["rms_error_deg"] for s in ph["scenarios"] if s["df_after"]["samples"]]
    assert ph["aggregate"]["df_after"]["scenarios"] == 2
    assert ph["aggregate"]["df_after"]["rms_error_deg"] == max(after)
    table = res.to_table()
    assert "per phase (df_before: before the δ_f switch" in table
    line = next(ln for ln in table.splitlines() if ln.startswith("  1 df_before"))
    assert line.split()[4:] == ["0", *["-"] * 7]  # 0 samples; dashes, not 0, for its metrics
    plain = simulate_study(st, "stabc", make_gains("stabc", STABC), phases=False)  # type: ignore[arg-type]
    assert plain.phases is None and list(plain.to_dict()) == list(out)[:4]
    assert np.array_equal(plain.metrics, res.metrics)
