"""The report: its data on a tiny real study, its edge cases, and its HTML in a real browser.

The results directories here are written by :func:`make_results`: real closed-loop
simulations (``run_batch``) of random gains over a 7-scenario set that contains the paper's
case, stored in the ``ehstune.tune.results`` layout. Feasibility is the outer-loop condition
η1 > δ0 (SPEC §6) plus "not diverged", so it can be switched off on purpose.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ehstune.cli import report as report_cmd
from ehstune.controllers import get, make_gains
from ehstune.report.build import build_report
from ehstune.report.render import fronts_table, write_report
from ehstune.report.verdict import times
from ehstune.sim.metrics import METRIC_NAMES, aggregate
from ehstune.sim.simulation import run_batch
from ehstune.study import parse_study
from ehstune.tune import pareto
from ehstune.tune.results import gain_columns, write_results

DURATION_S = 0.3
N_TRIALS = 24


def make_results(
    path: Path,
    controllers: tuple[str, ...] = ("bsmc", "stabc"),
    eta1_low: float = 30.0,
    n_running: int = 0,
) -> Path:
    """A results directory of real simulations; η1 ~ U(eta1_low, 300) rad/s², δ0 = 50."""
    study = parse_study(
        {
            "study": {
                "name": "tiny",
                "seed": 3,
                "trials": N_TRIALS,
                "controllers": list(controllers),
            },
            "simulation": {"duration": DURATION_S, "sample_time": 1e-4},
            "uncertainty": {"scenarios": 6, "paper_case": True},
        }
    )
    scen = study.scenario_set()
    delta0 = float(scen.friction.max())
    rng = np.random.default_rng(11)
    rows = []
    for c in controllers:
        values = [dict(get(c).paper or {})] if eta1_low <= 70.0 else []
        while len(values) < N_TRIALS:
            v = {}
            for k, r in study.ranges(c).items():
                lo, hi = (np.log(r.low), np.log(r.high)) if r.log else (r.low, r.high)
                u = rng.uniform(lo, hi)
                v[k] = r.low if r.fixed else float(np.exp(u) if r.log else u)
            v["eta1"] = float(rng.uniform(eta1_low, 300.0))
            values.append(v)
        gains = [make_gains(c, v) for v in values]
        b = run_batch(study.plant, gains, scen, study.simulation, study.reference)
        agg = aggregate(np.moveaxis(b.metrics, 2, 1), "max")
        for i, g in enumerate(gains):
            d = g.to_dict()
            n_div = int(b.diverged[i].sum())
            margin = (d["eta1"] - delta0) / delta0
            reason = [f"diverged in {n_div}/{len(scen)} scenarios"] if n_div else []
            reason += [f"outer constraint violated ({-margin:+.3g})"] if margin <= 0 else []
            running = i >= N_TRIALS - n_running
            row = {
                "controller": c,
                "trial": i,
                "state": "RUNNING" if running else "COMPLETE",
                "feasible": not running and n_div == 0 and margin > 0,
                "diverged": n_div > 0,
                "reason": "; ".join(reason),
                "is_paper": d["eta1"] == 70.0 and i == 0,
                "duration_s": 0.01,
            }
            row.update({k: d.get(k, math.nan) for k in gain_columns()})
            row.update(
                {m: math.nan if running else float(agg[i, j]) for j, m in enumerate(METRIC_NAMES)}
            )
            row["margin_outer"] = margin
            row["constraint_max"] = max(-margin, 1.0 if n_div else -1.0)
            rows.append(row)
    meta = {
        "name": study.name,
        "config": study.model_dump(mode="json", by_alias=True),
        "seed": 3,
        "scenario_digest": scen.digest(),
        "n_scenarios": len(scen),
        "bounds": {"delta0": delta0, "delta1": 0.0, "delta2": 1.6e7, "D2": 1.5e6},
        "controllers": list(controllers),
    }
    write_results(path, study, pd.DataFrame(rows), scen, meta)
    return path


@pytest.fixture(scope="module")
def tuned_report(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A tiny real study run by ``ehstune.tune.runner.tune`` (16 trials per controller)."""
    from ehstune.tune.runner import TuneOptions, tune

    study = parse_study(
        {
            "study": {
                "name": "tinytune",
                "seed": 2,
                "trials": 16,
                "population": 16,
                "controllers": ["stabc", "bsmc"],
            },
            "simulation": {"duration": 0.4, "sample_time": 1e-4},
            "uncertainty": {"scenarios": 5, "paper_case": True, "delta_f": [-0.3, 0.3]},
            "stability": {"constraint": "off"},
        }
    )
    root = tmp_path_factory.mktemp("tuned")
    summary = tune(study, TuneOptions(results_root=str(root)), quiet=True)
    return write_report(summary.results_dir)


