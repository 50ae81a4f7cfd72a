"""The Python API alone produces a full report: tune → limit → sensitivity → worst → report.

Only names of ``ehstune.__all__`` are used; every file lands in the results directory through
the library's own writers (documented in docs/results-format.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

import ehstune

STUDY = {
    "study": {"name": "apionly", "seed": 4, "trials": 8, "population": 8},
    "simulation": {"duration": 0.3, "sample_time": 1e-4, "t_skip": 0.05},
    "uncertainty": {"scenarios": 3, "paper_case": True, "delta_f": [-0.3, 0.3]},
    "stability": {"constraint": "off"},
}


@pytest.mark.slow
def test_full_report_through_the_public_api(tmp_path: Path) -> None:
    study = ehstune.parse_study(STUDY)
    summary = ehstune.tune(study, ehstune.TuneOptions(results_root=str(tmp_path)), quiet=True)
    res_dir = summary.results_dir
    res = ehstune.load_results(res_dir)

    limit = ehstune.compute_limit(study, "paper", ehstune.LimitGrid(control_interval=2e-3))
    assert ehstune.write_limit(res_dir, limit, study.name) == res_dir / "limit.json"
    for c in study.study.controllers:
        trial, gains = ehstune.trial_gains(res, c)
        sens = ehstune.sobol_sensitivity(study, c, gains, n=8, seed=0)
        assert ehstune.write_sensitivity(res_dir, sens).name == f"sensitivity_{c}.csv"
        worst = ehstune.find_worst(study, c, gains, seed=0, popsize=2, maxiter=2,
                                   scenarios=res.scenarios)  # fmt: skip
        assert ehstune.write_worst(res_dir, worst, trial).name == f"worst_{c}.json"

    written = ehstune.write_report(res_dir)
    md = written["report.md"].read_text()
    assert "Not computed (no `limit.json`" not in md
    assert "Not computed (no `sensitivity_" not in md
    for c in study.study.controllers:
        assert f"sensitivity_{c}" in written
        w = json.loads((res_dir / f"worst_{c}.json").read_text())
        assert w["controller"] == c and isinstance(w["trial"], int)
        tab = pd.read_csv(res_dir / f"sensitivity_{c}.csv")
        assert list(tab.columns) == ["objective", "factor", "S1", "S1_conf", "ST", "ST_conf"]
    data = json.loads((res_dir / "limit.json").read_text())
    assert data["study"] == "apionly" and data["rms_error_deg"] is not None
    leftovers = [p.name for p in res_dir.iterdir() if p.name.startswith(".")]
    assert leftovers == []


def test_tune_stays_the_function_after_the_subpackage_is_imported() -> None:
    import ehstune.tune.results  # binds the subpackage to the attribute ehstune.tune
    from ehstune.tune import runner

    assert ehstune.tune is runner.tune and callable(ehstune.tune)
    from ehstune import tune

    assert tune is runner.tune
