"""The reference kinds (SPEC §2, issue 13): derivatives, preview events, bounds, the CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from ehstune.cli import main
from ehstune.controllers import get
from ehstune.sim.closedloop import record_closed_loop, trace_metrics
from ehstune.sim.plant import PlantParams
from ehstune.sim.preview import _numeric_events
from ehstune.sim.reference import (
    ChirpReference,
    MultisineReference,
    SineReference,
    TrapezoidReference,
    reference_sine,
)
from ehstune.sim.scenarios import Uncertainty, sample_scenarios
from ehstune.sim.simulation import Simulation, run_batch

MULTI = MultisineReference(
    components=[
        {"amplitude_deg": 10.0, "frequency": 10.0},
        {"amplitude_deg": 4.0, "frequency": 27.0, "phase_deg": 30.0},
        {"amplitude_deg": 1.5, "frequency": 61.0, "phase_deg": -80.0},
    ]
)
TRAP = TrapezoidReference(amplitude_deg=12.0, ramp_time=0.3, hold_time=0.1, corner_time=0.08)
CHIRP = ChirpReference(amplitude_deg=10.0, f0=5.0, f1=30.0, sweep_time=2.0)
KINDS = {"sine": SineReference(), "multisine": MULTI, "trapezoid": TRAP, "chirp": CHIRP}


def _trapezoid_breaks(ref: TrapezoidReference, t_end: float) -> np.ndarray:
    """Where the trapezoid's pieces meet: ramp ends and corner ends (θd⁽⁴⁾ jumps there)."""
    half, tr, tc = 0.5 * ref.period(), ref.ramp_time, ref.corner_time
    mid = np.arange(0, int(t_end / half) + 2) * half
    return np.concatenate([mid + s for s in (-tr / 2, tr / 2, -tr / 2 + tc, tr / 2 - tc)])


@pytest.mark.parametrize("kind", list(KINDS))
def test_derivatives_match_central_differences(kind: str) -> None:
    """Each of θ̇d … θd⁽⁴⁾ against a central difference of the one before, on 2000 times.

    h = 1e-5 s: truncation (w·h)²/6 < 1e-6 up to w = 240 rad/s, rounding ε/(w·h) < 1e-10.
    The error is relative to the derivative's largest |value| on the sample."""
    ref = KINDS[kind]
    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(0.0, 2.0, 2000))
    if isinstance(ref, TrapezoidReference):  # a difference must not straddle a break
        br = _trapezoid_breaks(ref, 2.0)
        t = t[np.min(np.abs(t[:, None] - br[None, :]), axis=1) > 3e-5]
    h = 1e-5
    d, dp, dm = ref.derivatives(t), ref.derivatives(t + h), ref.derivatives(t - h)
    for k in range(4):
        fd = (dp[k] - dm[k]) / (2.0 * h)
        scale = np.abs(d[k + 1]).max()
        assert scale > 0.0
        assert np.abs(fd - d[k + 1]).max() <= 1e-6 * scale, (kind, k + 1)


def test_evaluate_is_the_kernel_function() -> None:
    """evaluate() (the kernel's numba function) and the numpy derivatives() agree."""
    t = np.linspace(0.0, 3.0, 777)
    for ref in KINDS.values():
        ev, d = ref.evaluate(t), ref.derivatives(t)
        np.testing.assert_allclose(ev, np.vstack(d[:4]), rtol=1e-12, atol=1e-12)
    s = SineReference(amplitude_deg=13.0, frequency=7.0)
    exact = np.array([reference_sine(x, s.amplitude, s.frequency) for x in t]).T
    assert np.array_equal(s.evaluate(t), exact)  # the sine branch: the same bits


