"""The min/max envelope that long traces are drawn with (never an aliased decimation)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ehstune.report.envelope import envelope, response_view, trace_view


def test_envelope_of_a_fast_sine_keeps_its_amplitude_in_every_bin() -> None:
    # 1.3 kHz sampled at 10 kHz for 2 s: 20 000 samples, 20 per bin. The 20 phases k·0.13
    # (mod 1) of a bin leave no gap wider than 0.09 cycle, so some sample lies within 0.045
    # cycle of each crest: its value is at least a·cos(2π·0.045) = 0.96·a.
    a, fs = 2.5, 10_000.0
    t = np.arange(20_000) / fs
    y = a * np.sin(2 * np.pi * 1300.0 * t)
    env = envelope(t, y, 1000)
    lo, hi, mean = env.lo[:, 0], env.hi[:, 0], env.mean[:, 0]
    assert len(env) == 1000 and env.n_samples == 20_000 and not env.full_rate
    assert np.all(hi >= 0.96 * a) and np.all(lo <= -0.96 * a)
    assert np.all(hi <= a) and np.all(lo >= -a)
    assert np.max(np.abs(mean)) < 0.2 * a  # 2.6 periods per bin average out
    assert env.t[0] == pytest.approx(np.mean(t[:20])) and env.t[-1] == pytest.approx(
        np.mean(t[-20:])
    )
    # Keeping every 20th sample instead shows a 200 Hz alias (1300 − 3·500) that never
    # reaches the crests: its five phases 0, 0.2, 0.4, 0.6, 0.8 give at most a·sin(0.4π).
    dec = y[::20]
    assert np.max(np.abs(dec)) < 0.96 * a
    spec = np.abs(np.fft.rfft(dec))
    assert np.fft.rfftfreq(dec.size, 20 / fs)[np.argmax(spec)] == pytest.approx(200.0)


def test_envelope_is_exact_on_extremes_and_means() -> None:
    rng = np.random.default_rng(3)
    t = np.arange(10_007) * 1e-4
    v = rng.standard_normal((t.size, 3)) * [1.0, 5.0, 1e6]
    env = envelope(t, v, 333)
    assert env.lo.shape == env.hi.shape == env.mean.shape == (333, 3)
    np.testing.assert_array_equal(env.lo.min(axis=0), v.min(axis=0))
    np.testing.assert_array_equal(env.hi.max(axis=0), v.max(axis=0))
    starts = np.linspace(0, t.size, 334).astype(int)
    counts = np.diff(starts)
    assert set(counts) <= {30, 31} and counts.sum() == t.size
    np.testing.assert_allclose(env.mean.T @ counts / t.size, v.mean(axis=0), rtol=1e-12)
    j = 100  # one bin recomputed by hand
    blk = v[starts[j] : starts[j + 1]]
    np.testing.assert_array_equal(env.lo[j], blk.min(axis=0))
    np.testing.assert_array_equal(env.hi[j], blk.max(axis=0))
    assert np.all(env.lo <= env.mean) and np.all(env.mean <= env.hi)


def test_short_traces_stay_at_full_rate() -> None:
    t = np.arange(500) * 1e-4
    frame = pd.DataFrame({"t": t, "x": np.sin(t * 900.0), "y": np.cos(t)})
    view = trace_view(frame, ["x", "y"], max_samples=500, bins=10)
    assert view.full_rate and len(view) == 500 and view.channels == ("x", "y")
    lo, hi, mean = view.column("x")
    np.testing.assert_array_equal(mean, frame["x"].to_numpy())
    np.testing.assert_array_equal(lo, hi)
    np.testing.assert_array_equal(view.t, t)
    long = trace_view(frame, ["x"], max_samples=499, bins=10)
    assert not long.full_rate and len(long) == 10 and long.n_samples == 500
    assert long.peak_abs("x") == pytest.approx(np.max(np.abs(frame["x"])), rel=0, abs=0)
    with pytest.raises(ValueError):
        envelope(t, t, 0)


def test_response_view_forms_error_and_torque_per_sample() -> None:
    # θ and θd both oscillate fast in phase: each envelope is wide, their difference is tiny.
    # The error's envelope must be that of θ − θd sample by sample, not hi(θ) − lo(θd).
    t = np.arange(40_000) * 1e-4
    theta_d = 0.3 * np.sin(2 * np.pi * 1300.0 * t)
    frame = pd.DataFrame(
        {
            "t": t,
            "theta": theta_d + 1e-4,
            "theta_d": theta_d,
            "p1": 5e6 + 1e5 * np.sin(t),
            "p2": np.full(t.size, 5e6),
            "u": np.zeros(t.size),
            "u_cmd": np.linspace(-20.0, 30.0, t.size),
        }
    )
    view = response_view(frame, area=2e-4, bins=400)
    assert not view.full_rate and len(view) == 400
    lo, hi, _ = view.column("e")
    np.testing.assert_allclose(lo, 1e-4, rtol=1e-9)
    np.testing.assert_allclose(hi, 1e-4, rtol=1e-9)
    _, hi_tau, _ = view.column("tau_L")
    assert hi_tau.max() == pytest.approx(2e-4 * 1e5 * np.sin(t).max(), rel=1e-12)
    assert view.peak_abs("u_cmd") == 30.0
    with pytest.raises(ValueError, match="piston area"):
        response_view(frame)


def test_report_case_figure_draws_envelopes(tmp_path: Path) -> None:
    # A 10 s trace at 0.1 ms (100 000 samples): the report reduces it to 2 000 bins and the
    # case figure draws their bands (fill_between) instead of a decimated line.
    from ehstune.report.figures import draw_case
    from ehstune.report.resim import TraceCase

    t = np.arange(100_000) * 1e-4
    theta_d = np.radians(17.0) * np.sin(10.0 * t)
    u = np.where(np.sin(2 * np.pi * 1300.0 * t) > 0, 10.0, -10.0)
    frame = pd.DataFrame(
        {"t": t, "theta": theta_d + 1e-3 * np.sin(2 * np.pi * 1300.0 * t), "theta_d": theta_d,
         "e": 1e-3 * np.sin(2 * np.pi * 1300.0 * t), "tau_L": 100.0 * np.sin(10.0 * t),
         "u": u, "u_cmd": 3.0 * u}
    )  # fmt: skip
    view = response_view(frame)
    assert not view.full_rate and len(view) == 2000
    lo, hi, _ = view.column("u")
    assert np.all(lo == -10.0) and np.all(hi == 10.0)  # rail to rail in every bin
    m = {"rms_error_deg": 0.04, "max_error_deg": 0.06, "chattering": 2.0, "saturation": 1.0}
    rec = {"leakage_scale": 1.0, "friction": 50.0, "delta_f_before": 0.5,
           "delta_f_after": -0.5, "switch_time": 5.0}  # fmt: skip
    case = TraceCase("paper_case", "paper's case", rec, {"stabc": view, "bsmc": view},
                     {"stabc": m, "bsmc": m})  # fmt: skip
    out = draw_case(case, tmp_path / "case.png", 10.0)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
