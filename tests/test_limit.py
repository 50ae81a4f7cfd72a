"""The physical limit (CasADi optimal control) on short horizons: 0.3 s, cost from 0.1 s."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from synthetic_results import MODERATE

from ehstune.analysis.flowbudget import flow_demand, pick_scenario
from ehstune.analysis.limit import LimitGrid, LimitResult, compute_limit, solve_limit
from ehstune.cli import main
from ehstune.controllers import get, make_gains
from ehstune.sim.simulation import run_batch
from ehstune.study import Study, parse_study

T_END = 0.3  # s: 200 ms of cost window after t_skip = 0.1 s, 300 control intervals

#: The paper's +50 % Δf phase (switch after the horizon) and a mild case.
PAPER_PHASE = {"leakage_scale": 1.0, "friction": 50.0, "delta_f_before": 0.5, "delta_f_after": -0.5,
               "switch_time": 5.0}  # fmt: skip
MILD = {"leakage_scale": 1.0, "friction": 20.0, "delta_f_before": 0.1, "delta_f_after": 0.1}
CALM = {"leakage_scale": 0.0, "friction": 0.0, "delta_f_before": 0.0, "delta_f_after": 0.0}


def make_study(*fixed: dict[str, Any], u_max: float = 10.0) -> Study:
    return parse_study(
        {
            "study": {"name": "limit-test"},
            "simulation": {"duration": T_END, "t_skip": 0.1},
            "plant": {"u_max": u_max},
            "uncertainty": {"scenarios": 0, "fixed": list(fixed)},
        }
    )


@pytest.fixture(scope="module")
def paper_phase() -> tuple[Study, LimitResult]:
    study = make_study(PAPER_PHASE, MILD)
    return study, compute_limit(study, "0", check_grid=True)


@pytest.fixture(scope="module")
def mild() -> tuple[Study, LimitResult]:
    study = make_study(PAPER_PHASE, MILD)
    return study, compute_limit(study, "1", check_grid=True)


def test_unlimited_valve_and_no_perturbation_give_a_bound_near_zero() -> None:
    study = make_study(CALM, u_max=1000.0)
    res = compute_limit(study)
    assert res.success, res.status
    # the 1 ms command hold alone costs ~1e-5°; any flow shortfall would cost ≥ 1e-2°
    assert res.rms_error_deg < 1e-3


def test_a_too_small_valve_gives_a_clearly_positive_bound() -> None:
    study = make_study(CALM, u_max=2.0)
    res = compute_limit(study)
    assert res.success, res.status
    # 2 V passes ~1/4 of the peak displacement flow (ratio ≈ 4): degrees of lag, not hundredths
    assert res.extra["flow_demand"]["ratio"] > 3.5
    assert res.rms_error_deg > 1.0


def test_paper_phase_is_flow_limited(paper_phase: tuple[Study, LimitResult]) -> None:
    _, res = paper_phase
    assert res.success, res.status
    assert res.extra["flow_demand"]["ratio"] > 1.2  # needs 22 % more flow than ±10 V passes
    assert res.rms_error_deg > 0.05  # clearly above zero (measured 0.077°)
    assert res.window == (0.1, T_END)
    assert res.horizon == (0.0, T_END)


def test_refining_the_grid_changes_the_bound_by_less_than_5_percent(
    paper_phase: tuple[Study, LimitResult],
) -> None:
    _, res = paper_phase
    check = res.extra["grid_check"]
    assert check["status"] == "Solve_Succeeded"
    assert check["control_interval_s"] == pytest.approx(5e-4)
    assert check["relative_change"] < 0.05  # issue's criterion (measured ~1e-4)


def test_replaying_the_optimal_command_on_the_exact_plant_reproduces_the_bound(
    paper_phase: tuple[Study, LimitResult],
) -> None:
    # the exact (sgn friction, unsmoothed orifice, clamped) plant at Ts = 0.1 ms, open loop:
    # an achievable error, so ≥ the limit, and within 2 % if the smoothing does not matter
    _, res = paper_phase
    rep = res.extra["replay_rms_error_deg"]
    assert rep == pytest.approx(res.rms_error_deg, rel=0.02)


def test_a_mild_case_has_a_bound_at_the_resolution_floor(mild: tuple[Study, LimitResult]) -> None:
    _, res = mild
    assert res.success, res.status
    assert res.extra["flow_demand"]["ratio"] < 1.0  # the valve passes the peak flow
    # zero to the transcription's resolution (the 1 ms hold costs ~1e-5°), on both grids
    assert res.rms_error_deg < 1e-4
    assert res.extra["grid_check"]["absolute_change_deg"] < 1e-4


@pytest.mark.parametrize("which", ["paper_phase", "mild"])
def test_no_simulated_controller_beats_the_bound(
    which: str, request: pytest.FixtureRequest
) -> None:
    study, res = request.getfixturevalue(which)
    i = res.scenario_index
    for c in ("stabc", "bsmc"):
        gains = [make_gains(c, v) for v in [get(c).paper or {}, *MODERATE[c]]]
        b = run_batch(study.plant, gains, study.scenario_set(), study.simulation, study.reference)
        rms = b.metrics[:, i, 0]
        assert np.all(np.isfinite(rms))
        assert np.all(res.rms_error_deg <= rms), (c, res.rms_error_deg, rms)


def test_flow_demand_by_hand() -> None:
    study = make_study(PAPER_PHASE, MILD, CALM)
    p, ref, scen = study.plant, study.reference, study.scenario_set()
    w_p = math.radians(17.0) * 10.0  # rad/s, peak reference speed
    pl = (40.0 * w_p + 0.327 * 50.0) / 1.2e-4  # Pa: viscous + Coulomb load at peak speed
    p2 = 0.5 * (p.Ps + p.Pr) - pl / 2
    q_li = p.c1 * pl**2 + p.c2 * p2 + p.c3
    demand = 1.5 * 1.2e-4 * w_p + q_li
    cap = 2.16e-8 * 10.0 * math.sqrt(p.Ps - 0.5 * (p.Ps + p.Pr) - pl / 2)
    fd = flow_demand(p, ref, scen, 0)
    assert fd["demand_m3_s"] == pytest.approx(demand, rel=1e-12)
    assert fd["capacity_m3_s"] == pytest.approx(cap, rel=1e-12)
    assert fd["ratio"] == pytest.approx(1.2177, abs=1e-4)
    assert flow_demand(p, ref, scen, 2)["ratio"] < 1.0  # δf = 0: the valve suffices
    assert pick_scenario(p, ref, scen) == 0


def test_grid_must_divide_the_horizon() -> None:
    study = make_study(CALM)
    scen = study.scenario_set()
    from ehstune.errors import ConfigError

    with pytest.raises(ConfigError, match="multiple"):
        solve_limit(study.plant, study.reference, scen, 0.1, 0.2505, LimitGrid())


def test_cli_writes_limit_json_into_the_results_dir(tmp_path: Path) -> None:
    study_file = tmp_path / "s.toml"
    study_file.write_text(
        '[study]\nname = "lim"\n[simulation]\nduration = 0.2\n'
        "[uncertainty]\nscenarios = 0\npaper_case = true\n",
        encoding="utf-8",
    )
    (tmp_path / "res" / "lim").mkdir(parents=True)
    rc = main([
        "limit", str(study_file), "--scenario", "paper", "--results", str(tmp_path / "res"),
    ])  # fmt: skip
    assert rc == 0
    d = json.loads((tmp_path / "res" / "lim" / "limit.json").read_text(encoding="utf-8"))
    assert {"rms_error_deg", "scenario", "status", "solve_s", "grid", "horizon"} <= set(d)
    assert d["horizon"] == [0.0, 0.2] and d["window"] == [0.1, 0.2]
    assert d["scenario"]["delta_f_before"] == 0.5 and d["scenario_index"] == 0
    assert d["status"] == "Solve_Succeeded" and d["rms_error_deg"] > 0.01
    assert d["grid"]["n_intervals"] == 200


def test_cli_rejects_a_bad_scenario_index(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    study_file = tmp_path / "s.toml"
    study_file.write_text('[study]\nname = "lim"\n[uncertainty]\nscenarios = 2\n', encoding="utf-8")
    assert main(["limit", str(study_file), "--scenario", "7"]) == 2
    assert "--scenario" in capsys.readouterr().err


def test_relative_errors_reach_the_optimal_control_problem() -> None:
    # kt −10 %: the valve passes 10 % less, so the flow ratio grows by exactly 1/0.9; the replay
    # (which builds the true plant with the kernel's own code) agrees with the bound only if
    # the optimal-control problem used the same true plant
    base = {**PAPER_PHASE}
    study = make_study(base, {**base, "relative": {"kt": -0.1, "beta": 0.2}})
    scen = study.scenario_set()
    r0 = flow_demand(study.plant, study.reference, scen, 0)["ratio"]
    r1 = flow_demand(study.plant, study.reference, scen, 1)["ratio"]
    assert r1 == pytest.approx(r0 / 0.9, rel=1e-12)
    res = compute_limit(study, "1", t_end=0.2)
    assert res.scenario["relative"] == {"beta": 0.2, "kt": -0.1}
    assert res.extra["replay_rms_error_deg"] == pytest.approx(res.rms_error_deg, rel=0.02)


@pytest.mark.parametrize(("extra", "count"), [([], "1e+301"), (["--t-end", "0.2"], "2e+299")])
def test_cli_names_the_control_interval_when_it_is_too_short(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], count: str
) -> None:
    """Too many intervals over the horizon is the interval's doing whether or not --t-end was
    given: the message names --control-interval (it named --t-end)."""
    study_file = tmp_path / "s.toml"
    study_file.write_text('[study]\nname = "lim"\n[uncertainty]\nscenarios = 2\n', encoding="utf-8")
    assert main(["limit", str(study_file), "--control-interval", "1e-300", *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ehstune limit: error: --control-interval: 1e-300 s gives ")
    assert f"{count} intervals" in err and "max 200000" in err and "\n" not in err
