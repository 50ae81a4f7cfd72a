"""A small results directory in the ``ehstune.tune.results`` layout, built from real simulations.

Each trial row holds one given gain set and its metrics aggregated over the study's scenario set
(computed by ``run_batch``). Every trial is COMPLETE and feasible, so ``pareto.recommend``
chooses among them exactly as it does for a tuned study.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ehstune.controllers import make_gains
from ehstune.sim.metrics import METRIC_NAMES, aggregate
from ehstune.sim.simulation import run_batch
from ehstune.study import Study, parse_study
from ehstune.tune.results import gain_columns, write_results

#: Moderate gains of every built-in controller: they track the mild cases to well under 0.05°.
MODERATE: dict[str, list[dict[str, float]]] = {
    "stabc": [
        {"c": 100.0, "k1": 100.0, "eta1": 80.0, "eta2": 1e5, "eta3": 1e7, "lambda": 1.0},
        {"c": 60.0, "k1": 150.0, "eta1": 60.0, "eta2": 2e5, "eta3": 4e6, "lambda": 2.0},
    ],
    "bsmc": [
        {"c": 100.0, "k1": 100.0, "eta1": 80.0, "eta2": 1e6},
        {"c": 50.0, "k1": 45.0, "eta1": 150.0, "eta2": 1.3e6},
    ],
    "stabc_aw": [
        {"c": 100.0, "k1": 100.0, "eta1": 80.0, "eta2": 1e5, "eta3": 1e7, "lambda": 1.0},
        {"c": 60.0, "k1": 150.0, "eta1": 60.0, "eta2": 2e5, "eta3": 4e6, "lambda": 2.0},
    ],
    "pidf": [
        {"kp": 3000.0, "ki": 3e4, "kd": 5.0, "kff": 1.0, "kpl": 5.0},
        {"kp": 1000.0, "ki": 1e4, "kd": 1.0, "kff": 0.9, "kpl": 0.0},
    ],
}


def make_results_dir(path: Path, config: dict[str, Any]) -> tuple[Path, Study]:
    """Write ``study.json``, ``trials.parquet`` and ``scenarios.parquet`` for ``config``."""
    study = parse_study(config)
    scen = study.scenario_set()
    rows = []
    for c in study.study.controllers:
        gains = [make_gains(c, v, study.options(c)) for v in MODERATE[c]]
        b = run_batch(study.plant, gains, scen, study.simulation, study.reference)
        agg = aggregate(np.moveaxis(b.metrics, 2, 1), study.objectives.aggregate)
        for i, g in enumerate(gains):
            d = g.to_dict()
            row: dict[str, Any] = {
                "controller": c,
                "trial": i,
                "state": "COMPLETE",
                "feasible": not bool(b.diverged[i].any()),
                "diverged": bool(b.diverged[i].any()),
                "reason": "",
                "is_paper": False,
                "duration_s": 0.01,
            }
            row.update({k: d.get(k, math.nan) for k in gain_columns()})
            row.update({m: float(agg[i, j]) for j, m in enumerate(METRIC_NAMES)})
            rows.append(row)
    meta = {
        "name": study.name,
        "config": study.model_dump(mode="json", by_alias=True),
        "seed": study.study.seed,
        "scenario_digest": scen.digest(),
        "n_scenarios": len(scen),
        "controllers": list(study.study.controllers),
    }
    write_results(path, study, pd.DataFrame(rows), scen, meta)
    return path, study
