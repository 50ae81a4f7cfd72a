"""The rate governor (issue 13): preview, shaping, learning, configuration."""

from __future__ import annotations

import math
from pathlib import Path

import numba as nb
import numpy as np
import pytest
from pydantic import ValidationError
from tuning_helpers import assert_bad_study_rejected

from ehstune.sim.governor import (
    UNLIMITED,
    Governor,
    gov_init,
    gov_step,
    no_load_speed,
    sine_events,
)
from ehstune.sim.plant import PlantParams
from ehstune.sim.reference import reference_sine


@nb.njit(cache=False)
def _follow(amp, w, vmax, gain, ts, n, events, gp, use):  # type: ignore[no-untyped-def]
    """A sine tracked by a rate-limited follower θ̇ = clip(K·(θr − θ) + θ̇r, ±vmax) (its
    "valve command" the unclipped speed demand); RMS errors against θd of θ and of θr after
    the first period, and the final governor state."""
    th = 0.0
    om = 0.0
    u = 0.0
    gs = gov_init(gp)
    se = 0.0
    se_r = 0.0
    cnt = 0
    for k in range(n):
        t = k * ts
        rd = reference_sine(t, amp, w)
        r = rd
        if use:
            r, gs = gov_step(t, rd, th, om, u, events, gs, gp)
        u = gain * (r[0] - th) + r[1]
        v = min(max(u, -vmax), vmax)
        if t >= 2.0 * math.pi / w:
            se += (th - rd[0]) ** 2
            se_r += (r[0] - rd[0]) ** 2
            cnt += 1
        om = v
        th += ts * v
    return math.sqrt(se / cnt), math.sqrt(se_r / cnt), gs


AMP, W, TS = 1.0, 1.0, 1e-3
VALVE = (0.9 * AMP * W / 1.22, AMP * W / 1.22)  # valve_usage·u_max, u_max: speed units
N = int(20 * math.pi / W / TS)
VMAX = AMP * W / 1.22  # the paper case's flow ratio


def _run(gp: tuple[float, ...], use: bool) -> tuple[float, float, tuple[float, ...]]:
    return _follow(AMP, W, VMAX, 50.0, TS, N, sine_events(AMP, W, N * TS), gp, use)  # type: ignore[no-any-return]


def test_sine_events_rows() -> None:
    ev = sine_events(0.3, 10.0, 1.0)
    assert ev.shape[1] == 4 and ev[-1, 0] > 1.0  # the preview covers the horizon
    assert ev[0, 0] == 0.0 and ev[0, 1] == 0.0
    k = 3
    assert ev[k, 0] == pytest.approx((2 * k - 1) * math.pi / 20.0, rel=1e-15)
    assert ev[k, 1] == pytest.approx(k * math.pi / 10.0, rel=1e-15)
    assert abs(ev[k, 2]) < 1e-14 and ev[k, 3] == pytest.approx(-3.0, rel=1e-15)
    # t_start is a zero of θ̇d, t_c a maximum of |θ̇d|
    assert abs(reference_sine(ev[k, 0], 0.3, 10.0)[1]) < 1e-14
    assert abs(reference_sine(ev[k, 1], 0.3, 10.0)[2]) < 1e-13


def test_shaped_reference_beats_the_lagging_follower_by_the_kinematic_ratio() -> None:
    """With r̂ at the true limit the RMS error ratio is the kinematic 1.71 of issue 13; learnt
    from an unlimited start it is still ≥ 30 % below the lagging follower's."""
    lag = _run((UNLIMITED, 0.7, 0.0, 0.01, 1.0, 0.7, *VALVE), False)[0]
    known = _run((VMAX, 0.7, 0.0, 0.01, 1.0, 0.7, *VALVE), True)
    assert lag / known[0] == pytest.approx(1.71, abs=0.02)
    assert known[2][1] == VMAX and known[2][2] == VMAX  # nothing to learn: r̂ stays
    learnt = _run((UNLIMITED, 0.7, 0.02, 0.01, 1.0, 0.7, *VALVE), True)
    assert learnt[0] <= 0.7 * lag
    # r̂ of both directions ends within 3 % above the true limit
    assert VMAX <= learnt[2][1] <= 1.03 * VMAX and VMAX <= learnt[2][2] <= 1.03 * VMAX


