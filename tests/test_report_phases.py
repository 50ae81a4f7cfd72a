"""The report's per-phase table and the 0.05° claim per phase, on a small results directory of
real simulations (switches inside and after the window, a load step), and the claim sentence
of a paper's case that switches inside the window."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from synthetic_results import make_results_dir

from ehstune.report.build import build_report
from ehstune.report.phase_blocks import phase_blocks
from ehstune.report.phases import (
    TRACKING_TOL_DEG,
    PhaseCheck,
    PhaseReport,
    claim_sentence,
    phase_report,
)
from ehstune.report.render import write_report
from ehstune.sim.phases import PHASE_SLOTS

CONFIG = {
    "study": {"name": "phased", "seed": 4, "trials": 2, "controllers": ["stabc", "bsmc"]},
    "simulation": {"duration": 1.0, "sample_time": 1e-4},  # the paper's switch (5 s) is after T
    "uncertainty": {
        "scenarios": 0,
        "paper_case": True,
        "fixed": [
            {"friction": 10.0, "delta_f_before": 0.1, "delta_f_after": -0.1, "switch_time": 0.5},
            {"friction": 20.0, "delta_f_before": -0.2, "delta_f_after": 0.2, "switch_time": 9.0,
             "load_torque": 20.0, "load_time": 0.6},
        ],
    },
    "objectives": {"names": ["rms_error_deg", "chattering"]},
}  # fmt: skip


@pytest.fixture(scope="module")
def phased(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_results_dir(tmp_path_factory.mktemp("phased") / "phased", CONFIG)[0]


@pytest.mark.slow
def test_phase_table_and_claim_of_the_recommended_points(phased: Path, tmp_path: Path) -> None:
    rep = build_report(phased, worst=False)
    d = rep.data
    rs = d.resim
    assert rs is not None
    pr = phase_report(d)
    assert pr is not None and pr.names == PHASE_SLOTS  # a load step in the set: four phases
    assert pr.metrics == ("rms_error_deg", "max_error_deg", "chattering")
    assert len(pr.rows) == 2 * 4
    ip = next(i for i, s in enumerate(d.scenarios.source) if s == "paper")
    for r in pr.rows:
        pm = rs.phases[r.controller]
        j = pm.names.index(r.phase)
        has = pm.samples[:, j] > 0
        e = pm.values[has, j, 1]
        # the table's numbers are the aggregates (max) over the scenarios entering the phase
        assert r.scenarios == int(has.sum())
        assert r.values["max_error_deg"] == e.max()
        assert r.values["rms_error_deg"] == pm.values[has, j, 0].max()
        assert r.within == int(np.sum(e <= TRACKING_TOL_DEG))
        # the phases of a partition rebuild the whole window's worst error
    for c, pm in rs.phases.items():
        whole = rs.metrics[c][:, 1]
        for a, b in ((0, 1), (2, 3)):
            both = np.fmax(pm.values[:, a, 1], pm.values[:, b, 1])
            assert np.array_equal(both, whole), c
    # scenario counts: the switch at 9 s and the paper's at 5 s are after T; one load step
    by = {(r.controller, r.phase): r for r in pr.rows}
    assert by["stabc", "df_before"].scenarios == 3 and by["stabc", "df_after"].scenarios == 1
    assert by["stabc", "load_on"].scenarios == 1 and by["stabc", "load_off"].scenarios == 3
    # the paper's claim on the paper's case: only its +50 % phase lies inside the window
    assert [k.phase for k in pr.paper] == ["df_before"] and pr.paper_empty == ("df_after",)
    k = pr.paper[0]
    assert (k.t_start, k.t_end, k.delta_f) == (pytest.approx(0.1), 1.0, 0.5)
    case = next(k for k in rs.cases if k.key == "paper_case")
    for c in ("stabc", "bsmc"):
        assert k.max_error_deg[c] == rs.phases[c].values[ip, 0, 1]
        assert k.max_error_deg[c] == case.metrics[c]["max_error_deg"]
        assert (c in k.within) == (k.max_error_deg[c] <= TRACKING_TOL_DEG)
    sentence = next(v for v in rep.verdict if v.startswith("On the paper's case"))
    assert "by phase" not in sentence
    assert sentence.endswith("not simulated: after the δ_f switch (the boundary lies outside the "
                             "metric window).")  # fmt: skip
    # the blocks: a table of 2 × 4 rows, then the paper's case table of 1 + 1 rows
    blocks = phase_blocks(d)
    tables = [b for b in blocks if b.kind == "table"]
    assert len(tables) == 2 and len(tables[0].rows) == 8 and len(tables[1].rows) == 2
    assert tables[0].header[-1] == "max error ≤ 0.05°"
    row = next(r for r in tables[0].rows if r[0] == "BSMC" and r[1].startswith("load_on"))
    assert row[2] == "1" and row[-1] in ("0 / 1", "1 / 1")
    assert tables[1].rows[1] == ("df_after (after the δ_f switch)", "no samples", "—", "—", "—")
    md = write_report(phased, tmp_path / "out", worst=False)["report.md"].read_text("utf-8")
    assert "## Tracking by phase (δ_f switch, load step)" in md
    assert "| df_before (before the δ_f switch) | 0.1–1 s | +0.50 |" in md
    assert not math.isnan(by["bsmc", "df_after"].values["chattering"])


def test_claim_sentence_by_phase() -> None:
    """A paper's case with both Δf phases inside the window: one clause per phase, each
    verdict chosen by its own numbers."""
    checks = (
        PhaseCheck("df_before", 0.1, 5.0, 0.5, {"a": 0.3, "b": 0.04}),
        PhaseCheck("df_after", 5.0, 10.0, -0.5, {"a": 0.01, "b": 0.02}),
    )
    pr = PhaseReport(("df_before", "df_after"), ("rms_error_deg",), "max", (), checks, (), "x")
    s = claim_sentence(pr, {"a": 0.3, "b": 0.04})
    assert s == (
        "On the paper's case the max |error| is A 0.3°, B 0.04°: only B stays within 0.05°; "
        "by phase: before the δ_f switch (0.1–5 s, δ_f +0.50) A 0.3°, B 0.04°: only B stays "
        "within 0.05°; after the δ_f switch (5–10 s, δ_f -0.50) A 0.01°, B 0.02°: every "
        "recommended point stays within 0.05°."
    )
