"""Perturbation bounds along the reference (SPEC §6) and the ``ehstune bounds`` command."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import make_fixed_set
from scipy.optimize import minimize_scalar
from spec_oracle import g_hat, spec_rhs

from ehstune.analysis.bounds import PerturbationBounds, estimate_bounds
from ehstune.analysis.perturbations import along_reference
from ehstune.analysis.stability import estimate_study_bounds
from ehstune.cli import main
from ehstune.sim.plant import PlantParams
from ehstune.sim.reference import SineReference
from ehstune.sim.scenarios import ScenarioSet, Uncertainty, sample_scenarios
from ehstune.sim.simulation import Simulation
from ehstune.study import StabilityConfig, load_study, parse_study

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "paper.toml"
P = PlantParams()
REF = SineReference()
SIM = Simulation()
RAW = StabilityConfig(safety=1.0)


def test_pure_delta_f_matches_the_closed_form() -> None:
    """No leakage, no friction, constant δ_f: d2 = −δ_f·C·θ̇d/(V0² − A²θd²), C = 2A²βV0/I.

    With θd = a·sin φ: max|d2| = δ_f·C·a·w/V0² (at φ = 0, since 1 − 2(A·a/V0)² > 0), and
    ḋ2 = −δ_f·C·(a·w²/V0²)·sin φ·(c − 1 + c·cos²φ)/(1 − c·sin²φ)², c = (A·a/V0)².
    """
    dfv = 0.5
    sc = make_fixed_set({"leakage_scale": 0.0, "friction": 0.0, "delta_f_before": dfv,
                         "delta_f_after": dfv})  # fmt: skip
    b = estimate_bounds(P, REF, SIM, sc, RAW)
    a, w, v0 = REF.amplitude, REF.frequency, P.V01
    big_c = 2.0 * P.A**2 * P.beta * v0 / P.I
    c = (P.A * a / v0) ** 2
    d2_max = dfv * big_c * a * w / v0**2

    def minus_shape(f: float) -> float:
        return -abs(math.sin(f) * (c - 1 + c * math.cos(f) ** 2) / (1 - c * math.sin(f) ** 2) ** 2)

    shape = minimize_scalar(minus_shape, bounds=(0.0, math.pi), method="bounded",
                            options={"xatol": 1e-10})  # fmt: skip
    d2_dot_max = dfv * big_c * a * w**2 / v0**2 * -shape.fun
    assert b.D2 == pytest.approx(d2_max, rel=0.01)
    assert b.delta2 == pytest.approx(d2_dot_max, rel=0.01)
    # the grid is much better than the 1 % the issue asks for
    assert b.D2 == pytest.approx(d2_max, rel=1e-6)
    assert b.delta2 == pytest.approx(d2_dot_max, rel=1e-4)
    assert b.delta0 == 0.0 and b.delta1 == 0.0
    assert b.events == []  # nothing jumps: no switch, no friction
    assert (b.D2, b.delta2) == pytest.approx((1.4202e6, 1.5708e7), rel=1e-4)  # docs/stability.md


def test_switch_event_is_the_closed_form_jump() -> None:
    """The δ_f jump of d2 at the first sample ≥ switch time is −Δδ_f·A²β/I·h(θd)·θ̇d."""
    sc = make_fixed_set({"leakage_scale": 1.0, "friction": 50.0, "delta_f_before": 0.5,
                         "delta_f_after": -0.5, "switch_time": 4.99995})  # fmt: skip
    b = estimate_bounds(P, REF, SIM, sc, RAW)
    sw = [e for e in b.events if e.kind == "delta_f_switch"]
    assert len(sw) == 1 and sw[0].scenario == 0
    assert sw[0].time_s == pytest.approx(5.0, abs=1e-12)  # k·Ts with t_k ≥ 4.99995
    th, om = REF.amplitude * math.sin(50.0), REF.amplitude * REF.frequency * math.cos(50.0)
    h = 1.0 / (P.V01 + P.A * th) + 1.0 / (P.V02 - P.A * th)
    # Δδ_f = −0.5 − 0.5 = −1
    assert sw[0].jump == pytest.approx(1.0 * P.A**2 * P.beta / P.I * h * om, rel=1e-9)
    rev = [e for e in b.events if e.kind == "friction_reversal"]
    # reversals at (k + 1/2)·π/w < 10 s: k = 0 … 31
    assert len(rev) == 1 and rev[0].occurrences == 32
    assert rev[0].time_s == pytest.approx(math.pi / 20.0)
    # |Δd2| = K·|ΔQ_LI|, K = A·β·h/I at θd = ±a, |ΔQ_LI| = (2·I·F_c/A)·(|c1|·2·I·a·w²/A + c2/2)
    dpl = 2.0 * P.I * 50.0 / P.A
    dq = dpl * (abs(P.c1) * 2.0 * P.I * REF.amplitude * REF.frequency**2 / P.A + P.c2 / 2.0)
    h_end = 1.0 / (P.V01 + P.A * REF.amplitude) + 1.0 / (P.V02 - P.A * REF.amplitude)
    assert abs(rev[0].jump) == pytest.approx(P.A * P.beta * h_end / P.I * dq, rel=1e-6)


def test_paper_case_bounds_agree_with_the_spec() -> None:
    """SPEC §6 quotes δ2 ≈ 1.6e7 rad/s⁴ and D2 ≈ 1.5e6 rad/s³ (before the safety factor)."""
    b = estimate_study_bounds(load_study(PAPER))
    assert b.estimated["delta2"] == pytest.approx(1.6e7, rel=0.05)
    assert b.estimated["D2"] == pytest.approx(1.5e6, rel=0.05)
    assert b.estimated["delta0"] == pytest.approx(50.0, rel=1e-12)
    assert b.safety == 1.5
    for k in ("delta0", "delta2", "D2"):
        assert getattr(b, k) == pytest.approx(1.5 * b.estimated[k], rel=1e-12)
        assert b.origin[k] == "auto"
    assert b.delta1 == 0.0 and b.origin["delta1"] == "auto"
    assert 12.0 < b.reference_command_peak_V < 12.5  # > u_max: the +50 % case saturates


def test_user_values_override_and_are_marked() -> None:
    st = parse_study({"study": {"name": "x"}, "stability": {"delta2": 1e6, "delta1": 2.0}})
    b = estimate_study_bounds(st)
    assert (b.delta2, b.delta1) == (1e6, 2.0)
    assert b.origin == {"delta0": "auto", "delta1": "user", "delta2": "user", "D2": "auto"}
    assert b.estimated["delta2"] > 1e7  # still estimated, for comparison


def _dense_maxima(sc: ScenarioSet, sim: Simulation) -> dict[str, float]:
    """Brute force: every controller sample t_k, δ_f(t_k) with the kernel's switch rule."""
    t = np.arange(sim.n_steps + 1) * sim.sample_time
    t_sw = np.ceil(sc.switch_time / sim.sample_time - 1e-9) * sim.sample_time
    before = t[None, :] < t_sw[:, None]
    df = np.where(before, sc.delta_f_before[:, None], sc.delta_f_after[:, None])
    al = along_reference(P, REF, sc, t, df)
    return {
        "delta0": float(np.abs(al.d1).max()),
        "D2": float(np.abs(al.d2).max()),
        "delta2": float(np.abs(al.d2_dot).max()),
    }


