"""The valid inputs every adversarial case starts from (built once per session, then copied).

Layout under the workspace root: ``study.toml`` (study ``adv``: 3 scenarios, 50 ms),
``gains.json`` (flat STABC gains), ``results/adv/`` (a results directory of real simulations,
:mod:`synthetic_results`) and ``export/stabc/`` (``ehstune export`` of its trial 0).

The full workspace (:func:`build_full_workspace`) holds ``full.toml``, a study with every
section (a multisine reference, the servo valve, sensors, a sampled delay, a load step, the
rate governor with ``[search.governor]``, two controllers), and ``results/advfull/``, the
directory that ``ehstune tune``, ``limit``, ``sensitivity`` and ``worst`` write for it: every
file of a results directory, made by the real commands in a few seconds.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from synthetic_results import MODERATE, make_results_dir

from ehstune.deploy.exportdir import export_from_results

from .harness import run_case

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


FULL_STUDY_TOML = """\
[study]
name = "advfull"
seed = 5
trials = 4
population = 2
controllers = ["stabc", "pidf"]
description = "adversarial suite: every section"

[simulation]
duration = 0.06
sample_time = 2e-4
t_skip = 0.01

[reference]
kind = "multisine"

[[reference.components]]
amplitude_deg = 10.0
frequency = 60.0

[[reference.components]]
amplitude_deg = 4.0
frequency = 150.0
phase_deg = 30.0

[plant]
valve_order = 2

[sensors]
encoder_resolution = 4.848e-5
speed = "difference"
speed_filter_hz = 1000.0
pressure_noise = 1e5

[uncertainty]
scenarios = 2
delta_f = [-0.3, 0.3]
valve_bandwidth = [150.0, 250.0]
valve_damping = [0.5, 0.9]
load_torque = [0.0, 50.0]
load_time = 0.03
delay_samples = [0, 1]

[[uncertainty.fixed]]
leakage_scale = 1.0
friction = 50.0
delta_f_before = 0.3
delta_f_after = -0.3
switch_time = 0.03
delay_samples = 1

[objectives]
names = ["rms_error_deg", "saturation"]

[stability]
constraint = "off"

[governor]
kind = "rate"
up = 0.01

[search.governor]
down = [0.5, 1.0]
tolerance_deg = [0.05, 0.5, "log"]

[report]
transfer = false
target_rms_deg = 1.0
target_samples = 16
max_saturation = 1.0
max_rail_reversal_hz = 1e5
"""

#: The full workspace's results directory (relative to its root).
FULL = "results/advfull"


def build_full_workspace(root: Path) -> Path:
    """``full.toml`` and every file of its results directory, by the real commands."""
    (root / "full.toml").write_text(FULL_STUDY_TOML, encoding="utf-8")
    steps = [
        ["tune", "full.toml", "--results", "results", "--quiet"],
        ["limit", "full.toml", "--results", "results"],
        ["sensitivity", FULL, "-n", "8"],
        ["worst", FULL, "--popsize", "1", "--maxiter", "1"],
    ]
    for argv in steps:
        res = run_case(argv, root, "ok", allow=("results",), timeout=900)
        assert not res.problems, f"{argv}: {res.describe()}"
    return root
