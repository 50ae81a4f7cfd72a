"""The valid inputs every adversarial case starts from (built once per session, then copied).

Layout under the workspace root: ``study.toml`` (study ``adv``: 3 scenarios, 50 ms),
``gains.json`` (flat STABC gains), ``results/adv/`` (a results directory of real simulations,
:mod:`synthetic_results`) and ``export/stabc/`` (``ehstune export`` of its trial 0).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from synthetic_results import MODERATE, make_results_dir

from ehstune.deploy.exportdir import export_from_results

STUDY_TOML = """\
[study]
name = "adv"
seed = 3
trials = 4
population = 2
description = "adversarial suite"

[simulation]
duration = 0.05
sample_time = 1e-4
t_skip = 0.01

[uncertainty]
scenarios = 2
delta_f = [-0.3, 0.3]

[[uncertainty.fixed]]
leakage_scale = 1.0
friction = 50.0
delta_f_before = 0.3
delta_f_after = -0.3
switch_time = 0.02
"""

CONFIG: dict[str, Any] = {
    "study": {"name": "adv", "seed": 3, "trials": 4, "population": 2},
    "simulation": {"duration": 0.05, "sample_time": 1e-4, "t_skip": 0.01},
    "uncertainty": {
        "scenarios": 2,
        "delta_f": [-0.3, 0.3],
        "fixed": [
            {
                "leakage_scale": 1.0,
                "friction": 50.0,
                "delta_f_before": 0.3,
                "delta_f_after": -0.3,
                "switch_time": 0.02,
            }
        ],
    },
}


def build_workspace(root: Path) -> Path:
    (root / "study.toml").write_text(STUDY_TOML, encoding="utf-8")
    (root / "gains.json").write_text(json.dumps(MODERATE["stabc"][0]), encoding="utf-8")
    make_results_dir(root / "results" / "adv", CONFIG)
    export_from_results(root / "results" / "adv", "stabc", root / "export" / "stabc", "trial:0")
    return root
