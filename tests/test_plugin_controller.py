"""Adding a controller is one spec plus one registration: a pure P law defined here, in the
test module, goes through simulate → tune → report → export → verify without touching the
package (issue 11, item 2)."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numba as nb
import pytest

from ehstune import controller_names, registered
from ehstune.controllers import ControllerSpec, Gain, get
from ehstune.deploy.exportdir import export_from_results
from ehstune.deploy.verify import verify_export
from ehstune.report.render import write_report
from ehstune.sim.simulation import simulate_study
from ehstune.study import parse_study
from ehstune.tune.runner import TuneOptions, tune


@nb.njit(cache=True, inline="always")
def p_law(
    x: tuple[float, float, float, float],
    r: tuple[float, float, float, float],
    g: tuple[float, ...],
    z: tuple[()],
    p: tuple[float, ...],
) -> tuple[float, float, float, tuple[()]]:
    """u_cmd = −kp·(θ − θd); diagnostics e [rad] and 0; no state."""
    e = x[0] - r[0]
    return -g[0] * e, e, 0.0, z


def p_casadi(s: Mapping[str, Any], opts: Mapping[str, str]) -> tuple[Any, ...]:
    e = s["theta"] - s["theta_d"]
    return -s["kp"] * e, e, 0.0 * e, ()


SPEC = ControllerSpec(
    name="plaw",
    label="P",
    color="#8a2be2",
    description="pure proportional angle loop (test plug-in)",
    gains=(Gain("kp", "V/rad", (100.0, 3000.0, "log")),),
    row_names=("kp",),
    row=lambda g, o: (g["kp"],),
    law=p_law,
    casadi_law=p_casadi,
    example={"kp": 1000.0},
)

STUDY = {
    "study": {"name": "plug", "seed": 4, "trials": 6, "population": 6, "controllers": ["plaw"]},
    "simulation": {"duration": 0.3, "sample_time": 1e-4, "t_skip": 0.05},
    "uncertainty": {"scenarios": 3, "delta_f": [-0.2, 0.2]},
}


@pytest.fixture
def plug() -> Iterator[ControllerSpec]:
    with registered(SPEC) as spec:
        yield spec
    assert "plaw" not in controller_names()  # the registration was scoped


def test_throwaway_controller_end_to_end(plug: ControllerSpec, tmp_path: Path) -> None:
    assert "plaw" in controller_names() and get("plaw") is plug
    study = parse_study(STUDY)
    # simulate
    res = simulate_study(study, "plaw", plug.make_gains({"kp": 1000.0}))
    agg = res.aggregate()
    assert 0.0 < agg["rms_error_deg"] < 5.0 and not res.diverged.any()
    # tune: a few trials, no stability checks (the spec has none: simulation only)
    summary = tune(study, TuneOptions(results_root=str(tmp_path)), quiet=True)
    assert summary.counts["plaw"][0] == 6 and summary.counts["plaw"][1] > 0
    # report
    files = write_report(summary.results_dir)
    html = files["report.html"].read_text(encoding="utf-8")
    assert ">P<" in html or "P front" in html or "Recommended P" in html
    # export and verify, C code included
    out = tmp_path / "export"
    exp = export_from_results(summary.results_dir, "plaw", out)
    assert exp.gains_file.controller == "plaw" and exp.gains_file.stability.margins is None
    rep = verify_export(out, n_samples=2000)
    assert rep.ok, rep.to_text()
    names = [c.name for c in rep.checks]
    assert "Python runtime" in names and ("C code" in names or "compile" in names)
    assert next(c for c in rep.checks if c.name == "C code").status == "PASS"