def test_phase_grid_agrees_with_every_controller_sample() -> None:
    """The phase grid (2048 per period + piece ends) against all 1e5 samples of a 10 s run."""
    u = Uncertainty(
        scenarios=6,
        paper_case=True,
        relative={"beta": 0.2, "kt": 0.1, "I": 0.2, "B": 0.3, "V0": 0.1},
    )
    sc = sample_scenarios(u, 3)
    b = estimate_bounds(P, REF, SIM, sc, RAW)
    dense = _dense_maxima(sc, SIM)
    for k in ("delta0", "D2", "delta2"):
        assert b.estimated[k] == pytest.approx(dense[k], rel=1e-4), k


@pytest.mark.parametrize("duration", [0.05, 0.23, 0.7])
def test_phase_grid_on_runs_shorter_than_a_period(duration: float) -> None:
    """Partial periods and switches inside them: the phase masks against every sample."""
    sc = make_fixed_set(
        {"friction": 50.0, "delta_f_before": 0.5, "delta_f_after": -0.3, "switch_time": 0.1},
        {"leakage_scale": 2.0, "friction": 10.0, "delta_f_before": -0.5, "delta_f_after": 0.5,
         "switch_time": 0.0},
        {"leakage_scale": 0.5, "delta_f_before": 0.2, "delta_f_after": 0.5, "switch_time": 0.3},
    )  # fmt: skip
    sim = Simulation(duration=duration, sample_time=1e-5, t_skip=0.0)
    b = estimate_bounds(P, REF, sim, sc, RAW)
    dense = _dense_maxima(sc, sim)
    for k in ("delta0", "D2", "delta2"):
        assert b.estimated[k] == pytest.approx(dense[k], rel=1e-5), k
    switches = [(e.scenario, round(e.time_s, 9)) for e in b.events if e.kind == "delta_f_switch"]
    expected = [(0, 0.1), (2, 0.3)]  # scenario 1 switches at t = 0: δ_f_after throughout
    assert switches == [s for s in expected if s[1] < duration]


