"""Margins of a point on one scenario (ehstune.decide.margins) against brute-force scans."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from ehstune.controllers import make_gains
from ehstune.decide.margins import MAX_FLOW_SCALE, ksection, margins
from ehstune.decide.valset import scenario_from_record
from ehstune.requirements import Requirements
from ehstune.sim.governor import Governor
from ehstune.sim.metrics import METRIC_NAMES
from ehstune.sim.plant import RELATIVE_FIELDS
from ehstune.sim.scenarios import EFFECT_NAMES, ScenarioSet
from ehstune.sim.simulation import run_batch
from ehstune.study import parse_study

STUDY = parse_study(
    {
        "study": {"name": "margins-test", "controllers": ["bsmc"]},
        "simulation": {"duration": 0.2, "t_skip": 0.05},
        "plant": {"valve_order": 2},
        "uncertainty": {"scenarios": 8},
    }
)
GAINS = make_gains("bsmc", {"c": 100.0, "k1": 100.0, "eta1": 80.0, "eta2": 1e6})
LIMITS = {"hf_power": 6.0, "rms_error_deg": 2.5}  # baseline: 3.84 V², 1.06°
REQ = Requirements(limits=LIMITS)
REC: dict[str, Any] = {
    "leakage_scale": 1.0, "friction": 20.0, "delta_f_before": 0.1, "delta_f_after": 0.1,
    "switch_time": None, "relative": {}, "valve_bandwidth": 150.0, "valve_damping": 0.7,
    "delay_samples": 0, "load_torque": 0.0, "load_time": 0.0,
}  # fmt: skip


def passes(scen: ScenarioSet, plant: Any = None) -> np.ndarray:
    b = run_batch(plant or STUDY.plant, [GAINS], scen, STUDY.simulation, STUDY.reference,
                  law=STUDY.plant)  # fmt: skip
    ok = ~b.diverged[0]
    for m, lim in LIMITS.items():
        ok &= b.metrics[0, :, METRIC_NAMES.index(m)] <= lim
    return ok


def rows(**cols: list[float]) -> ScenarioSet:
    n = len(next(iter(cols.values())))
    base = scenario_from_record(REC).subset(np.zeros(n, dtype=np.int64))
    for k, v in cols.items():
        if k == "kt":
            base.relative[:, RELATIVE_FIELDS.index("kt")] = np.array(v) - 1.0
        else:
            base.fx[:, EFFECT_NAMES.index(k)] = v
    return base


def first_fail(grid: np.ndarray, ok: np.ndarray) -> tuple[float, float]:
    """(last passing grid value before the first failure, first failing value)."""
    j = int(np.flatnonzero(~ok)[0])
    assert j > 0
    return float(grid[j - 1]), float(grid[j])


@pytest.fixture(scope="module")
def result() -> Any:
    return margins(STUDY, "bsmc", GAINS, Governor(), REC, REQ)


def test_delay_margin_is_the_count_before_the_first_failure(result: Any) -> None:
    ks = np.arange(0, 17)
    ok = passes(rows(delay_samples=list(ks.astype(float))))
    assert ok[0]
    want = int(np.flatnonzero(~ok)[0]) - 1
    assert result.delay_samples == want and 0 < want < 16
    assert result.limiting["delay_samples"] == "hf_power"


def test_flow_gain_margin_matches_a_scan(result: Any) -> None:
    grid = np.geomspace(1.0, MAX_FLOW_SCALE, 200)
    lo, hi = first_fail(grid, passes(rows(kt=list(grid))))
    assert lo - 1e-9 <= result.flow_gain_scale <= hi
    assert passes(rows(kt=[result.flow_gain_scale]))[0]


def test_valve_margins_match_a_scan(result: Any) -> None:
    grid = np.geomspace(150.0, 0.15, 200)  # downwards: the first failure from the top
    hi, lo = first_fail(grid, passes(rows(valve_bandwidth=list(grid))))
    assert lo <= result.valve_bandwidth_hz <= hi + 1e-9
    assert result.limiting["valve_bandwidth_hz"] == "rms_error_deg"
    grid = np.geomspace(0.7, 0.007, 200)
    hi, lo = first_fail(grid, passes(rows(valve_damping=list(grid))))
    assert lo <= result.valve_damping <= hi + 1e-9


def test_supply_margin_matches_a_scan(result: Any) -> None:
    p = STUDY.plant
    s_max = 1.0 - max(1.0001 * p.Pr, 1e5) / p.Ps
    grid = np.linspace(0.0, s_max, 60)
    one = scenario_from_record(REC)
    ok = np.array([passes(one, p.model_copy(update={"Ps": p.Ps * (1 - s)}))[0] for s in grid])
    if ok.all():
        assert "supply_drop_share" in result.at_cap
        assert result.supply_drop_share == pytest.approx(s_max)
    else:
        lo, hi = first_fail(grid, ok)
        assert lo - 1e-9 <= result.supply_drop_share <= hi


def test_a_point_failing_on_its_scenario_has_no_margins() -> None:
    tight = Requirements(limits={"hf_power": 1.0})
    m = margins(STUDY, "bsmc", GAINS, Governor(), json.dumps(REC), tight)
    assert not m.baseline_ok and m.baseline_failure == "hf_power"
    assert m.delay_samples is None and m.flow_gain_scale is None and m.simulated == 1
    assert json.loads(json.dumps(m.to_dict()))["baseline_ok"] is False


def test_ksection_finds_a_threshold() -> None:
    calls: list[int] = []

    def probe(ts: np.ndarray) -> list[str]:
        calls.append(len(ts))
        return ["x" if t > 0.3141 else "" for t in ts]

    t, capped, why = ksection(probe)
    assert not capped and why == "x" and 0.3141 - 9.0**-4 <= t <= 0.3141
    assert calls == [8, 8, 8, 8]
    assert ksection(lambda ts: [""] * len(ts)) == (1.0, True, "")
