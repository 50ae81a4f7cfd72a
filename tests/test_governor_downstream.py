"""Stored trials of a governor study re-simulate behind their own governor (issue 13, item 4):
the report's re-simulation, ``simulate RESULTS --trial``, ``worst`` and ``sensitivity``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from ehstune.report.envelope import response_view
from ehstune.sim.metrics import METRIC_NAMES
from ehstune.tune.recommended import trial_gains, trial_governor, trial_row_governor

pytestmark = pytest.mark.slow

GOV_STUDY = """
[study]
name = "govds"
seed = 3
trials = 4
population = 2
controllers = ["stabc"]
[simulation]
duration = 0.7
t_skip = 0.05
[uncertainty]
scenarios = 1
paper_case = true
[stability]
constraint = "off"
[governor]
kind = "rate"
floor = 0.75
[search.governor]
init_factor = [0.5, 0.9]
tolerance_deg = [0.05, 0.5, "log"]
"""


@pytest.fixture(scope="module")
def gov_results(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    import tomllib

    from ehstune.study import parse_study
    from ehstune.tune.results import load_results
    from ehstune.tune.runner import TuneOptions, tune

    root = tmp_path_factory.mktemp("govds")
    st = parse_study(tomllib.loads(GOV_STUDY))
    tune(st, TuneOptions(results_root=str(root)), quiet=True)
    return load_results(root / "govds")


def _no_governor(res):  # type: ignore[no-untyped-def]
    return res.study.governor.model_copy(update={"kind": "off"})


def test_trial_governor_is_the_trials(gov_results) -> None:  # type: ignore[no-untyped-def]
    res = gov_results
    n, _ = trial_gains(res, "stabc")
    row = res.controller_trials("stabc").set_index("trial").loc[n]
    gov = trial_row_governor(res, "stabc", n)
    assert gov.on and gov.floor == 0.75
    assert gov.init_factor == row["governor_init_factor"]
    assert gov.tolerance_deg == row["governor_tolerance_deg"]
    assert trial_governor(res.study, row) == gov


def test_report_resimulation_equals_stored_and_draws_theta_r(gov_results) -> None:  # type: ignore[no-untyped-def]
    from ehstune.report.resim import resimulate, simulate_set

    res = gov_results
    n, g = trial_gains(res, "stabc")
    rows = res.controller_trials("stabc")
    row = rows[rows["trial"] == n].iloc[0]
    rs = resimulate(res, {"stabc": g}, {"stabc": row}, "rms_error_deg")
    for m in METRIC_NAMES:
        s, r = rs.stored["stabc"][m], rs.recomputed["stabc"][m]
        assert math.isclose(s, r, rel_tol=1e-12, abs_tol=1e-300), (m, s, r)
    # dropping the governor would change the numbers (so the check above can fail)
    plain, _ = simulate_set(res.study, g, res.scenarios, _no_governor(res))
    assert not np.allclose(plain[:, 0], rs.metrics["stabc"][:, 0], rtol=1e-6)
    for case in rs.cases:
        view = case.traces["stabc"]
        assert "theta_r" in view.channels
        _, _, thr = view.column("theta_r")
        _, _, thd = view.column("theta_d")
        assert np.max(np.abs(thr - thd)) > 1e-4  # the governor shaped the reference
        assert np.all(np.isfinite(thr))


def test_response_view_without_governor_has_no_theta_r(gov_results) -> None:  # type: ignore[no-untyped-def]
    from ehstune.sim.trace import study_trace

    res = gov_results
    _, g = trial_gains(res, "stabc")
    off = study_trace(res.study, g, res.scenarios, 0, _no_governor(res)).frame
    on = study_trace(res.study, g, res.scenarios, 0, trial_row_governor(res, "stabc", 0)).frame
    assert "theta_r" not in response_view(off, area=res.study.plant.A).channels
    assert "theta_r" in response_view(on, area=res.study.plant.A).channels


def test_simulate_trial_equals_stored_metrics(gov_results, capsys) -> None:  # type: ignore[no-untyped-def]
    import json

    from ehstune.cli import main

    res = gov_results
    rows = res.controller_trials("stabc")
    done = rows[(rows["state"] == "COMPLETE") & ~rows["diverged"].astype(bool)]
    row = done.sort_values("trial").iloc[-1]
    code = main(["simulate", str(res.path), "--trial", str(int(row["trial"])), "--json"])
    assert code == 0
    agg = json.loads(capsys.readouterr().out)["aggregate"]
    for m in METRIC_NAMES:
        assert math.isclose(agg[m], float(row[m]), rel_tol=1e-12), (m, agg[m], row[m])


def test_worst_and_sensitivity_run_behind_the_governor(  # type: ignore[no-untyped-def]
    gov_results, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import ehstune.analysis.sensitivity as sens_mod
    from ehstune.analysis.sensitivity import sobol_sensitivity
    from ehstune.analysis.worst import find_worst

    res = gov_results
    n, g = trial_gains(res, "stabc")
    gov = trial_row_governor(res, "stabc", n)
    kw = dict(popsize=2, maxiter=1, scenarios=res.scenarios)
    on = find_worst(res.study, "stabc", g, governor=gov, **kw)  # type: ignore[arg-type]
    off = find_worst(res.study, "stabc", g, governor=_no_governor(res), **kw)  # type: ignore[arg-type]
    assert math.isfinite(on.study_max) and on.study_max != off.study_max
    # the cached worst case records the governor, and a cache of another governor is stale
    from types import SimpleNamespace

    from ehstune.analysis.worst import worst_file
    from ehstune.report.robustness import read_worst

    assert on.to_record(n)["governor"] == gov.params() and "governor" not in off.to_dict()
    d = SimpleNamespace(path=tmp_path, objectives=[on.objective], study=res.study)
    (tmp_path / worst_file("stabc")).write_text(json.dumps(on.to_record(n)))
    assert read_worst(d, "stabc", n, g, gov).status == "ok"  # type: ignore[arg-type]
    other = gov.with_params({"tolerance_deg": gov.tolerance_deg * 2.0})
    stale = read_worst(d, "stabc", n, g, other)  # type: ignore[arg-type]
    assert stale.status == "stale" and "reference governor is not that of trial" in stale.note
    (tmp_path / worst_file("stabc")).write_text(json.dumps(off.to_record(n)))
    assert read_worst(d, "stabc", n, g, gov).status == "stale"  # type: ignore[arg-type]
    # The indices of this tiny study can coincide (diverged samples dominate them), so compare
    # the per-sample metrics the analysis simulated: behind the governor they differ.
    seen: list[np.ndarray] = []
    real = sens_mod.run_batch

    def spy(*args, **kwargs):  # type: ignore[no-untyped-def]
        out = real(*args, **kwargs)
        seen.append(out.metrics.copy())
        return out

    monkeypatch.setattr(sens_mod, "run_batch", spy)
    sobol_sensitivity(res.study, "stabc", g, n=8, governor=gov)
    sobol_sensitivity(res.study, "stabc", g, n=8, governor=_no_governor(res))
    assert len(seen) == 2 and not np.array_equal(seen[0], seen[1], equal_nan=True)


def test_report_on_the_governor_study(gov_results, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    from ehstune.cli import main

    out = tmp_path / "rep"
    assert (
        main(["report", str(gov_results.path), "--out", str(out), "--format", "md", "--no-worst"])
        == 0
    )
    text = (out / "report.md").read_text()
    assert "governor" in text.lower()
    assert "init_factor" in text


def test_limit_ratio_is_stated_with_and_without_the_governor(  # type: ignore[no-untyped-def]
    gov_results, tmp_path: Path
) -> None:
    """With a ``limit.json``, the report gives each governed point's ratio to the limit behind
    its governor and, for the same gains, with the governor off."""
    import shutil

    from ehstune.report.build import build_report
    from ehstune.report.resim import paper_case_index, simulate_set

    res = gov_results
    path = tmp_path / "govds"
    shutil.copytree(res.path, path)
    ip = paper_case_index(res.scenarios)
    assert ip is not None
    window = [res.study.simulation.t_skip, res.study.simulation.duration]
    lim = {"rms_error_deg": 0.3, "status": "Solve_Succeeded", "window": window,
           "scenario_index": ip}  # fmt: skip
    (path / "limit.json").write_text(json.dumps(lim))
    rep = build_report(path, worst=False)
    n, g = trial_gains(res, "stabc")
    on = simulate_set(res.study, g, res.scenarios, trial_row_governor(res, "stabc", n))[0]
    off = simulate_set(res.study, g, res.scenarios, _no_governor(res))[0]
    j = METRIC_NAMES.index("rms_error_deg")
    assert on[ip, j] != off[ip, j]
    want = (
        f"STABC {on[ip, j] / 0.3:.3g}× the limit "
        f"({off[ip, j] / 0.3:.3g}× with its reference governor off)"
    )
    assert any(want in v for v in rep.verdict), rep.verdict


OTHER_STUDY = """
[study]
name = "elsewhere"
seed = 5
[simulation]
duration = 0.5
t_skip = 0.05
[uncertainty]
scenarios = 2
delta_f = [0.3, 0.5]
"""


def test_simulate_a_stored_trial_on_another_study_with_and_without_its_governor(  # type: ignore[no-untyped-def]
    gov_results, tmp_path: Path, capsys
) -> None:
    """``simulate RESULTS --on STUDY.toml`` runs the trial's gains and governor with the other
    study's settings and scenarios; ``--no-governor`` the same gains on θd."""
    from ehstune.cli import main
    from ehstune.report.resim import simulate_set
    from ehstune.study import load_study

    res = gov_results
    other = tmp_path / "other.toml"
    other.write_text(OTHER_STUDY)
    st = load_study(other)
    n, g = trial_gains(res, "stabc")
    gov = trial_row_governor(res, "stabc", n)
    for extra, governor in (([], gov), (["--no-governor"], _no_governor(res))):
        assert main(["simulate", str(res.path), "--on", str(other), "--json", *extra]) == 0
        got = json.loads(capsys.readouterr().out)
        want = simulate_set(st, g, st.scenario_set(), governor)[0]
        rms = [s["rms_error_deg"] for s in got["scenarios"]]
        assert len(rms) == 2 and np.array_equal(rms, want[:, 0]), (extra, rms, want[:, 0])
    assert main(["simulate", str(res.path), "--on", str(other)]) == 0
    head = capsys.readouterr().out.splitlines()[0]
    assert f"stabc trial {n} (recommended), simulated on study elsewhere (2 scenario(s))" in head
    # --on belongs to a results directory
    assert main(["simulate", str(other), "--controller", "bsmc", "--on", str(other)]) == 2
    assert "--on" in capsys.readouterr().err