def test_d2_dot_is_the_derivative_of_d2() -> None:
    """Chain-rule ḋ2 against a central difference of d2 (all parametric errors, leakage)."""
    sc = make_fixed_set({"leakage_scale": 1.7, "friction": 30.0, "delta_f_before": 0.3,
                         "delta_f_after": 0.3, "relative": {"beta": -0.2, "kt": 0.15, "I": 0.1,
                                                            "B": -0.25, "V0": 0.08}})  # fmt: skip
    t = np.linspace(0.01, 0.6, 400)
    t = t[np.abs(np.cos(REF.frequency * t)) > 1e-3]  # stay off the friction reversals
    h = 1e-6
    f = np.full((1, t.size), 0.3)
    d_plus = along_reference(P, REF, sc, t + h, f).d2
    d_minus = along_reference(P, REF, sc, t - h, f).d2
    fd = (d_plus - d_minus) / (2.0 * h)
    exact = along_reference(P, REF, sc, t, f).d2_dot
    scale = np.abs(exact).max()
    assert np.abs(fd - exact).max() < 1e-6 * scale


def test_perturbations_reproduce_the_true_plant() -> None:
    """At the reference state, the oracle plant (tests/spec_oracle.py) driven by the reference
    command gives ω̇ = θ̈d, ẋ3 = ẋ3r, and ẋ3 − f̂ − ĝ·u = d2, ω̇ − x3 + (B/I)·ω = d1."""
    rel = {"beta": 0.12, "kt": -0.1, "I": 0.2, "B": 0.3, "V0": -0.05}
    sc = make_fixed_set({"leakage_scale": 1.4, "friction": 40.0, "delta_f_before": -0.4,
                         "delta_f_after": -0.4, "relative": rel})  # fmt: skip
    true = {
        "I": P.I * 1.2, "B": P.B * 1.3, "V01": P.V01 * 0.95, "V02": P.V02 * 0.95,
        "kt": P.kt * 0.9, "beta": P.beta * 1.12,
    }  # fmt: skip
    a, w = REF.amplitude, REF.frequency
    for t in (0.05, 0.2, 0.33, 0.5):
        th, om, al = a * math.sin(w * t), a * w * math.cos(w * t), -a * w * w * math.sin(w * t)
        je = -a * w**3 * math.cos(w * t)
        pl = (true["I"] * (al + 40.0 * math.copysign(1.0, om)) + true["B"] * om) / P.A
        p1, p2 = 0.5 * (P.Ps + P.Pr + pl), 0.5 * (P.Ps + P.Pr - pl)
        pert = along_reference(P, REF, sc, np.array([t]), np.array([[-0.4]]))
        u = float(pert.u_ref[0, 0])
        _, domega, dp1, dp2 = spec_rhs((th, om, p1, p2), u, true, 1.4, 40.0, -0.4)
        x3_dot = P.A * (dp1 - dp2) / P.I
        assert domega == pytest.approx(al, rel=1e-9, abs=1e-9)
        assert x3_dot == pytest.approx(P.A * (true["I"] * je + true["B"] * al) / P.A / P.I,
                                       rel=1e-9)  # fmt: skip
        v1, v2 = P.V01 + P.A * th, P.V02 - P.A * th
        f_hat = -om * P.beta * P.A**2 / P.I * (1.0 / v1 + 1.0 / v2)
        d2 = x3_dot - f_hat - g_hat(math.copysign(1.0, u), th, p1, p2) * u
        assert float(pert.d2[0, 0]) == pytest.approx(d2, rel=1e-8)
        d1 = domega - (P.A * pl / P.I - P.B / P.I * om)
        assert float(pert.d1[0, 0]) == pytest.approx(d1, rel=1e-9)