def test_the_ramp_meets_the_sine_at_the_analytic_points() -> None:
    """θr is the ramp exactly on |t − t_c| < t₁ with r̂·t₁ = a·sin(w·t₁), θd elsewhere."""
    r_hat = 0.8
    gp = (r_hat, 0.7, 0.0, 10.0, 1.0, 0.7, *VALVE)  # huge tolerance: r̂ never lowered, up = 0
    ev = sine_events(AMP, W, 10.0)
    t1 = 1.0
    for _ in range(50):  # Newton on r̂·t − sin(t) = 0
        t1 -= (r_hat * t1 - math.sin(t1)) / (r_hat - math.cos(t1))
    gs = gov_init(gp)
    ts = 1e-3
    t_c = ev[2, 1]
    on = []
    u = 0.0
    for k in range(int(8.0 / ts)):
        t = k * ts
        rd = reference_sine(t, AMP, W)
        r, gs = gov_step(t, rd, rd[0], rd[1], u, ev, gs, gp)
        u = r[1]  # a perfect follower: the valve command is the speed demand
        if ev[2, 0] <= t < ev[3, 0] and r[0] != rd[0]:
            on.append(t)
            sg = math.copysign(1.0, ev[2, 3])
            assert r[0] == pytest.approx(ev[2, 2] + sg * r_hat * (t - t_c), abs=1e-12)
            assert r[1] == sg * r_hat and r[2] == 0.0 and r[3] == 0.0
    assert on[0] == pytest.approx(t_c - t1, abs=ts) and on[-1] == pytest.approx(t_c + t1, abs=ts)


def test_released_when_the_follower_keeps_up() -> None:
    """A follower fast enough for the reference: the governor never shapes."""
    gp = (UNLIMITED, 0.7, 0.05, 0.01, 1.0, 0.7, *VALVE)
    out = _follow(AMP, W, 2.0 * AMP * W, 50.0, TS, N, sine_events(AMP, W, N * TS), gp, True)
    assert out[1] == 0.0
    assert out[2][1] >= AMP * W and out[2][2] >= AMP * W


def _end_of_half_cycle(gs: tuple, ev: np.ndarray, k: int, gp: tuple) -> tuple:
    """The state just after half-cycle ``k`` of ``ev`` ends (learning applied) from ``gs``."""
    rd = reference_sine(ev[k + 1, 0], AMP, W)
    return gov_step(ev[k + 1, 0], rd, rd[0], rd[1], 0.0, ev, gs, gp)[1]


def test_a_first_limit_is_copied_to_the_other_direction() -> None:
    """From the unlimited start, the first half-cycle that learns a limit gives the other,
    still unlimited, direction the same estimate (a guess), so the next half-cycle is shaped
    already; the lagging follower then loses only the start's half-cycle."""
    ev = sine_events(AMP, W, 10.0)
    gp = (UNLIMITED, 1.0, 0.0, 0.01, 1.0, 0.7, *VALVE)
    gs = (0.0, UNLIMITED, UNLIMITED, 0.0, 0.8 * AMP * W, 0.2, 0.0, 0.0, 0.0)  # could not follow
    after = _end_of_half_cycle(gs, ev, 0, gp)  # half-cycle 0 runs in the + direction
    assert after[0] == 1.0 and after[1] == pytest.approx(0.8 * AMP * W, rel=1e-15)
    assert after[2] == after[1] and after[8] == -1.0  # r̂₋ is r̂₊'s guess
    # the follower: the first shaped half-cycle is the one after the first learnt one
    shaped = []
    g = gov_init(gp)
    th = om = u = 0.0
    for k in range(int(ev[4, 0] / TS)):
        t = k * TS
        rd = reference_sine(t, AMP, W)
        r, g = gov_step(t, rd, th, om, u, ev, g, gp)
        u = 50.0 * (r[0] - th) + r[1]
        om = min(max(u, -VMAX), VMAX)
        th += TS * om
        shaped.append(r[0] != rd[0])
    t = np.arange(len(shaped)) * TS
    on = np.asarray(shaped)
    assert not on[t < ev[1, 0]].any() and on[(t >= ev[1, 0]) & (t < ev[2, 0])].any()


