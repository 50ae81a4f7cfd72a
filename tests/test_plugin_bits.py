"""STABC and BSMC after the plug-in change: bit for bit what main computed before it.

``data/golden_main.json`` was computed on main (commit 4baf934, the uniform-row kernel) with
the script in its docstring's place: metrics of three gain sets per controller on six
scenarios (relative errors, the paper's switching case, two RK4 substeps), recorded traces
(SHA-256 of their bytes) and the recorder's columns.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from ehstune.controllers import make_gains
from ehstune.sim.closedloop import record_closed_loop, record_columns
from ehstune.sim.plant import PlantParams
from ehstune.sim.reference import SineReference
from ehstune.sim.scenarios import Uncertainty, sample_scenarios
from ehstune.sim.simulation import Simulation, run_batch

GOLDEN = json.loads((Path(__file__).parent / "data" / "golden_main.json").read_text())
PLANT, REF = PlantParams(), SineReference()
SCEN = sample_scenarios(
    Uncertainty(scenarios=5, paper_case=True, relative={"beta": 0.2, "kt": 0.1}), 3
)
SIM = Simulation(duration=1.0, t_skip=0.1, substeps=2)


def _sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


@pytest.mark.parametrize("controller", ["stabc", "bsmc"])
def test_batch_metrics_and_traces_equal_main(controller: str) -> None:
    assert SCEN.digest() == GOLDEN["scenario_digest"]
    want = GOLDEN["controllers"][controller]
    gains = [make_gains(controller, g["values"], g["options"]) for g in want["gains"]]
    res = run_batch(PLANT, gains, SCEN, SIM, REF, record=[(0, 0), (2, 1)], decimation=7)
    n_old = len(want["metrics_hex"][0][0])  # main's metrics; hf_power and travel came later
    got_hex = [[[float(v).hex() for v in row[:n_old]] for row in m] for m in res.metrics]
    assert got_hex == want["metrics_hex"]
    assert res.diverged.tolist() == want["diverged"]
    assert _sha(res.traces) == want["trace_sha256"]


@pytest.mark.parametrize("controller", ["stabc", "bsmc"])
def test_recorder_equals_main(controller: str) -> None:
    want = GOLDEN["controllers"][controller]
    cols = {n: j for j, n in enumerate(record_columns(controller))}
    for g, rec in zip(want["gains"], want["recorder"], strict=True):
        gains = make_gains(controller, g["values"], g["options"])
        tr, div = record_closed_loop(PLANT, gains, SCEN, len(SCEN) - 1, SIM, REF, 4000)
        assert (tr.shape[0], div) == (rec["n"], rec["diverged"])
        for name in ("u", "u_cmd", "theta"):
            assert _sha(tr[:, cols[name]]) == rec[name], name
        v = tr[:, cols["v"]] if "v" in cols else np.zeros(tr.shape[0])
        assert _sha(v) == rec["v"]