def test_estimation_is_fast_for_64_scenarios() -> None:
    """The issue's budget: < 1 s for 64 scenarios × 10 s at Ts = 1e-4 (measured ≈ 0.05 s)."""
    u = Uncertainty(scenarios=64, relative={"beta": 0.2, "kt": 0.1, "I": 0.1, "B": 0.2, "V0": 0.1})
    sc = sample_scenarios(u, 0)
    estimate_bounds(P, REF, SIM, sc.subset([0]), StabilityConfig())  # warm up
    t0 = time.perf_counter()
    estimate_bounds(P, REF, SIM, sc, StabilityConfig())
    assert time.perf_counter() - t0 < 1.0


def test_to_dict_round_trip_is_json() -> None:
    b = estimate_study_bounds(load_study(PAPER))
    d = json.loads(json.dumps(b.to_dict(), allow_nan=False))
    assert d["units"] == {"delta0": "rad/s^2", "delta1": "rad^0.5/s^2", "delta2": "rad/s^4",
                          "D2": "rad/s^3"}  # fmt: skip
    assert PerturbationBounds.from_dict(d) == b


def test_cli_bounds_json_end_to_end(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bounds", str(PAPER), "--gains", "paper", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["bounds"]["delta0"] == pytest.approx(75.0)
    by = {a["controller"]: a for a in out["assessments"]}
    assert set(by) == {"bsmc", "stabc"}
    assert set(by["stabc"]["checks"]) == {"outer", "paper", "lmi"}
    assert set(by["bsmc"]["checks"]) == {"outer", "bsmc_inner"}
    assert by["stabc"]["checks"]["lmi"]["ok"] is True
    assert by["stabc"]["checks"]["paper"]["ok"] is False
    assert by["stabc"]["checks"]["outer"]["margin"] == pytest.approx(math.log(70 / 75))
    assert by["stabc"]["feasible"] is False and "fails: outer" in by["stabc"]["verdict"]
    # the BSMC is judged on its own checks under the STABC-only lmi mode
    assert by["bsmc"]["enforced"] == ["outer", "bsmc_inner"]
    assert "'lmi' is not a bsmc check; fails: outer)" in by["bsmc"]["verdict"]


def test_cli_bounds_text_subprocess(tmp_path: Path) -> None:
    gains = tmp_path / "g.json"
    gains.write_text(json.dumps({"c": 200, "k1": 200, "eta1": 80, "eta2": 1e9, "eta3": 5e7,
                                 "lambda": 1.0475}))  # fmt: skip
    exe = Path(sys.executable).with_name("ehstune")
    r = subprocess.run([str(exe), "bounds", str(PAPER), "--gains", str(gains)],
                       capture_output=True, text=True, check=False)  # fmt: skip
    assert r.returncode == 0, r.stderr
    verdict = (
        "stabc: feasible under constraint = 'lmi' (enforced for stabc: outer, lmi); "
        "certificate outer + lmi: yes"
    )
    for s in ("delta2", "rad/s^4", "D2", "rad/s^3", "delta_f_switch", "stabc gains", verdict):
        assert s in r.stdout
    assert "bsmc gains" not in r.stdout  # the file holds STABC gains only


@pytest.mark.parametrize(
    ("args", "text"),
    [
        (["bounds", "nope.toml"], "cannot read study file"),
        (["bounds", str(PAPER), "--gains", "missing.json"], "cannot read gains file"),
        (["bounds", "BAD", "--gains", "BADGAINS"], "eta3: not a gain of bsmc"),
        (["bounds", "BADSTAB"], "stability.delta2"),
    ],
)
def test_cli_bounds_bad_input_exits_2(
    args: list[str], text: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad_gains = tmp_path / "g.json"
    bad_gains.write_text(json.dumps({"c": 1, "k1": 1, "eta1": 1, "eta2": 1, "eta3": 1}))
    bad_stab = tmp_path / "s.toml"
    bad_stab.write_text('[study]\nname = "s"\n[stability]\ndelta2 = -1.0\n')
    sub = {"BAD": str(PAPER), "BADGAINS": str(bad_gains), "BADSTAB": str(bad_stab)}
    argv = [sub.get(a, a) for a in args]
    if args[-1] == "BADGAINS":
        argv += ["--controller", "bsmc"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert text in err and len(err.strip().splitlines()) == 1