def test_a_guess_with_spare_flow_releases_only_its_own_direction() -> None:
    """A copied estimate that its own half-cycle shows to be too low (spare valve flow) is
    released alone; spare flow on a learnt estimate releases both (the plant got faster)."""
    ev = sine_events(AMP, W, 10.0)
    gp = (UNLIMITED, 1.0, 0.0, 0.01, 1.0, 0.7, *VALVE)
    r = 0.8 * AMP * W
    spare = (1.0, r, r, 3.0, r, 0.0, 0.1 * r * 100.0, 100.0)  # half-cycle 1 (−), valve at 10 %
    guess = _end_of_half_cycle((*spare, -1.0), ev, 1, gp)
    assert guess[2] == UNLIMITED and guess[1] == r and guess[8] == 0.0
    learnt = _end_of_half_cycle((*spare, 0.0), ev, 1, gp)
    assert learnt[1] == UNLIMITED and learnt[2] == UNLIMITED


@nb.njit(cache=False)
def _follow_valve(amp, w, umax, t_sw, gain, ts, n, events, gp):  # type: ignore[no-untyped-def]
    """A follower whose speed is k·clip(u, ±umax), u = (K·(θr − θ) + θ̇r)/k, with the flow
    gain k stepping from 1 to 3 at ``t_sw``; returns the times at which θr ≠ θd."""
    th = 0.0
    om = 0.0
    uc = 0.0
    gs = gov_init(gp)
    shaped = np.zeros(n, dtype=np.bool_)
    for k in range(n):
        t = k * ts
        rd = reference_sine(t, amp, w)
        r, gs = gov_step(t, rd, th, om, uc, events, gs, gp)
        shaped[k] = r[0] != rd[0]
        kf = 1.0 if t < t_sw else 3.0
        uc = (gain * (r[0] - th) + r[1]) / kf
        om = kf * min(max(uc, -umax), umax)
        th += ts * om
    return shaped


def test_spare_valve_flow_releases_both_directions_within_a_half_cycle() -> None:
    """When the valve stops saturating on the ramp (the plant got faster), the governor
    releases both directions at the end of that half-cycle: nothing is shaped after it."""
    umax = VMAX
    gp = (VMAX, 0.7, 0.0, 0.01, 1.0, 0.7, 0.9 * umax, umax)
    ev = sine_events(AMP, W, N * TS)
    t_sw = ev[8, 1]  # at a peak-speed instant
    shaped = _follow_valve(AMP, W, umax, t_sw, 50.0, TS, N, ev, gp)
    t = np.arange(N) * TS
    assert shaped[t < t_sw].mean() > 0.3  # shapes while the valve limits
    assert not shaped[t >= ev[10, 0]].any()  # released after the switch's half-cycle


def test_config_row_and_no_load_speed() -> None:
    p = PlantParams()
    w_nl = 2.16e-8 * 10.0 * math.sqrt(0.5 * (100e5 - 3e5)) / 1.2e-4
    assert no_load_speed(p) == pytest.approx(w_nl, rel=1e-14)
    assert not Governor().on
    g = Governor(kind="rate", init_factor=0.7, tolerance_deg=0.5)
    row = g.row(p)
    assert row[0] == pytest.approx(0.7 * w_nl, rel=1e-14)
    assert row[3] == pytest.approx(math.radians(0.5), rel=1e-15)
    assert row[6] == 0.9 * p.u_max and row[7] == p.u_max
    assert Governor(kind="rate").row(p)[0] == UNLIMITED
    assert g.with_params({"up": 0.1}).up == 0.1
    for bad in ({"kind": "fast"}, {"down": 0.0}, {"floor": 1.0}, {"up": -0.1},
                {"tolerance_deg": 0.0}, {"init_factor": math.inf}, {"usage": 3.0},
                {"valve_usage": 0.0}):  # fmt: skip
        with pytest.raises(ValidationError):
            Governor.model_validate(bad)