def test_report_of_a_tuned_study(tuned_report: dict[str, Path]) -> None:
    d = build_report(tuned_report["report.html"].parent).data
    assert {c: r.counts["complete"] for c, r in d.controllers.items()} == {"stabc": 16, "bsmc": 16}
    assert all(r.recommended is not None for r in d.controllers.values())
    assert d.resim is not None
    for c, stored in d.resim.stored.items():  # the report re-simulates what tuning stored
        for m, v in stored.items():
            assert d.resim.recomputed[c][m] == pytest.approx(v, rel=1e-12), (c, m)
    assert {r.label for r in d.stability} == {"recommended", "paper gains"}
    assert all(r.enforced == () for r in d.stability)  # constraint = "off"


@pytest.fixture(scope="module")
def both(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_results(tmp_path_factory.mktemp("both") / "tiny")


@pytest.fixture(scope="module")
def both_report(both: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return write_report(both, tmp_path_factory.mktemp("both_out"))


def test_report_data_of_a_tiny_real_study(both: Path) -> None:
    rep = build_report(both)
    d = rep.data
    objs = d.objectives
    assert set(d.controllers) == {"stabc", "bsmc"}
    for r in d.controllers.values():
        feas = pareto.feasible_trials(r.trials, objs)
        assert 0 < len(r.front) <= len(feas)
        # no feasible trial dominates a front point; the recommended point is on the front
        assert not pareto.dominates(feas[objs].to_numpy(), r.front[objs].to_numpy()).any()
        assert r.recommended is not None
        assert int(r.recommended["trial"]) == pareto.recommend(r.trials, objs, d.study.report)
        assert 0.0 < rep.stats.hypervolume[r.controller] <= 1.1 ** len(objs)
    s_of_b, b_of_s = rep.stats.share("stabc", "bsmc"), rep.stats.share("bsmc", "stabc")
    assert 0.0 <= s_of_b <= 1.0 and 0.0 <= b_of_s <= 1.0
    # the re-simulation reproduces the stored aggregates of the recommended trials exactly
    rs = d.resim
    assert rs is not None
    for c in ("stabc", "bsmc"):
        for m in METRIC_NAMES:
            assert rs.recomputed[c][m] == pytest.approx(rs.stored[c][m], rel=1e-12)
        assert rs.metrics[c].shape == (len(d.scenarios), len(METRIC_NAMES))
    # one paired test per metric over all 7 scenarios; wins + losses + ties = n
    assert rep.stats.pairs == (("stabc", "bsmc"),)
    paired = rep.stats.paired[("stabc", "bsmc")]
    assert [t.metric for t in paired] == list(METRIC_NAMES)
    for t in paired:
        assert t.n + t.n_excluded == 7 and t.wins + t.losses + t.ties == t.n
    # traces: the paper's case is scenario 0 (source "paper"), 0.3 s at Ts = 0.1 ms, θd = 17°
    case = rs.cases[0]
    assert case.key == "paper_case" and case.scenario["source"] == "paper"
    tr = case.traces["stabc"]  # 3000 samples: drawn at full rate, every sample
    assert tr.full_rate and len(tr) == tr.n_samples == 3000
    assert tr.t[-1] == pytest.approx(0.2999, abs=1e-9)
    theta_d = tr.column("theta_d")[2]
    assert np.degrees(theta_d[-1]) == pytest.approx(17.0 * math.sin(2.999), rel=1e-9)
    assert case.metrics["stabc"]["rms_error_deg"] == pytest.approx(rs.metrics["stabc"][0, 0])


def test_verdict_states_the_computed_numbers(both: Path) -> None:
    rep = build_report(both)
    s = rep.stats
    s_of_b, b_of_s = s.share("stabc", "bsmc"), s.share("bsmc", "stabc")
    first = rep.verdict[0]
    assert f"dominates {100 * s_of_b:.0f} % of BSMC's" in first
    assert f"dominates {100 * b_of_s:.0f} % of STABC's" in first
    hs, hb = s.hypervolume["stabc"], s.hypervolume["bsmc"]
    if s_of_b > b_of_s and hs > hb:
        assert first.startswith("STABC's front is better")
    elif b_of_s > s_of_b and hb > hs:
        assert first.startswith("BSMC's front is better")
    else:
        assert first.startswith("Neither front")
    r = s.chatter_ratio[("stabc", "bsmc")]
    lower = "STABC" if r > 1 else "BSMC"
    assert any(
        f"{lower}'s chattering energy is {times(max(r, 1 / r))} lower" in v for v in rep.verdict
    )
    t = next(t for t in s.paired[("stabc", "bsmc")] if t.metric == "chattering")
    assert any(f"STABC lower in {t.wins}, higher in {t.losses}" in v for v in rep.verdict)


def test_written_files(both_report: dict[str, Path], both: Path) -> None:
    out = both_report["report.html"].parent
    for name in ("report.html", "report.md", "fronts.csv", "fronts.png", "fronts_parallel.png"):
        assert (out / name).is_file(), name
    for p in out.glob("*.png"):
        assert p.stat().st_size <= 300_000, p
    fr = pd.read_csv(out / "fronts.csv")
    d = build_report(both, resimulate=False).data
    assert len(fr) == sum(len(r.front) for r in d.controllers.values())
    assert fr.groupby("controller")["recommended"].sum().to_dict() == {"bsmc": 1, "stabc": 1}
    assert len(fronts_table(d)) == len(fr)
    md = (out / "report.md").read_text(encoding="utf-8")
    assert "## Verdict" in md and "![trials and fronts](fronts.png)" in md
    assert "Physical limit" in md and "Not computed (no `limit.json`" in md
    html = both_report["report.html"].read_text(encoding="utf-8")
    assert html.count("data:image/png;base64,") == len(list(out.glob("*.png")))


def test_no_feasible_trial_says_so(tmp_path: Path) -> None:
    res = make_results(tmp_path / "nofeas", eta1_low=1.0)
    df = pd.read_parquet(res / "trials.parquet")
    df["eta1"] = df["eta1"] * 0.0 + 10.0  # stored gains below δ0 = 50: every trial infeasible
    df["margin_outer"] = -0.8
    df["feasible"] = False
    df["reason"] = [
        "; ".join(
            filter(
                None, [r if r.startswith("diverged") else "", "outer constraint violated (+0.8)"]
            )
        )
        for r in df["reason"]
    ]
    df.to_parquet(res / "trials.parquet")
    w = write_report(res, tmp_path / "out")
    rep = build_report(res)
    d = rep.data
    assert d.resim is None and not rep.stats.paired
    assert (
        rep.verdict[0] == "Neither controller has a feasible trial, so no gains can be recommended."
    )
    assert (
        "the binding constraint is 'outer', violated in 24 of 24 completed trials" in rep.verdict[1]
    )
    for r in d.controllers.values():
        assert len(r.least_infeasible) == 5
        assert r.least_infeasible["diverged"].sum() <= int(r.counts["diverged"])
    md = w["report.md"].read_text(encoding="utf-8")
    assert "**STABC has no feasible trial**" in md and "Least-infeasible STABC trials" in md
    assert "response_paper_case.png" not in md


def test_single_controller_and_running_study(tmp_path: Path) -> None:
    res = make_results(tmp_path / "one", controllers=("stabc",), n_running=3)
    w = write_report(res, tmp_path / "out", formats=["md"])
    assert "report.html" not in w
    rep = build_report(res)
    d = rep.data
    assert "BSMC, STABC-AW, PIDF are not part of this study; no comparison with them." in d.notes
    assert any("STABC: 21 of 24 trials complete, 3 running" in n for n in d.notes)
    assert rep.verdict[0].startswith("Only STABC has feasible trials")
    assert not rep.stats.paired and not rep.stats.pairs
    assert rep.stats.dominance.shape == (1, 1)
    assert d.controllers["stabc"].counts["running"] == 3
    md = w["report.md"].read_text(encoding="utf-8")
    assert "Not available: it needs a recommended point of both controllers." in md


def test_limit_and_sensitivity_are_included_when_present(tmp_path: Path) -> None:
    res = make_results(tmp_path / "extras", controllers=("stabc",))
    scen = pd.read_parquet(res / "scenarios.parquet")
    paper = scen.iloc[0]  # the paper's case, found by its record (no index given)
    record = {
        k: float(paper[k])
        for k in ("leakage_scale", "friction", "delta_f_before", "delta_f_after", "switch_time")
    }
    limit = {
        "rms_error_deg": 0.02,
        "status": "Solve_Succeeded",
        "window": [0.1, DURATION_S],
        "scenario": record,
        "scenario_index": None,
        "grid": {"control_interval": 1e-3},
    }
    (res / "limit.json").write_text(json.dumps(limit), encoding="utf-8")
    pd.DataFrame(
        {
            "objective": ["rms_error_deg"] * 2,
            "factor": ["c", "eta2"],
            "S1": [0.6, 0.1],
            "ST": [0.7, 0.25],
        }
    ).to_csv(res / "sensitivity_stabc.csv", index=False)
    w = write_report(res, tmp_path / "out")
    rep = build_report(res)
    d = rep.data
    assert d.limit == limit and list(d.sensitivity) == ["stabc"]
    rms0 = float(d.resim.metrics["stabc"][0, 0])  # type: ignore[union-attr]
    assert any(f"on scenario 0: STABC {rms0 / 0.02:.3g}× the limit" in v for v in rep.verdict)
    assert any("Physical limit (Solve_Succeeded; ideal valve)" in v for v in rep.verdict)
    assert w["sensitivity_stabc"].is_file()
    md = w["report.md"].read_text(encoding="utf-8")
    assert "| rms_error_deg | eta2 | 0.1 | 0.25 |" in md and "Not computed" not in md
    assert f"| STABC | {rms0:.3g}° | {rms0 / 0.02:.3g} |" in md
    assert "| grid | control_interval = 0.001 |" in md
    # a limit over a shorter window is not compared with the full-run RMS
    # (and one with the valve in its plant says so)
    pm = {"valve_order": 2, "valve_included": True, "valve_bandwidth_hz": 150.0}
    pm |= {"valve_damping": 0.5, "load_included": False}
    short = {**limit, "window": [0.1, DURATION_S / 2], "scenario_index": 0, "plant_model": pm}
    (res / "limit.json").write_text(json.dumps(short), encoding="utf-8")
    rep2 = build_report(res)
    assert any("servo valve included: order 2, 150 Hz, ζ 0.5" in v for v in rep2.verdict)
    assert any(
        "no recommended point was simulated on the same scenario and window" in v
        for v in rep2.verdict
    )


def test_cli_report_prints_the_report_path(
    both: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = argparse.ArgumentParser()
    report_cmd.add_arguments(p)
    assert report_cmd.run(p.parse_args([str(both), "--out", str(tmp_path)])) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last == f"report: {tmp_path / 'report.html'}"
    from ehstune.errors import ConfigError

    with pytest.raises(ConfigError, match="--format"):
        report_cmd.run(p.parse_args([str(both), "--format", "pdf"]))


CHROMIUM = shutil.which("chromium")


@pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (.ci/run installs it)"
)
def test_report_in_headless_chromium(tuned_report: dict[str, Path], tmp_path: Path) -> None:
    page = tuned_report["report.html"].resolve().as_uri()
    base = [
        str(CHROMIUM),
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        f"--user-data-dir={tmp_path / 'profile'}",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        "--disable-quic",
        "--disable-default-apps",
        "--enable-logging=stderr",
        "--v=0",
    ]
    shot = tmp_path / "shot.png"
    r = subprocess.run(
        [*base, f"--screenshot={shot}", "--window-size=1280,2000", page],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert shot.stat().st_size > 20_000  # a rendered page, not a blank one
    dom = subprocess.run(
        [*base, "--virtual-time-budget=5000", "--dump-dom", page],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert dom.returncode == 0, dom.stderr[-2000:]
    n_png = len(list(tuned_report["report.html"].parent.glob("*.png")))
    # set by the report's inline check script after the load event
    assert f'data-images="{n_png}"' in dom.stdout
    assert 'data-images-ok="true"' in dom.stdout
    assert 'data-errors="0"' in dom.stdout
    assert "<h2>Verdict</h2>" in dom.stdout
    console = [ln for ln in dom.stderr.splitlines() if "CONSOLE" in ln]
    assert not console, console


def test_study_that_has_not_started_and_single_objective(tmp_path: Path) -> None:
    empty = make_results(tmp_path / "empty")
    pd.read_parquet(empty / "trials.parquet").iloc[0:0].to_parquet(empty / "trials.parquet")
    w = write_report(empty, tmp_path / "out_empty")
    rep = build_report(empty)
    assert "STABC has no stored trials yet." in rep.data.notes
    assert rep.verdict == (
        "Neither controller has a feasible trial, so no gains can be recommended.",
    )
    assert w["fronts"].is_file() and "parallel" not in w
    one = make_results(tmp_path / "one_objective")
    meta = json.loads((one / "study.json").read_text(encoding="utf-8"))
    meta["config"]["objectives"]["names"] = ["rms_error_deg"]
    (one / "study.json").write_text(json.dumps(meta), encoding="utf-8")
    d1 = build_report(one, resimulate=False).data
    for r in d1.controllers.values():  # a single objective: the front is the best trial(s)
        feas = pareto.feasible_trials(r.trials, ["rms_error_deg"])
        assert r.front["rms_error_deg"].tolist() == [feas["rms_error_deg"].min()] * len(r.front)
    assert write_report(one, tmp_path / "out_one")["fronts"].is_file()