def test_trapezoid_is_c3_and_periodic() -> None:
    """θd … θd⁽³⁾ are continuous at every break; values repeat after one period; the holds."""
    ref = TRAP
    br = _trapezoid_breaks(ref, 1.0)
    br = br[br > 0.0]
    lo, hi = np.vstack(ref.derivatives(br - 1e-10)), np.vstack(ref.derivatives(br + 1e-10))
    scale = np.array([ref.amplitude, ref.speed, 1.875 * ref.speed / ref.corner_time,
                      10.0 / math.sqrt(3.0) * ref.speed / ref.corner_time**2])  # fmt: skip
    assert np.all(np.abs(hi[:4] - lo[:4]) <= 1e-6 * scale[:, None])
    t = np.linspace(0.0, 0.8, 101)
    np.testing.assert_allclose(
        np.vstack(ref.derivatives(t + 3 * ref.period())), np.vstack(ref.derivatives(t)),
        rtol=0, atol=1e-9 * scale.max(),
    )  # fmt: skip
    th, om = ref.derivatives(np.array([0.0, 0.2, 0.4, 0.6]))[:2]  # rise, hold +a, fall, hold −a
    np.testing.assert_allclose(th, [0.0, ref.amplitude, 0.0, -ref.amplitude], atol=1e-15)
    np.testing.assert_allclose(om, [ref.speed, 0.0, -ref.speed, 0.0], atol=1e-12)


def test_sine_events_are_analytic() -> None:
    ref, dur = SineReference(amplitude_deg=17.0, frequency=10.0), 1.0
    ev = ref.events(dur)
    a, w = ref.amplitude, ref.frequency
    n = ev.shape[0]
    assert ev.shape == (4, 4)  # zeros at 0.157, 0.471, 0.785 s; the 4th peak (0.94) inside
    np.testing.assert_allclose(ev[1:, 0], (0.5 + np.arange(n - 1)) * math.pi / w, rtol=1e-15)
    np.testing.assert_allclose(ev[:, 1], np.arange(n) * math.pi / w, rtol=1e-15)
    np.testing.assert_allclose(ev[:, 2], 0.0, atol=1e-15)
    np.testing.assert_allclose(ev[:, 3], a * w * (-1.0) ** np.arange(n), rtol=1e-14)
    # the numerical path (multisine, chirp) finds the same rows
    np.testing.assert_allclose(_numeric_events(ref, dur), ev, rtol=0, atol=1e-11)
    # a peak beyond the duration is clipped to it
    ev = ref.events(0.3)
    assert ev[-1, 0] == pytest.approx(0.5 * math.pi / w) and ev[-1, 1] == 0.3


@pytest.mark.parametrize("ref", [MULTI, CHIRP], ids=["multisine", "chirp"])
def test_numeric_events_are_zeros_and_peaks(ref: MultisineReference | ChirpReference) -> None:
    """θ̇d(t_start) = 0, θ̈d(t_c) = 0 inside, |θ̇d(t_c)| the half-cycle's largest, signs alternate."""
    dur = 1.5
    ev = ref.events(dur)
    assert ev.shape[1] == 4 and ev.shape[0] > 5 and ev[0, 0] == 0.0
    assert np.all(np.diff(ev[:, 0]) > 0.0) and np.all(ev[:, 1] >= ev[:, 0])
    d_start = ref.derivatives(ev[1:, 0])
    vmax = ref.derivative_bounds(dur)["max_speed_rad_s"]
    amax = ref.derivative_bounds(dur)["max_acceleration_rad_s2"]
    # a root to 1e-12 s: |θ̇d| ≤ 1e-12·max|θ̈d| (+ rounding)
    assert np.abs(d_start[1]).max() <= 1e-12 * amax + 1e-13 * vmax
    ends = np.append(ev[1:, 0], dur)
    inner = (ev[:, 1] > ev[:, 0]) & (ev[:, 1] < ends)
    jmax = ref.derivative_bounds(dur)["max_jerk_rad_s3"]
    assert np.abs(ref.derivatives(ev[inner, 1])[2]).max() <= 1e-12 * jmax + 1e-13 * amax
    np.testing.assert_allclose(ev[:, 2:], np.vstack(ref.derivatives(ev[:, 1])[:2]).T)
    assert np.all(np.sign(ev[1:, 3]) == -np.sign(ev[:-1, 3]))
    t = np.linspace(0.0, dur, 200_001)
    v = ref.derivatives(t)[1]
    k = np.searchsorted(ev[:, 0], t, side="right") - 1  # half-cycle of each grid time
    for i in range(ev.shape[0]):
        assert np.abs(v[k == i]).max() <= abs(ev[i, 3]) * (1.0 + 1e-12)