BAD = {
    "unknown kind": ('[governor]\nkind = "pid"\n', "governor.kind"),
    "down zero": ('[governor]\nkind = "rate"\ndown = 0.0\n', "governor.down"),
    "floor one": ('[governor]\nkind = "rate"\nfloor = 1.0\n', "governor.floor"),
    "negative tolerance": ('[governor]\nkind = "rate"\ntolerance_deg = -1.0\n',
                           "governor.tolerance_deg"),
    "unknown key": ('[governor]\nkind = "rate"\ngain = 2.0\n', "governor.gain"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_governor_settings(case: str, tmp_path: Path) -> None:
    body, key = BAD[case]
    assert_bad_study_rejected(tmp_path, body, key)


def test_no_events_passes_the_reference_through() -> None:
    gp = (0.5, 0.7, 0.0, 0.01, 1.0, 0.7, *VALVE)
    rd = (0.1, 0.2, 0.3, 0.4)
    r, gs = gov_step(0.3, rd, 0.0, 0.0, 0.0, np.zeros((0, 4)), gov_init(gp), gp)
    assert r == rd and gs == gov_init(gp)


# --- the governor in the compiled loops --------------------------------------------------

from ehstune.controllers import get as _get  # noqa: E402
from ehstune.controllers import names as _names  # noqa: E402
from ehstune.sim import lawloops  # noqa: E402
from ehstune.sim.closedloop import record_closed_loop, record_columns, trace_metrics  # noqa: E402
from ehstune.sim.reference import SineReference  # noqa: E402
from ehstune.sim.scenarios import Uncertainty, sample_scenarios  # noqa: E402
from ehstune.sim.simulation import Simulation, run_batch  # noqa: E402

PAPER_CASE = sample_scenarios(Uncertainty(scenarios=0, paper_case=True), 0)
MILD = sample_scenarios(Uncertainty(scenarios=3, delta_f=[-0.2, 0.2]), 1)
SIM = Simulation(duration=1.0, t_skip=0.1)
REF = SineReference()
PLANT = PlantParams()


def _example(controller: str):  # type: ignore[no-untyped-def]
    spec = _get(controller)
    return spec.make_gains(dict(spec.example or spec.paper or {}))


def test_generated_loops_without_governor_have_it_compiled_out() -> None:
    spec = _get("stabc")
    src = lawloops.source(spec)
    assert "\nGOV = False " in src and "P0 = V0 + (GV.NGS + GV.NGP if GOV else 0)" in src
    assert "\nGOV = True " in lawloops.source(spec, flags=lawloops.LoopFlags(governor=True))


@pytest.mark.slow
@pytest.mark.parametrize("controller", sorted(_names()))
def test_governor_off_and_inactive_governor_are_bit_identical(controller: str) -> None:
    """kind = "off" is the loop without a governor; a governor compiled in that never shapes
    (unlimited start, tolerance never exceeded) passes θd through to the same bits."""
    g = _example(controller)
    base = run_batch(PLANT, [g], MILD, SIM, REF)
    off = run_batch(PLANT, [g], MILD, SIM, REF, governor=Governor())
    idle = run_batch(PLANT, [g], MILD, SIM, REF, governor=Governor(kind="rate", tolerance_deg=45))
    assert np.array_equal(base.metrics, off.metrics)
    assert np.array_equal(base.metrics, idle.metrics, equal_nan=True)
    assert base.metrics.tobytes() == idle.metrics.tobytes()
    # parameters of the kind tuned on the paper case (tight tolerance, quick learning) start
    # unlimited and never act where the valve has flow to spare (|δf| ≤ 0.2)
    tuned = Governor(kind="rate", down=0.9, up=0.01, tolerance_deg=0.02, usage=0.95)
    keen = run_batch(PLANT, [g], MILD, SIM, REF, governor=tuned)
    assert base.metrics.tobytes() == keen.metrics.tobytes()


def test_governor_acts_on_the_paper_case_and_the_recorder_agrees() -> None:
    """On the paper case (flow ratio 1.22) the governor lowers the RMS error of the example
    gains; the recorder, run with the same governor, reproduces the batch metrics and
    records θr (ramps: θ̇r constant and θ̈r = 0 where θr differs from θd)."""
    g = _example("stabc")
    sim = Simulation(duration=2.0, t_skip=0.1)
    gv = Governor(kind="rate", init_factor=0.7)
    off = run_batch(PLANT, [g], PAPER_CASE, sim, REF)
    on = run_batch(PLANT, [g], PAPER_CASE, sim, REF, governor=gv)
    assert on.metrics[0, 0, 0] < 0.95 * off.metrics[0, 0, 0]
    tr, div = record_closed_loop(PLANT, g, PAPER_CASE, 0, sim, REF, governor=gv)
    assert not div
    m = trace_metrics(tr, sim, PLANT.u_max)
    assert m["rms_error_deg"] == pytest.approx(on.metrics[0, 0, 0], rel=1e-12)
    assert m["chattering"] == pytest.approx(on.metrics[0, 0, 2], rel=1e-12)
    cols = {n: j for j, n in enumerate(record_columns("stabc"))}
    dec = run_batch(PLANT, [g], PAPER_CASE, sim, REF, record=[(0, 0)], decimation=5, governor=gv)
    th = dec.traces[0][:, 1]  # kernel.TRACE_CHANNELS "theta": the batch's own loop, bit for bit
    assert np.array_equal(th, tr[::5, cols["theta_true"]])
    shaped = tr[:, cols["theta_r"]] != tr[:, cols["theta_d"]]
    assert 0.05 < shaped.mean() < 0.9
    assert np.all(tr[shaped, cols["theta_r2"]] == 0.0)
    assert np.allclose(np.abs(tr[shaped, cols["theta_r1"]]), 0.7 * no_load_speed(PLANT), rtol=0.3)
    plain, _ = record_closed_loop(PLANT, g, PAPER_CASE, 0, sim, REF)
    for a, b in (("theta_r", "theta_d"), ("theta_r3", "theta_d3")):
        assert np.array_equal(plain[:, cols[a]], plain[:, cols[b]])


def test_governor_rows_per_gain_row() -> None:
    """One governor setting per gain row: the rows run their own governors."""
    g = _example("bsmc")
    a, b = Governor(kind="rate", init_factor=0.7), Governor(kind="rate", init_factor=0.8)
    both = run_batch(PLANT, [g, g], PAPER_CASE, SIM, REF, governor=[a, b])
    one = run_batch(PLANT, [g], PAPER_CASE, SIM, REF, governor=b)
    assert np.array_equal(both.metrics[1], one.metrics[0])
    assert not np.array_equal(both.metrics[0], both.metrics[1])
    with pytest.raises(ValueError, match="one governor kind"):
        run_batch(PLANT, [g, g], PAPER_CASE, SIM, REF, governor=[a, Governor()])


# --- export, runtime, C, verify ------------------------------------------------------------

import json  # noqa: E402
import shutil  # noqa: E402

GOV_STUDY = """
[study]
name = "govx"
seed = 1
[simulation]
duration = 1.2
t_skip = 0.1
[uncertainty]
scenarios = 2
paper_case = true
[governor]
kind = "rate"
init_factor = {init}
tolerance_deg = 0.1
"""
GOV_GAINS = {"c": 200.0, "k1": 200.0, "eta1": 80.0, "eta2": 2e5, "eta3": 2e7, "lambda": 1.5}


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed")
@pytest.mark.parametrize("init", [0.7, 0.0])
def test_export_runtime_c_and_verify_carry_the_governor(
    init: float, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The gains file carries the governor; the Python runtime and the generated C, fed the
    recorded measurements and θd, shape the reference themselves and give the recorder's
    commands bit for bit; ``verify`` passes. From a fixed start (0.7 × the no-load speed) and
    from the unlimited one, whose first learnt limit is copied to the other direction."""
    from ehstune.cli import main
    from ehstune.deploy.codegen import generate_sources
    from ehstune.deploy.gainsfile import load_gains_file
    from ehstune.deploy.native import NativeController
    from ehstune.deploy.runtime import Controller
    from ehstune.sim.kernel import R_STATE, R_U, R_UCMD

    (tmp_path / "study.toml").write_text(GOV_STUDY.format(init=init))
    (tmp_path / "g.json").write_text(json.dumps(GOV_GAINS))
    out = tmp_path / "export"
    args = ["export", "--gains", str(tmp_path / "g.json"), "--controller", "stabc"]
    assert main([*args, "--study", str(tmp_path / "study.toml"), "--out", str(out)]) == 0
    gf = load_gains_file(out)
    assert gf.governor is not None and gf.governor.kind == "rate"
    assert gf.governor.init_factor == init and gf.governor.tolerance_deg == 0.1
    sim = gf.simulation()
    tr, div = record_closed_loop(
        gf.plant, gf.law_gains(), sample_sc(), 0, sim, gf.evaluation.reference,
        governor=gf.governor,
    )  # fmt: skip
    assert not div
    cols = {n: j for j, n in enumerate(record_columns("stabc"))}
    shaped = tr[:, cols["theta_r"]] != tr[:, cols["theta_d"]]
    assert np.any(shaped)  # it shapes, from the start's next half-cycle on (the copied guess)
    t = np.arange(len(tr)) * sim.sample_time
    assert shaped[(t > math.pi / 20.0) & (t < 3.0 * math.pi / 20.0)].any()
    meas = tr[:, 1:9]
    py = Controller(gf).run(meas)
    assert np.array_equal(py[:, 0], tr[:, R_U]) and np.array_equal(py[:, 1], tr[:, R_UCMD])
    assert np.array_equal(py[:-1, 4], tr[1:, R_STATE])
    src = tmp_path / "src"
    src.mkdir()
    for name, text in generate_sources(gf).items():
        (src / name).write_text(text)
    c = NativeController(src, "stabc", tmp_path / "build").run(meas)
    assert np.array_equal(c, py)
    capsys.readouterr()
    assert main(["verify", str(out), "--samples", "8000"]) == 0
    text = capsys.readouterr().out
    assert "FAIL" not in text and "C code" in text and "Python runtime" in text


def sample_sc():  # type: ignore[no-untyped-def]
    """The export's scenario set (the study's: seed 1, 2 random scenarios + the paper case)."""
    return sample_scenarios(Uncertainty(scenarios=2, paper_case=True), 1)


# --- [search.governor]: tuned per trial, stored, exported ---------------------------------

TUNE_GOV = """
[study]
name = "tgov"
seed = 2
trials = 6
population = 3
controllers = ["stabc"]
[simulation]
duration = 0.7
t_skip = 0.05
[uncertainty]
scenarios = 0
paper_case = true
[stability]
constraint = "off"
[governor]
kind = "rate"
floor = 0.75
[search.governor]
init_factor = [0.5, 0.9]
tolerance_deg = [0.05, 0.5, "log"]
up = 0.02
"""


def test_search_governor_tunes_stores_and_exports(tmp_path: Path) -> None:
    """The trials suggest the governor's ranges (fixed ones keep their value), store them
    with the trial, and re-simulate to the stored metrics; an export of a trial carries its
    governor, whose metrics equal the trial's."""
    from ehstune.deploy.exportdir import export_from_results
    from ehstune.study import load_study
    from ehstune.tune.results import load_results
    from ehstune.tune.runner import TuneOptions, tune

    path = tmp_path / "tgov.toml"
    path.write_text(TUNE_GOV)
    st = load_study(path)
    assert set(st.governor_ranges()) == {"init_factor", "tolerance_deg", "up"}
    tune(st, TuneOptions(results_root=str(tmp_path / "res")), quiet=True)
    res = load_results(tmp_path / "res" / "tgov")
    tr = res.controller_trials("stabc")
    done = tr[tr["state"] == "COMPLETE"]
    assert len(done) == 6
    assert done["governor_init_factor"].between(0.5, 0.9).all()
    assert done["governor_init_factor"].nunique() >= 3  # suggested per trial
    assert done["governor_tolerance_deg"].between(0.05, 0.5).all()
    assert (done["governor_up"] == 0.02).all() and (done["governor_floor"] == 0.75).all()
    assert res.study.governor.kind == "rate"  # study.json round-trips the section
    row = done.sort_values("trial").iloc[-1]
    gv = Governor(kind="rate", floor=0.75).with_params(
        {k: float(row[f"governor_{k}"]) for k in ("init_factor", "tolerance_deg", "up")}
    )
    spec = _get("stabc")
    g = spec.make_gains({n: float(row[n]) for n in spec.gain_names}, res.study.options("stabc"))
    again = run_batch(st.plant, [g], res.scenarios, st.simulation, st.reference, governor=gv)
    assert again.metrics[0, 0, 0] == row["rms_error_deg"]
    summ = export_from_results(tmp_path / "res" / "tgov", "stabc", tmp_path / "exp",
                               pick=f"trial:{int(row['trial'])}")  # fmt: skip
    assert summ.gains_file.governor == gv
    assert summ.gains_file.objectives.values["rms_error_deg"] == row["rms_error_deg"]


SEARCH_BAD = {
    "unknown parameter": ('[governor]\nkind = "rate"\n[search.governor]\nspeed = [1, 2]\n',
                          "search.governor.speed"),
    "out of range": ('[governor]\nkind = "rate"\n[search.governor]\ndown = [0.5, 1.5]\n',
                     "search.governor.down"),
    "bad range": ('[governor]\nkind = "rate"\n[search.governor]\nup = [0.3, 0.1]\n',
                  "search.governor.up"),
    "governor off": ("[search.governor]\nup = [0.0, 0.1]\n", "search.governor"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(SEARCH_BAD))
def test_bad_search_governor(case: str) -> None:
    from ehstune.errors import ConfigError
    from ehstune.study import parse_study

    body, key = SEARCH_BAD[case]
    import tomllib

    data = tomllib.loads(f'[study]\nname = "bad"\ncontrollers = ["stabc"]\n{body}')
    with pytest.raises(ConfigError) as err:
        parse_study(data)
    assert key in str(err.value) and "\n" not in str(err.value)
