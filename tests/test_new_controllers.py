"""STABC-AW (SPEC §3.6) and PIDF (SPEC §3.7) in the simulator, against the SPEC's claims."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ehstune.controllers import make_gains
from ehstune.sim.closedloop import record_closed_loop, record_columns
from ehstune.sim.plant import PlantParams
from ehstune.sim.reference import SineReference
from ehstune.sim.scenarios import PAPER_CASE, FixedScenario, Uncertainty, sample_scenarios
from ehstune.sim.simulation import Simulation, run_batch

PLANT, REF = PlantParams(), SineReference()
STABC = {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e5, "eta3": 1e7, "lambda": 1.0475}
#: Low-chattering super-twisting gains: η2 small, η3 large. They saturate on the paper's case.
WINDUP = {**STABC, "eta2": 1e4, "eta3": 1e8}


def _one(**kw: float) -> object:
    return sample_scenarios(Uncertainty(scenarios=0, fixed=[FixedScenario(**kw)]), 0)


def _col(controller: str, name: str) -> int:
    return record_columns(controller).index(name)


def test_stabc_aw_is_stabc_bit_for_bit_when_never_saturated() -> None:
    mild = _one(leakage_scale=1.0, friction=20.0, delta_f_before=0.2, delta_f_after=0.2)
    sim, ref = Simulation(duration=2.0, t_skip=0.0), SineReference(amplitude_deg=8.0)
    res = {
        c: run_batch(PLANT, [make_gains(c, STABC)], mild, sim, ref) for c in ("stabc", "stabc_aw")
    }
    assert res["stabc"].metrics[0, 0, 3] == 0.0  # never saturated (share of samples)
    assert res["stabc"].metrics.tobytes() == res["stabc_aw"].metrics.tobytes()
    tr = {c: record_closed_loop(PLANT, make_gains(c, STABC), mild, 0, sim, ref)[0] for c in res}
    assert tr["stabc"].tobytes() == tr["stabc_aw"].tobytes()  # every sample, the integrator too
    assert np.abs(tr["stabc"][:, _col("stabc", "v")]).max() > 1e4  # the integrator works


def test_stabc_aw_integrator_stays_bounded_where_stabc_winds_up() -> None:
    """The paper's case (±50 % Δf) with WINDUP gains: saturated 70 % of the time. The STABC's
    v runs away to |v| > 2e7 rad/s³ and the run diverges; the conditioned integrator stays
    below 5e6 rad/s³, about 3 D2 (D2 ≈ 1.5e6 rad/s³ is the perturbation it must cancel,
    SPEC §6), and the run completes."""
    paper = sample_scenarios(Uncertainty(scenarios=0, fixed=[PAPER_CASE]), 0)
    sim = Simulation(duration=10.0)
    out = {}
    for c in ("stabc", "stabc_aw"):
        tr, diverged = record_closed_loop(PLANT, make_gains(c, WINDUP), paper, 0, sim, REF)
        out[c] = (float(np.abs(tr[:, _col(c, "v")]).max()), diverged, tr)
    v_st, div_st, _ = out["stabc"]
    v_aw, div_aw, tr_aw = out["stabc_aw"]
    assert div_st and v_st > 2e7
    assert not div_aw and v_aw < 5e6
    sat = np.mean(np.abs(tr_aw[:, _col("stabc_aw", "u_cmd")]) > PLANT.u_max)
    assert sat > 0.5  # the case really is saturated most of the time


PIDF = {"kp": 2000.0, "ki": 1e5, "kd": 5.0, "kff": 1.0, "kpl": 2.0}


def test_pidf_conditional_integration_holds_while_saturated_into_the_limit() -> None:
    paper = sample_scenarios(Uncertainty(scenarios=0, fixed=[PAPER_CASE]), 0)
    sim = Simulation(duration=10.0)
    tr, diverged = record_closed_loop(PLANT, make_gains("pidf", PIDF), paper, 0, sim, REF)
    assert not diverged
    cols = record_columns("pidf")
    z, uc = tr[:, cols.index("z")], tr[:, cols.index("u_cmd")]
    e = tr[:, cols.index("theta")] - tr[:, cols.index("theta_d")]
    z_next, e, uc, z = z[1:], e[:-1], uc[:-1], z[:-1]
    into = (np.abs(uc) > PLANT.u_max) & (np.sign(-PIDF["ki"] * e) == np.sign(uc))
    assert into.sum() > 1000  # the paper's case drives it into the limit often
    np.testing.assert_array_equal(z_next[into], z[into])  # held exactly
    np.testing.assert_array_equal(z_next[~into], z[~into] + e[~into] * sim.sample_time)
    # saturated but integrating out of the limit: the integrator does move there
    out_of = (np.abs(uc) > PLANT.u_max) & ~into & (e != 0.0)
    assert out_of.sum() > 0 and np.all(z_next[out_of] != z[out_of])


def test_pidf_feed_forward_alone_tracks_a_slow_sine() -> None:
    """kp = ki = kd = kpl = 0, kff = 1 on the nominal plant (no leakage, friction or Δf):
    u = A·θ̇d/K_q supplies the flow the reference needs at mid pressure. What is left is the
    flow that compresses the oil to the load pressure and the pressure drop's departure from
    (Ps − Pr)/2, a phase error that grows with the frequency: at 0.5 rad/s the error stays
    below 0.05° (0.3 % of the 17° amplitude; measured 0.035°)."""
    nominal = _one(leakage_scale=0.0, friction=0.0, delta_f_before=0.0, delta_f_after=0.0)
    ff = make_gains("pidf", {"kp": 0.0, "ki": 0.0, "kd": 0.0, "kff": 1.0, "kpl": 0.0})
    slow = SineReference(amplitude_deg=17.0, frequency=0.5)
    m = run_batch(PLANT, [ff], nominal, Simulation(duration=10.0), slow).metrics[0, 0]
    assert m[1] < 0.05 and m[3] == 0.0  # max |e| [deg], never saturated
    # and it is the feed-forward that tracks: without it the angle does not move
    none = make_gains("pidf", {"kp": 0.0, "ki": 0.0, "kd": 0.0, "kff": 0.0, "kpl": 0.0})
    m0 = run_batch(PLANT, [none], nominal, Simulation(duration=10.0), slow).metrics[0, 0]
    assert m0[1] == pytest.approx(17.0, rel=0.01)
    assert math.isfinite(m[0])