def test_trapezoid_events_are_the_ramps() -> None:
    ref, dur = TRAP, 1.3
    ev = ref.events(dur)
    half = 0.5 * ref.period()  # 0.4 s: ramps centred at 0, 0.4, 0.8, 1.2 s
    np.testing.assert_allclose(ev[:, 0], [0.0, 0.25, 0.65, 1.05], atol=1e-15)
    np.testing.assert_allclose(ev[:, 1], np.arange(4) * half, atol=1e-15)
    np.testing.assert_allclose(ev[:, 2], 0.0, atol=1e-15)
    np.testing.assert_allclose(ev[:, 3], ref.speed * np.array([1, -1, 1, -1]), rtol=1e-14)


def test_derivative_bounds_cover_a_dense_grid() -> None:
    """Closed form (sine, trapezoid: attained) and grid maxima (multisine, chirp: ≥ the truth)."""
    dur = 2.0
    t = np.linspace(0.0, dur, 400_001)
    for name, ref in KINDS.items():
        b = ref.derivative_bounds(dur)
        d = ref.derivatives(t)
        keys = ("max_speed_rad_s", "max_acceleration_rad_s2", "max_jerk_rad_s3")
        for k, key in zip((1, 2, 3), keys, strict=True):
            dense = np.abs(d[k]).max()
            assert dense <= b[key] * (1.0 + 1e-9), (name, key)
            assert b[key] <= dense * 1.002, (name, key)  # tight: margin 0.1 % + grid
        assert b["method"].startswith("analytic") == (name in ("sine", "trapezoid"))
    s = SineReference()
    assert s.derivative_bounds(1.0)["max_speed_rad_s"] == s.amplitude * s.frequency


@pytest.mark.parametrize("kind", ["multisine", "trapezoid", "chirp"])
def test_batch_and_recorder_follow_the_reference(kind: str) -> None:
    """The recorder's reference columns are the kind's θd … θd⁽³⁾; batch metrics = its trace's."""
    ref, sim = KINDS[kind], Simulation(duration=0.3, t_skip=0.05)
    spec, plant = get("stabc"), PlantParams()
    gains = spec.make_gains(spec.example)
    sc = sample_scenarios(Uncertainty(scenarios=2), 5)
    trace, diverged = record_closed_loop(plant, gains, sc, 1, sim, ref)
    assert not diverged
    t = trace[:, 0]
    np.testing.assert_array_equal(trace[:, 5:9].T, ref.evaluate(t))
    mets = trace_metrics(trace, sim, plant.u_max)
    b = run_batch(plant, [gains], sc, sim, ref)
    assert b.metrics[0, 1, 0] == pytest.approx(mets["rms_error_deg"], rel=1e-12)
    assert 0.0 < mets["rms_error_deg"] < 5.0  # it tracks


def _study(tmp: Path, kind: str, body: str, duration: float = 0.3) -> Path:
    p = tmp / f"{kind}.toml"
    p.write_text(
        f'[study]\nname = "ref_{kind}"\ncontrollers = ["stabc"]\n\n[simulation]\n'
        f"duration = {duration}\nt_skip = 0.05\n\n[uncertainty]\nscenarios = 1\n\n"
        f'[reference]\nkind = "{kind}"\n{body}\n',
        encoding="utf-8",
    )
    return p


BODIES = {
    "sine": "amplitude_deg = 17.0\nfrequency = 10.0",
    "multisine": "[[reference.components]]\namplitude_deg = 10.0\nfrequency = 10.0\n"
    "[[reference.components]]\namplitude_deg = 3.0\nfrequency = 30.0\nphase_deg = 45.0",
    "trapezoid": "amplitude_deg = 10.0\nramp_time = 0.2\nhold_time = 0.05\ncorner_time = 0.05",
    "chirp": "amplitude_deg = 10.0\nf0 = 5.0\nf1 = 25.0",
}


