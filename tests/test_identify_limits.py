"""The valve's stops and slew-rate limit (SPEC §10) estimated by ``identify`` (issue 22
item 7): recovered with intervals when the logs reach them, reported as not identifiable
(held, no estimate of noise) when they do not."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from ehstune.identify.excite import excite
from ehstune.identify.identification import IdentifyOptions, identify
from ehstune.identify.logs import RigLog
from ehstune.identify.simlogs import simulate_log
from ehstune.identify.study_out import identified_toml, parameter_table
from ehstune.study import parse_study
from tests.test_identify import STUDY, TRUTH

#: A second-order valve (180 Hz, ζ 0.5) whose spool overshoots the ±10 V command to 12.6 V
#: without stops: the stops at 10.5 V and the 10 000 V/s slew limit act on the chattering
#: command's largest swings.
VALVE = {"valve_bandwidth": 180.0, "valve_damping": 0.5}
LIMITS = {"spool_limit": 10.5, "valve_rate_limit": 10000.0}


def _study(order: int, plant: str, known: bool, duration: float = 0.3) -> object:
    """The test study with a dynamic valve; ``known``: the other parameters at the truth
    (as after a first identification), only the limits to find."""
    text = STUDY.replace("duration = 0.5", f"duration = {duration}").replace(
        "[sensors]", f"[plant]\nvalve_order = {order}\n{plant}\n[sensors]"
    )
    d = tomllib.loads(text)
    if known:
        d["plant"].update(beta=TRUTH["beta"], kt=TRUTH["kt"], B=TRUTH["B"])
        u = d["uncertainty"]
        for n in ("friction", "leakage_scale", *VALVE):
            x = {**TRUTH, **VALVE}[n]
            u[n] = [x * 0.99, x * 1.01]
    return parse_study(d)


def _log(st: object, truth: dict[str, float], seed: int = 4, multisine: bool = False) -> RigLog:
    ref = excite(st, "multisine", 0.5, seed=seed).reference if multisine else None  # type: ignore[arg-type]
    df = simulate_log(st, truth, seed=seed, reference=ref)  # type: ignore[arg-type]
    return RigLog("sim", df.t.to_numpy(), df.u.to_numpy(), df.theta.to_numpy(), None,
                  df.p1.to_numpy(), df.p2.to_numpy(), 1e-4)  # fmt: skip


@pytest.mark.slow
def test_limits_the_logs_reach_are_estimated_with_intervals() -> None:
    """The other parameters known (the reliable order, docs/identification.md), the limits
    started 5 % and 20 % off. On this log the fit comes back to the truth; on two other
    logs tried, one stopped 0.2-0.3 % short (the basin is narrow; the docs say so).
    About 8 s of CPU (the scan is a few hundred simulations of the 0.5 s log)."""
    st = _study(2, "spool_limit = 11.0\nvalve_rate_limit = 12000.0", known=True, duration=0.5)
    truth = {**TRUTH, **VALVE, **LIMITS}
    log = _log(st, truth, seed=0, multisine=True)
    res = identify(st, [log], options=IdentifyOptions(estimate=list(LIMITS)))  # type: ignore[arg-type]
    iv = res.intervals
    assert iv.names == tuple(LIMITS) and not any(n in res.held for n in LIMITS)
    for n, (lo, hi), e in zip(iv.names, iv.ci95, iv.estimate, strict=True):
        assert e == pytest.approx(LIMITS[n], rel=0.005), n  # measured: 0.01 %, 0.01 %
        assert lo < e < hi and hi - lo < 0.01 * e, n
    text, study = identified_toml(res)
    assert study.plant.spool_limit == pytest.approx(iv.estimate[0])
    assert study.plant.valve_rate_limit == pytest.approx(iv.estimate[1])
    assert "spool_limit = " in text


def test_limits_the_logs_never_reach_are_not_identifiable() -> None:
    """A first-order spool never passes the ±u_max it is driven with, so its stop is not in
    the logs; a slew limit far above anything the valve does is not either. Both are held
    at the study's values and said to be not identifiable; the rest is estimated."""
    st = _study(1, "spool_limit = 10.0\nvalve_rate_limit = 1e6", known=False)
    truth = {**TRUTH, "valve_bandwidth": 150.0, "spool_limit": 10.0, "valve_rate_limit": 1e6}
    res = identify(st, [_log(st, truth)])  # type: ignore[arg-type]
    for n in LIMITS:
        assert res.held[n].startswith("not identifiable"), n
        assert n not in res.intervals.names and any(f"{n} is not identifiable" in w
                                                    for w in res.warnings)  # fmt: skip
    tab = parameter_table(res)
    assert tab["spool_limit"]["ci95"] is None and tab["spool_limit"]["estimate"] == 10.0
    assert "beta" in res.intervals.names and "valve_bandwidth" in res.intervals.names


def test_limits_are_asked_for_only_with_a_dynamic_valve() -> None:
    st = parse_study(tomllib.loads(STUDY))
    with pytest.raises(Exception, match="spool_limit is not in the model of valve_order = 0"):
        identify(st, [_log(st, TRUTH)], options=IdentifyOptions(estimate=["spool_limit"]))
    # asked for without a value in the study: found by the scan, reported without an
    # interval when the logs do not show it (a first-order valve never exceeds u_max)
    st1 = _study(1, "", known=False)
    res = identify(st1, [_log(st1, {**TRUTH, "valve_bandwidth": 150.0})],  # type: ignore[arg-type]
                   options=IdentifyOptions(estimate=["beta", "spool_limit"]))  # fmt: skip
    assert res.held["spool_limit"].startswith("not identifiable")
    assert math.isinf(res.values["spool_limit"])
    assert parameter_table(res)["spool_limit"]["estimate"] is None
    assert np.isfinite(res.intervals.estimate).all()
