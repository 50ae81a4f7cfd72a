"""[objectives] untrackable: the tuning objective over the trackable scenarios only (issue 21)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from synthetic_results import MODERATE

from ehstune.analysis.flowbudget import counted, flow_ratios, objective_scenarios
from ehstune.analysis.stability import estimate_study_bounds
from ehstune.analysis.worst import find_worst
from ehstune.controllers import make_gains
from ehstune.deploy.exportdir import export_from_gains
from ehstune.deploy.gainsfile import load_gains_file
from ehstune.deploy.verify import verify_export
from ehstune.errors import EhstuneError
from ehstune.sim.metrics import METRIC_NAMES, aggregate
from ehstune.sim.simulation import run_batch
from ehstune.study import Study, parse_study
from ehstune.tune.evaluation import evaluate_batch
from ehstune.tune.runner import evaluation_digest


def make_study(untrackable: str | None = None, **unc: Any) -> Study:
    obj: dict[str, Any] = {"aggregate": "cvar:0.8"}
    if untrackable is not None:
        obj["untrackable"] = untrackable
    return parse_study(
        {
            "study": {"name": "untrack", "seed": 3, "controllers": ["bsmc"]},
            "simulation": {"duration": 0.2, "t_skip": 0.05},
            "uncertainty": {"scenarios": 8, "delta_f": [-0.3, 2.5], **unc},
            "objectives": obj,
        }
    )


def test_an_excluded_untrackable_scenario_leaves_the_objective_unchanged() -> None:
    study = make_study("exclude")
    scen = study.scenario_set()
    bad = flow_ratios(study, scen) > 1.0
    assert 0 < bad.sum() < len(scen)  # the box holds both kinds
    keep = counted(study, scen)
    assert keep is not None and (keep == ~bad).all()
    bounds = estimate_study_bounds(study)
    gains = [make_gains("bsmc", g) for g in MODERATE["bsmc"]]
    full = evaluate_batch(study, "bsmc", gains, scen, bounds)
    trackable = evaluate_batch(study, "bsmc", gains, scen.subset(np.flatnonzero(~bad)), bounds)
    # with the untrackable scenarios in the set or not, the same numbers to the bit
    for a, b in zip(full, trackable, strict=True):
        assert a.values == b.values and a.metrics == b.metrics
    # and they are the aggregate of a direct simulation over the trackable scenarios only
    res = run_batch(study.plant, gains, scen, study.simulation, study.reference)
    j = METRIC_NAMES.index("rms_error_deg")
    for i, ev in enumerate(full):
        assert ev.values[0] == aggregate(res.metrics[i, ~bad, j], "cvar:0.8")
    # included, the untrackable scenarios set the objective: it is several times larger
    inc = evaluate_batch(make_study(), "bsmc", gains, scen, bounds)
    for i, (a, b) in enumerate(zip(inc, full, strict=True)):
        assert a.values[0] == aggregate(res.metrics[i, :, j], "cvar:0.8")
        assert a.values[0] > 2.0 * b.values[0]


def test_off_is_the_old_evaluation_and_digest() -> None:
    for study in (make_study(), make_study("include")):
        assert counted(study, study.scenario_set()) is None  # no flow ratio computed
        scen = study.scenario_set()
        cfg = study.model_dump(mode="json", by_alias=True)
        for key in ("study", "report", "requirements", "validation", "adaptive"):
            cfg.pop(key, None)
        del cfg["objectives"]["untrackable"]  # what the digest hashed before the option
        cfg["scenario_digest"] = scen.digest()
        old = hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()
        assert evaluation_digest(study, scen) == old
    on = make_study("exclude")
    assert evaluation_digest(on, on.scenario_set()) != old  # storages are not shared
    rec = objective_scenarios(on, on.scenario_set())
    bad = np.flatnonzero(flow_ratios(on, on.scenario_set()) > 1.0).tolist()
    assert rec["excluded"] == bad and rec["counted"] == 8 - len(bad)


def test_no_trackable_scenario_is_a_clear_error() -> None:
    study = make_study("exclude", delta_f=[2.0, 2.5])
    with pytest.raises(EhstuneError, match="all 8 scenarios of the tuning set are untrackable"):
        counted(study, study.scenario_set())


def test_the_worst_case_search_finds_a_trackable_scenario() -> None:
    study = make_study("exclude")
    scen = study.scenario_set()
    g = make_gains("bsmc", MODERATE["bsmc"][0])
    free = find_worst(study, "bsmc", g, None, 1, 1, 2, True, scen)
    w = find_worst(study, "bsmc", g, None, 1, 1, 2, True, scen, exclude_untrackable=True)
    from ehstune.decide.valset import scenario_from_record

    assert flow_ratios(study, scenario_from_record(free.scenario))[0] > 1.0  # the box's worst
    assert flow_ratios(study, scenario_from_record(w.scenario))[0] <= 1.0
    assert 0.0 < w.value < free.value


def test_export_records_it_and_verify_re_aggregates_the_same(tmp_path: Path) -> None:
    study = make_study("exclude")
    flat = tmp_path / "gains.json"
    flat.write_text(json.dumps(MODERATE["bsmc"][0]))
    export_from_gains(flat, "bsmc", tmp_path / "out", study=study)
    gf = load_gains_file(tmp_path / "out" / "gains.json")
    assert gf.evaluation.untrackable == "exclude"
    (ev,) = evaluate_batch(study, "bsmc", [gf.law_gains()], study.scenario_set(),
                           estimate_study_bounds(study))  # fmt: skip
    assert gf.objectives.values["rms_error_deg"] == ev.metrics["rms_error_deg"]
    rep = verify_export(tmp_path / "out", n_samples=200)
    (obj,) = [c for c in rep.checks if c.name == "objectives"]
    assert obj.status == "PASS", obj.detail
    # off: no key in the file, so every earlier export keeps its checksum
    export_from_gains(flat, "bsmc", tmp_path / "off", study=make_study())
    assert "untrackable" not in (tmp_path / "off" / "gains.json").read_text()