@pytest.mark.slow
@pytest.mark.parametrize("kind", list(BODIES))
def test_simulate_and_limit_run_per_kind(
    kind: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``ehstune simulate`` and ``ehstune limit`` on a tiny study of each kind."""
    study = _study(tmp_path, kind, BODIES[kind])
    assert main(["simulate", str(study), "--controller", "stabc", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["scenarios"][0]["diverged"] is False
    out_file = tmp_path / "limit.json"
    assert main(["limit", str(study), "--scenario", "0", "--out", str(out_file)]) == 0
    capsys.readouterr()
    lim = json.loads(out_file.read_text(encoding="utf-8"))
    assert lim["success"] is True
    # the limit is a lower bound on what a controller reaches, and the exact-plant replay of
    # its command is close to it (the OCP tracks the same θd as the kernel)
    assert 0.0 <= lim["rms_error_deg"] <= out["scenarios"][0]["rms_error_deg"]
    assert lim["replay_rms_error_deg"] == pytest.approx(lim["rms_error_deg"], abs=0.02)


BAD = [
    ("trapezoid", "corner_time = 0.2\nramp_time = 0.3", "reference.corner_time"),
    ("trapezoid", "hold_time = -0.1", "reference.hold_time"),
    ("chirp", "f1 = 0.0", "reference.f1"),
    ("chirp", "f0 = 20.0\nf1 = 1.0\nsweep_time = 0.1", "reference.f1"),  # f < 0 before the end
    ("multisine", "[[reference.components]]\namplitude_deg = -2.0\nfrequency = 3.0",
     "reference.components[0].amplitude_deg"),
    ("multisine", "[[reference.components]]\namplitude_deg = 30.0\nfrequency = 3.0\n"
     "[[reference.components]]\namplitude_deg = 20.0\nfrequency = 5.0", "reference.components"),
    ("sine", "amplitude_deg = 50.0", "reference.amplitude_deg"),
    ("sine", "ramp_time = 0.2", "reference.ramp_time"),  # another kind's key
    ("square", "", "reference.kind"),
]  # fmt: skip


@pytest.mark.parametrize(("kind", "body", "key"), BAD)
def test_bad_reference_is_one_line_exit_2_nothing_written(
    kind: str, body: str, key: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    study = _study(tmp_path, kind, body)
    out_file = tmp_path / "limit.json"
    assert main(["limit", str(study), "--out", str(out_file)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{key}:" in err, err
    assert not out_file.exists()
    assert main(["simulate", str(study), "--controller", "stabc"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == [study.name]


@pytest.mark.parametrize("kind", ["multisine", "trapezoid", "chirp"])
def test_perturbation_bounds_per_kind_against_every_sample(kind: str) -> None:
    """estimate_bounds along each kind against the perturbations at every sample of the run;
    the friction reversals are the starts of the half-cycles."""
    ref, sim = KINDS[kind], Simulation(duration=1.0, sample_time=1e-5, t_skip=0.0)
    plant = PlantParams()
    u = Uncertainty(
        scenarios=3, paper_case=True, relative={"beta": 0.2, "kt": 0.1, "I": 0.2, "B": 0.3}
    )
    sc = sample_scenarios(u, 3)
    from ehstune.analysis.bounds import estimate_bounds
    from ehstune.analysis.perturbations import along_reference
    from ehstune.study import StabilityConfig

    b = estimate_bounds(plant, ref, sim, sc, StabilityConfig(safety=1.0))
    t = np.arange(sim.n_steps + 1) * sim.sample_time
    t_sw = np.ceil(sc.switch_time / sim.sample_time - 1e-9) * sim.sample_time
    df = np.where(t[None, :] < t_sw[:, None], sc.delta_f_before[:, None], sc.delta_f_after[:, None])
    al = along_reference(plant, ref, sc, t, df)
    dense = {"delta0": al.d1, "D2": al.d2, "delta2": al.d2_dot}
    for k, arr in dense.items():
        # grid maxima: at most the dense value (+ the kinks' one-sided limits), close below it
        assert b.estimated[k] == pytest.approx(float(np.abs(arr).max()), rel=2e-3), k
    rev = [e for e in b.events if e.kind == "friction_reversal"]
    assert rev and rev[0].occurrences == ref.events(sim.duration).shape[0] - 1
    assert b.reference_bounds == ref.derivative_bounds(sim.duration)


def test_limit_tracks_the_kernels_reference() -> None:
    """The OCP's CasADi θd(t) is the kernel's θd for every kind (to rounding)."""
    import casadi as ca

    from ehstune.analysis.limit import theta_d_casadi

    t = np.linspace(0.0, 3.0, 3001)
    ts = ca.SX.sym("t")
    for name, ref in KINDS.items():
        f = ca.Function("thd", [ts], [theta_d_casadi(ref, ts)])
        got = np.array(f(t)).ravel()
        np.testing.assert_allclose(got, ref.evaluate(t)[0], rtol=0, atol=1e-12, err_msg=name)
