"""Worst-case mining with differential evolution over the uncertainty box (0.3 s runs)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from synthetic_results import MODERATE, make_results_dir

import ehstune.analysis.worst as worst_mod
from ehstune.analysis.worst import append_fixed, find_worst
from ehstune.cli import main
from ehstune.controllers import make_gains
from ehstune.errors import ConfigError
from ehstune.sim.factors import factor_box
from ehstune.sim.simulation import run_batch
from ehstune.study import Study, load_study, parse_study

GAINS = make_gains("stabc", MODERATE["stabc"][0])


def make_study(**uncertainty: Any) -> Study:
    return parse_study(
        {
            "study": {"name": "worst-test", "seed": 4},
            "simulation": {"duration": 0.3},
            "uncertainty": {"scenarios": 16, "relative": {"beta": 0.2}, **uncertainty},
        }
    )


def study_values(study: Study) -> np.ndarray:
    res = run_batch(study.plant, [GAINS], study.scenario_set(), study.simulation, study.reference)
    return res.metrics[0][:, 0]


def test_the_search_alone_beats_every_scenario_of_the_set() -> None:
    # not seeded with the set's points: the global search must find worse on its own
    study = make_study()
    w = find_worst(study, "stabc", GAINS, seed=1, popsize=8, maxiter=15, include_study=False)
    assert w.source == "search"
    assert w.value >= study_values(study).max()
    assert w.value == pytest.approx(w.search_value)
    # the found point, simulated again, has the reported value
    again = run_batch(
        study.plant, [GAINS], factor_box(study.uncertainty).scenarios(
            np.array([[w.scenario["leakage_scale"], w.scenario["friction"],
                       w.scenario["delta_f_before"], w.scenario["relative"].get("beta", 0.0)]])
        ), study.simulation, study.reference,
    )  # fmt: skip
    assert again.metrics[0, 0, 0] == pytest.approx(w.value, rel=1e-12)
    assert w.history == sorted(w.history)  # greedy selection: the best never gets worse


def test_seeded_with_the_set_it_is_never_worse_than_a_corner() -> None:
    study = make_study(scenarios=4, corners=True)  # 16 corners of the 4-factor box
    w = find_worst(study, "stabc", GAINS, seed=0, popsize=4, maxiter=3)
    assert w.value >= study_values(study).max()


def test_an_out_of_box_scenario_of_the_set_is_reported_when_it_is_worse() -> None:
    # the paper case has δf = +0.5, outside this box of |δf| ≤ 0.1: nothing in the box is as bad
    study = make_study(delta_f=[-0.1, 0.1], paper_case=True, scenarios=4)
    w = find_worst(study, "stabc", GAINS, seed=0, popsize=5, maxiter=5)
    vals = study_values(study)
    assert w.source == f"study set #{int(np.argmax(vals))}"
    assert w.value == pytest.approx(vals.max()) and w.value > w.search_value
    assert w.scenario["delta_f_before"] == 0.5


def test_each_generation_is_one_batch(monkeypatch: pytest.MonkeyPatch) -> None:
    sizes: list[int] = []
    real = worst_mod.run_batch

    def counting(*args: Any, **kw: Any) -> Any:
        sizes.append(len(args[2]))
        return real(*args, **kw)

    monkeypatch.setattr(worst_mod, "run_batch", counting)
    study = make_study()
    w = find_worst(study, "stabc", GAINS, seed=0, popsize=6, maxiter=4, include_study=False)
    pop = 6 * 4  # popsize per factor × 4 free factors
    # the initial population, one call per generation, then the study's set once
    assert sizes == [pop] + [pop] * w.generations + [16]
    assert w.n_evaluations == sum(sizes)


def test_append_fixed_round_trips_and_restores_a_broken_file(tmp_path: Path) -> None:
    copy = tmp_path / "copy.toml"
    shutil.copy(Path(__file__).parents[1] / "studies" / "quickstart.toml", copy)
    entry = {"leakage_scale": 0.25, "friction": 1e-05, "delta_f_before": 0.4,
             "delta_f_after": 0.4, "relative": {"beta": -0.125}}  # fmt: skip
    study = append_fixed(copy, [entry], "found by a test")
    last = study.uncertainty.fixed[-1]
    assert (last.leakage_scale, last.friction, last.delta_f_before) == (0.25, 1e-05, 0.4)
    assert last.relative == {"beta": -0.125} and last.switch_time is None
    assert len(study.uncertainty.fixed) == len(load_study(copy).uncertainty.fixed) == 2
    text = copy.read_text(encoding="utf-8")
    with pytest.raises(ConfigError, match="friction"):
        append_fixed(copy, [{**entry, "friction": -1.0}])
    assert copy.read_text(encoding="utf-8") == text
    with pytest.raises(ConfigError, match="does not exist"):
        append_fixed(tmp_path / "missing.toml", [entry])


def test_cli_finds_appends_and_records(tmp_path: Path) -> None:
    path, _ = make_results_dir(
        tmp_path / "r",
        {
            "study": {"name": "r", "controllers": ["stabc"]},
            "simulation": {"duration": 0.2},
            "uncertainty": {"scenarios": 4},
        },
    )
    copy = tmp_path / "next.toml"
    copy.write_text(
        '[study]\nname = "next"\n[simulation]\nduration = 0.2\n[uncertainty]\nscenarios = 4\n',
        encoding="utf-8",
    )
    rc = main(["worst", str(path), "--append", str(copy), "--popsize", "5", "--maxiter", "4"])
    assert rc == 0
    d = json.loads((path / "worst_stabc.json").read_text(encoding="utf-8"))
    assert d["objective"] == "rms_error_deg" and d["source"] == "search"
    assert d["value"] >= d["study_max"]
    fixed = load_study(copy).uncertainty.fixed
    assert len(fixed) == 1
    assert fixed[0].delta_f_before == pytest.approx(d["scenario"]["delta_f_before"], rel=1e-15)
    assert main(["worst", str(path), "--objective", "nope"]) == 2
