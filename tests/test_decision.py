"""The report's older decision rules (now a description of each front) on made-up numbers,
and the decision section of a small real study (the validated decision of ehstune.decide is
tested in test_decide.py).

The unit tests build candidates by hand, so each rule (deployability, clear winner, trade-off)
is checked against values whose answer is known; the last tests run the whole decision on a
results directory of real simulations (``synthetic_results``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from synthetic_results import make_results_dir

from ehstune.report.build import build_report
from ehstune.report.decision import Candidate, Thresholds, decide, rail_rates, tradeoff
from ehstune.report.render import write_report
from ehstune.report.robustness import wilson_interval, worst_case
from ehstune.tune.pareto import paired_test

OBJS = ("rms_error_deg", "chattering", "saturation")
THR = Thresholds(max_saturation=0.5, max_rail_reversal_hz=100.0, tie_tolerance=0.05)


def cand(
    c: str, rms: float, chat: float, sat: float, per: list[float] | None = None, rail: float = 0.0
) -> Candidate:
    return Candidate(
        controller=c,
        trial=7,
        role="recommended",
        gains={"c": 100.0},
        objectives={"rms_error_deg": rms, "chattering": chat, "saturation": sat},
        saturation=sat,
        rail_reversal_hz=rail,
        per_scenario=np.array(per if per is not None else [rms]),
    )


def pair_test(a: Candidate, b: Candidate) -> dict[tuple[str, str], object]:
    return {(a.controller, b.controller): paired_test("rms_error_deg", a.per_scenario,
                                                      b.per_scenario)}  # fmt: skip


def test_clear_winner_needs_dominance_and_a_significant_test_or_better_front() -> None:
    rng = np.random.default_rng(0)
    base = rng.uniform(0.05, 0.1, 8)
    a = cand("stabc", 0.1, 1.0, 0.2, list(base))  # lower on every scenario
    b = cand("bsmc", 0.2, 2.0, 0.3, list(base * 2.0))
    t = pair_test(a, b)
    assert t[("stabc", "bsmc")].p_value < 0.05  # type: ignore[attr-defined]
    ch = decide([a, b], OBJS, THR, t, {})  # type: ignore[arg-type]
    assert ch.chosen is a and ch.clear and not ch.tradeoffs
    assert ch.reasons[0].startswith("STABC is clearly better than BSMC")
    # the same dominance on one scenario: no test can be significant; the front decides
    a1, b1 = cand("stabc", 0.1, 1.0, 0.2), cand("bsmc", 0.2, 2.0, 0.3)
    t1 = pair_test(a1, b1)
    assert decide([a1, b1], OBJS, THR, t1, {("stabc", "bsmc"): True}).clear  # type: ignore[arg-type]
    none = decide([a1, b1], OBJS, THR, t1, {})  # type: ignore[arg-type]
    assert not none.clear and none.chosen is a1
    assert "no paired test: paired test needs ≥ 6 scenarios; this set has 1" in none.reasons[0]
    assert "Wilcoxon" not in none.reasons[0]
    assert "neither front is better on both indicators" in none.reasons[0]


def test_no_clear_winner_names_the_tradeoff() -> None:
    a = cand("stabc", 0.213, 1.8, 0.287)
    b = cand("bsmc", 0.0921, 15.5, 0.459)
    ch = decide([a, b], OBJS, THR, pair_test(a, b), {("stabc", "bsmc"): True})  # type: ignore[arg-type]
    assert ch.chosen is b and not ch.clear  # lowest first objective, but not clearly better
    assert ch.tradeoffs == (
        "BSMC is lower on rms_error_deg 0.0921° vs 0.213°; STABC is lower on chattering "
        "1.8 V² vs 15.5 V², saturation 0.287 vs 0.459",
    )
    assert "the points trade objectives" in ch.reasons[0]
    assert "STABC's front is better on both indicators" in ch.reasons[0]
    # within the 5 % tolerance on every objective: equal, so not clearly better either
    c, d = cand("stabc", 0.100, 1.0, 0.3), cand("bsmc", 0.103, 0.99, 0.3)
    eq = decide([c, d], OBJS, THR, pair_test(c, d), {("stabc", "bsmc"): True})  # type: ignore[arg-type]
    assert eq.chosen is c and not eq.clear and not eq.tradeoffs
    assert "within 5 % of each other" in eq.reasons[0]
    assert tradeoff(c, d, OBJS, 0.05) == ""
    assert tradeoff(c, d, OBJS, 0.0).startswith("STABC is lower on rms_error_deg")


def test_rail_to_rail_points_are_flagged_with_their_numbers() -> None:
    dt, u_max = 1e-4, 10.0
    bang = np.where(np.arange(10_001) % 2 == 0, u_max, -u_max)  # reverses at every sample
    rail, sign = rail_rates(bang, dt, u_max)
    assert rail == pytest.approx(1e4) and sign == pytest.approx(1e4)
    t = np.arange(10_001) * dt
    smooth = 9.5 * np.sin(2 * np.pi * 2.0 * t)  # 2 Hz: 4 sign changes per second, no jump
    rail_s, sign_s = rail_rates(smooth, dt, u_max)
    assert rail_s == 0.0 and sign_s == pytest.approx(4.0, abs=1.0)
    # the committed paper report's recommended points: 97 % / 100 % saturated, kHz reversals
    stabc = cand("stabc", 0.686, 177.0, 0.97, rail=4.26e3)
    bsmc = cand("bsmc", 0.68, 107.0, 1.0, rail=2.68e3)
    assert stabc.problems(THR) == [
        "saturated on 97 % of samples (limit 50 %)",
        "4.26e+03 rail-to-rail reversals per second (limit 100/s)",
    ]
    assert not bsmc.deployable(THR)
    ch = decide([stabc, bsmc], OBJS, THR, {}, {})
    assert ch.chosen is None and ch.rejected == (stabc, bsmc)
    # a point below the saturation limit that still reverses rail to rail is not deployable
    fast = cand("stabc", 0.1, 1.0, 0.3, rail=150.0)
    assert fast.problems(THR) == ["150 rail-to-rail reversals per second (limit 100/s)"]
    slow = cand("bsmc", 0.2, 1.0, 0.3, rail=20.0)
    only = decide([fast, slow], OBJS, THR, {}, {})
    assert only.chosen is slow and only.deployable == (slow,)


def test_wilson_interval() -> None:
    lo, hi = wilson_interval(0, 256)
    assert lo == 0.0 and hi == pytest.approx(3.8415 / (256 + 3.8415), rel=1e-4)
    lo, hi = wilson_interval(128, 256)
    assert (lo + hi) / 2 == pytest.approx(0.5) and hi - lo == pytest.approx(0.1212, abs=5e-4)
    assert all(math.isnan(x) for x in wilson_interval(0, 0))


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    config = {
        "study": {"name": "decide", "seed": 4, "trials": 2, "controllers": ["bsmc", "stabc"]},
        "simulation": {"duration": 0.3, "sample_time": 1e-4},
        "uncertainty": {"scenarios": 4, "delta_f": [-0.2, 0.2]},
        "stability": {"constraint": "off"},
        "report": {"target_rms_deg": 0.05, "target_samples": 32},
    }
    path, _ = make_results_dir(tmp_path_factory.mktemp("decide") / "decide", config)
    return path


def test_decision_of_a_small_real_study(small: Path) -> None:
    rep = build_report(small)
    dec = rep.decision
    # the validated decision (ehstune.decide) was computed and written with its cache
    v = dec.validated
    assert v is not None and dec.validated_note == "computed"
    assert (small / "decision.json").is_file() and (small / "validation.parquet").is_file()
    assert not list(small.glob("worst_*.json"))  # the old rule's box search did not run
    if v.controller is not None:
        me = v.candidate((v.controller, int(v.trial or 0), int(v.replicate or 0)))
        assert me is not None and me.deployable and me.dominated_by is None
        # target share: 32 scenarios of the box in one batch, on the deployed point
        t = dec.target
        assert t is not None and t.n == 32
        assert t.factors == ("leakage_scale", "friction", "delta_f")
        assert t.low <= t.share <= t.high
    again = build_report(small, worst=False).decision
    assert again.validated_note == "decision.json" and again.validated is not None
    assert (again.validated.controller, again.validated.trial) == (v.controller, v.trial)
    write_report(small, formats=("md",))
    md = (small / "report.md").read_text(encoding="utf-8").split("## Decision", 1)[1]
    assert "(tuning / validated)" in md and "a description of the fronts, not the decision" in md
    # the knee of each front: still measured, as a description
    a = dec.choice.chosen
    assert a is not None and a.role == "recommended"
    assert a.trial == int(rep.data.controllers[a.controller].recommended["trial"])  # type: ignore[index]
    # its box search, as the old rule ran it: computed, at least the set's worst, cached
    w = worst_case(rep.data, a.controller, a.trial, dec.gains[a.controller], True,
                   dec.governors[a.controller])  # fmt: skip
    assert w.status == "computed" and w.value >= dec.set_worst[a.controller]
    assert w.record is not None and w.record["trial"] == a.trial
    doc = dict(w.record)
    (small / f"worst_{a.controller}.json").write_text(json.dumps(doc), encoding="utf-8")
    again_w = build_report(small, worst=False).decision.worst[a.controller]
    assert again_w.status == "ok" and again_w.value == w.value
    doc["trial"] = a.trial + 1  # another trial's file: stale, said so, not used
    (small / f"worst_{a.controller}.json").write_text(json.dumps(doc), encoding="utf-8")
    stale = build_report(small, worst=False).decision.worst[a.controller]
    assert stale.status == "stale" and f"records trial {a.trial + 1}, not {a.trial}" in stale.note
    # constraint = "off": certificate counts use each controller's certificate
    for k in dec.certificates.values():
        assert not k.enforced and k.passing == 0  # synthetic trials store no margins


@pytest.mark.parametrize(
    ("key", "value"),
    [("target_rms_deg", -0.1), ("max_saturation", 1.5), ("max_rail_reversal_hz", 0.0),
     ("tie_tolerance", 1.0), ("target_samples", 8)],
)  # fmt: skip
def test_report_keys_are_validated(key: str, value: float) -> None:
    from ehstune.errors import ConfigError
    from ehstune.study import parse_study

    with pytest.raises(ConfigError, match=f"report.{key}"):
        parse_study({"study": {"name": "x"}, "report": {key: value}})
    assert parse_study({"study": {"name": "x"}}).report.target_rms_deg is None
