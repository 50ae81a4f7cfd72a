"""The decision rule (ehstune.decide.choose) on made-up validated candidates, the candidates
of stored trials, and the regression from the committed quickstart case (a dominated point is
never deployed)."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hst

from ehstune.decide.candidates import NEAR_FRONT_MAX, candidate_frame
from ehstune.decide.choose import Decision, choose
from ehstune.decide.decisionfile import read_decision
from ehstune.decide.run import decide
from ehstune.requirements import Requirements, ValidationConfig

OBJS = ["rms_error_deg", "chattering", "saturation"]
ORDER = ("bsmc", "stabc", "stabc_aw", "pidf")  # the registry's order
REQ = Requirements(
    limits={"saturation": 0.5, "rail_reversal_hz": 100.0},
    minimise="rms_error_deg",
    statistic="max",
    tie_tolerance=0.05,
)


def row(c: str, trial: int, rms: float, chat: float, sat: float, rep: int = 0, **kw: float) -> dict:
    d = {
        "controller": c, "trial": trial, "replicate": rep,
        "val_rms_error_deg": rms, "val_chattering": chat, "val_saturation": sat,
        "val_rail_reversal_hz": kw.pop("rail", 0.0), "val_hf_power": kw.pop("hf", 1.0),
        "tuning_rms_error_deg": rms / 2, "tuning_chattering": chat, "tuning_saturation": sat,
        "diverged": bool(kw.pop("diverged", False)),
    }  # fmt: skip
    d.update(kw)
    return d


def frame(*rows: dict) -> pd.DataFrame:
    return pd.DataFrame(list(rows))


def test_lowest_minimised_value_wins_clearly() -> None:
    d = choose(frame(row("bsmc", 1, 0.20, 1.0, 0.1), row("pidf", 2, 0.10, 2.0, 0.2)),
               OBJS, REQ, ORDER)  # fmt: skip
    assert (d.controller, d.trial, d.verdict) == ("pidf", 2, "clear")
    assert d.validated["rms_error_deg"] == 0.10 and d.tuning["rms_error_deg"] == 0.05
    assert d.equivalent == () and d.decided_by == "rms_error_deg"
    assert "lowest validated rms_error_deg (0.1)" in d.reason


def test_quickstart_dominated_point_is_never_deployed() -> None:
    # the committed quickstart report deployed BSMC 156; PIDF 83 is lower on all three
    bsmc = row("bsmc", 156, 0.102, 20.4, 0.478)
    pidf = row("pidf", 83, 0.087, 0.00024, 0.11)
    for rows in ((bsmc, pidf), (pidf, bsmc)):
        d = choose(frame(*rows), OBJS, REQ, ORDER)
        assert (d.controller, d.trial) == ("pidf", 83)
        b = d.candidate(("bsmc", 156, 0))
        assert b is not None and b.deployable and b.dominated_by == ("pidf", 83, 0)
    # even when BSMC's rms is the lowest by a hair inside the tie band, it cannot win: with
    # equal rms (within 5 %) the free objective (chattering) decides
    d = choose(frame(row("bsmc", 156, 0.0869, 20.4, 0.478), pidf), OBJS, REQ, ORDER)
    assert (d.controller, d.trial, d.verdict) == ("pidf", 83, "equivalent")
    assert d.decided_by == "chattering" and d.equivalent == (("bsmc", 156, 0),)


def test_dominated_point_never_deployed_even_when_lowest_on_minimise_is_dominated() -> None:
    # a point that is the lowest on rms cannot be dominated; but a tie on rms can: equal rms,
    # higher chattering -> dominated, left out, and the verdict is clear
    a = row("bsmc", 1, 0.1, 5.0, 0.3)
    b = row("stabc", 2, 0.1, 1.0, 0.3)
    d = choose(frame(a, b), OBJS, REQ, ORDER)
    assert (d.controller, d.trial, d.verdict) == ("stabc", 2, "clear")
    assert d.candidate(("bsmc", 1, 0)).dominated_by == ("stabc", 2, 0)  # type: ignore[union-attr]


def test_exact_tie_is_broken_by_registry_order_then_replicate_then_trial() -> None:
    same = dict(rms=0.1, chat=1.0, sat=0.3)
    rows = [row("pidf", 3, **same), row("bsmc", 9, **same), row("bsmc", 4, **same, rep=1),
            row("bsmc", 7, **same)]  # fmt: skip
    d = choose(frame(*rows), OBJS, REQ, ORDER)
    assert (d.controller, d.trial, d.replicate) == ("bsmc", 7, 0)
    assert d.verdict == "equivalent" and d.decided_by == "order"
    assert set(d.equivalent) == {("bsmc", 9, 0), ("bsmc", 4, 1), ("pidf", 3, 0)}


def test_equivalence_inside_the_tie_band_then_the_free_objective_decides() -> None:
    a = row("bsmc", 1, 0.100, 3.0, 0.2)  # lowest rms
    b = row("stabc", 2, 0.104, 1.0, 0.3)  # 3.8 % higher rms: inside 5 %, lower chattering
    c = row("pidf", 3, 0.110, 0.1, 0.1)  # 9 % higher: outside the band
    d = choose(frame(a, b, c), OBJS, REQ, ORDER)
    assert (d.controller, d.trial, d.verdict, d.decided_by) == (
        "stabc",
        2,
        "equivalent",
        "chattering",
    )
    assert d.equivalent == (("bsmc", 1, 0),)
    # a tighter band: a is alone, clear
    tight = REQ.model_copy(update={"tie_tolerance": 0.01})
    d2 = choose(frame(a, b, c), OBJS, tight, ORDER)
    assert (d2.controller, d2.verdict) == ("bsmc", "clear")


def test_equivalence_inside_the_replicate_spread() -> None:
    # bsmc's best over two replicates: 0.10 and 0.13 -> spread 0.03; stabc 0.12 is 20 % above
    # the leader (outside the 5 % band) but within 0.03 of it -> equivalent; lower chattering
    rows = [
        row("bsmc", 1, 0.10, 3.0, 0.2, rep=0),
        row("bsmc", 5, 0.13, 3.0, 0.2, rep=1),
        row("stabc", 2, 0.12, 1.0, 0.2, rep=0),
        row("stabc", 6, 0.121, 1.0, 0.2, rep=1),
    ]
    d = choose(frame(*rows), OBJS, REQ, ORDER)
    assert (d.controller, d.trial, d.verdict, d.decided_by) == (
        "stabc",
        2,
        "equivalent",
        "chattering",
    )
    assert d.replicates.count == 2 and d.replicates.replicates == (0, 1)
    assert d.replicates.spread == pytest.approx((0.12, 0.121))
    # the reason names the leader once, and what is equivalent to it with the band that applied
    assert d.reason.endswith(
        "bsmc trial 1 (replicate 0) has the lowest validated rms_error_deg (0.1), but stabc "
        "trial 2 (replicate 0) is within the tie band (5 %) or the replicate spread (up to 0.03) "
        "of it, so they are equivalent; stabc trial 2 (replicate 0) is deployed by the lowest "
        "validated chattering among them"
    )
    # replicate 0 alone (tie band only): bsmc 0.10 vs stabc 0.12 -> bsmc; replicate 1 alone:
    # stabc 0.121 < bsmc 0.13 -> stabc: the deployed controller does not win every replicate
    assert d.replicates.winners == ("bsmc", "stabc") and not d.replicates.wins_every
    # with one replicate there is no spread: bsmc wins clearly
    d1 = choose(frame(rows[0], rows[2]), OBJS, REQ, ORDER)
    assert (d1.controller, d1.verdict) == ("bsmc", "clear") and d1.replicates.count == 1
    assert d1.replicates.spread == (0.10, 0.10) and d1.replicates.wins_every


def test_one_replicate_says_its_verdict_holds_on_this_run_only() -> None:
    rows = [row("bsmc", 1, 0.10, 3.0, 0.2), row("stabc", 2, 0.30, 1.0, 0.2)]
    d = choose(frame(*rows), OBJS, REQ, ORDER)
    assert (d.controller, d.verdict) == ("bsmc", "clear")  # the machine-readable verdict
    assert (
        d.verdict_text == "clear on this run, seed spread not measured: tune with replicates >= 2"
    )
    assert d.reason.endswith(
        "no other point is within the tie band (5 %) of it; clear on this run only: with one "
        "replicate the seed spread is not measured (tune with replicates >= 2 to measure it)"
    )
    # the same candidates in two replicates: the spread is measured, the verdict says no more
    two = [*rows, row("bsmc", 7, 0.11, 3.0, 0.2, rep=1), row("stabc", 8, 0.31, 1.0, 0.2, rep=1)]
    d2 = choose(frame(*two), OBJS, REQ, ORDER)
    assert (d2.controller, d2.trial, d2.verdict, d2.verdict_text) == ("bsmc", 1, "clear", "clear")
    assert "or the replicate spread (bsmc's 0.01, or the other controller's when larger) of it" in (
        d2.reason
    )
    assert "this run" not in d2.reason
    assert choose(frame(), OBJS, REQ, ORDER).verdict_text == "none"


def test_equivalence_inside_the_resolution() -> None:
    # pidf 0.0010 and bsmc 0.0025 (150 % apart: far outside the 5 % band) differ by 0.0015,
    # less than one count of a 10" encoder (0.00278 deg): equivalent; bsmc chatters less
    a, b = row("pidf", 1, 0.0010, 0.5, 0.1), row("bsmc", 2, 0.0025, 0.1, 0.1)
    assert choose(frame(a, b), OBJS, REQ, ORDER).controller == "pidf"  # no resolution: clear
    enc = REQ.model_copy(update={"resolution": math.degrees(4.848e-5)})
    d = choose(frame(a, b), OBJS, enc, ORDER)
    assert (d.controller, d.verdict, d.decided_by) == ("bsmc", "equivalent", "chattering")
    assert "within the tie band (5 %) or the resolution (0.00278) of it" in d.reason
    # a difference larger than the resolution stays a difference
    c = row("bsmc", 3, 0.0040, 0.1, 0.1)
    assert choose(frame(a, c), OBJS, enc, ORDER).verdict == "clear"


def test_replicates_that_disagree() -> None:
    tight = REQ.model_copy(update={"tie_tolerance": 0.0})
    rows = [
        row("bsmc", 1, 0.10, 3.0, 0.2, rep=0),
        row("stabc", 2, 0.30, 1.0, 0.2, rep=0),
        row("bsmc", 5, 0.50, 3.0, 0.2, rep=1),
        row("stabc", 6, 0.20, 1.0, 0.2, rep=1),
    ]
    d = choose(frame(*rows), OBJS, tight, ORDER)
    # spreads: bsmc 0.4, stabc 0.1 -> stabc 6 (0.20) is within 0.4 of bsmc 1 (0.10): equivalent
    assert d.verdict == "equivalent" and d.controller == "stabc" and d.trial == 6
    # each replicate alone (tie band only): bsmc wins replicate 0, stabc replicate 1
    assert d.replicates.winners == ("bsmc", "stabc") and not d.replicates.wins_every
    assert d.replicates.spread == pytest.approx((0.20, 0.30))


def test_requirement_violations_and_the_closest_candidate() -> None:
    a = row("bsmc", 1, 0.05, 1.0, 0.52)  # saturation 4 % above its limit
    b = row("pidf", 2, 0.04, 1.0, 0.9, rail=150.0)  # far above on both
    c = row("stabc", 3, 0.20, 1.0, 0.3, diverged=True)  # diverged: fails every limit
    d = choose(frame(a, b, c), OBJS, REQ, ORDER)
    assert d.controller is None and d.trial is None and d.verdict == "none"
    assert d.gains is None and d.validated == {}
    assert "none of the 3 candidates meets every limit" in d.reason
    assert "the closest, bsmc trial 1, fails saturation 0.52 > 0.5 (+4 %)" in d.reason
    vb = d.candidate(("pidf", 2, 0))
    assert vb is not None and not vb.deployable
    assert [v.name for v in vb.violations] == ["saturation", "rail_reversal_hz"]
    assert vb.violations[1].excess == pytest.approx(0.5)
    vc = d.candidate(("stabc", 3, 0))
    assert vc is not None and not vc.deployable
    assert [v.text() for v in vc.violations] == ["diverged on a validation scenario"]
    # one deployable point among them: deployed, the lower-rms violators are not
    ok = row("stabc", 4, 0.3, 1.0, 0.1)
    d2 = choose(frame(a, b, c, ok), OBJS, REQ, ORDER)
    assert (d2.controller, d2.trial, d2.verdict) == ("stabc", 4, "clear")
    assert "1 of 4 candidates meet every limit" in d2.reason


def test_limit_on_a_metric_that_is_not_an_objective() -> None:
    req = REQ.model_copy(update={"limits": {"saturation": 0.5, "hf_power": 2.0}})
    a = row("bsmc", 1, 0.05, 1.0, 0.2, hf=2.5)
    b = row("pidf", 2, 0.08, 1.0, 0.2, hf=0.5)
    d = choose(frame(a, b), OBJS, req, ORDER)
    assert (d.controller, d.trial) == ("pidf", 2)
    assert d.candidate(("bsmc", 1, 0)).violations[0].text() == "hf_power 2.5 > 2 (+25 %)"  # type: ignore[union-attr]


def test_empty_candidate_set() -> None:
    d = choose(pd.DataFrame(columns=["controller", "trial", "replicate"]), OBJS, REQ, ORDER)
    assert d.controller is None and d.verdict == "none" and d.candidates == ()
    assert d.reason.startswith("no candidate: no controller has a feasible completed trial")
    assert not d.replicates.wins_every


@settings(max_examples=40, deadline=None)
@given(
    hst.lists(
        hst.tuples(
            hst.sampled_from(ORDER),
            hst.sampled_from([0.1, 0.102, 0.12, 0.2]),
            hst.sampled_from([0.5, 1.0, 2.0]),
            hst.sampled_from([0.1, 0.4, 0.6]),
            hst.integers(0, 1),
        ),
        min_size=1,
        max_size=9,
    ),
    hst.randoms(use_true_random=False),
)
def test_decision_is_invariant_under_row_permutation(pts: list, rnd: object) -> None:
    rows = [row(c, i, r, ch, s, rep=rp) for i, (c, r, ch, s, rp) in enumerate(pts)]
    d = choose(frame(*rows), OBJS, REQ, ORDER)
    shuffled = list(rows)
    rnd.shuffle(shuffled)  # type: ignore[attr-defined]
    e = choose(frame(*shuffled), OBJS, REQ, ORDER)
    assert (d.controller, d.trial, d.replicate, d.verdict, d.reason) == (
        e.controller, e.trial, e.replicate, e.verdict, e.reason,
    )  # fmt: skip
    assert set(d.equivalent) == set(e.equivalent)
    if d.controller is not None:
        # the deployed point is deployable and no deployable point dominates it
        F = {c.key: np.array([c.validated[m] for m in OBJS]) for c in d.candidates if c.deployable}
        mine = F[(d.controller, d.trial, d.replicate)]
        assert not any(np.all(f <= mine) and np.any(f < mine) for f in F.values())
        assert d.validated["saturation"] <= 0.5


def trials_table(points: list[tuple[str, int, float, float, float]], **extra: list) -> pd.DataFrame:
    n = len(points)
    df = pd.DataFrame(
        {
            "controller": [p[0] for p in points], "trial": [p[1] for p in points],
            "state": ["COMPLETE"] * n, "feasible": [True] * n, "diverged": [False] * n,
            "reason": [""] * n, "is_paper": [False] * n,
            "rms_error_deg": [p[2] for p in points], "chattering": [p[3] for p in points],
            "saturation": [p[4] for p in points], "kp": np.linspace(1, 2, n),
        }
    )  # fmt: skip
    for k, v in extra.items():
        df[k] = v
    return df


def test_candidates_are_the_front_and_a_capped_second_layer() -> None:
    pts = [("pidf", 0, 1.0, 1.0, 0.1), ("pidf", 1, 2.0, 0.5, 0.1),  # front
           ("pidf", 2, 1.5, 1.5, 0.1), ("pidf", 3, 2.5, 0.6, 0.1),  # second layer
           ("pidf", 4, 3.0, 3.0, 0.1),  # third layer: not a candidate
           ("bsmc", 0, 0.5, 9.0, 0.2)]  # fmt: skip
    t = trials_table(pts)
    t.loc[len(t)] = t.iloc[0]
    t.loc[len(t) - 1, ["trial", "feasible"]] = [9, False]  # infeasible: never a candidate
    c = candidate_frame(t, OBJS)
    got = [(r.controller, r.trial, r.layer) for r in c.itertuples()]
    assert got == [("bsmc", 0, 1), ("pidf", 0, 1), ("pidf", 1, 1), ("pidf", 2, 2), ("pidf", 3, 2)]
    assert (c["replicate"] == 0).all() and "tuning_rms_error_deg" in c and "kp" in c
    assert c.loc[c["trial"] == 2, "tuning_rms_error_deg"].item() == 1.5
    assert candidate_frame(t, OBJS, near_front=1)["layer"].tolist() == [1, 1, 1, 2]
    assert NEAR_FRONT_MAX >= 1


def test_candidates_per_replicate() -> None:
    pts = [
        ("pidf", 0, 1.0, 1.0, 0.1),
        ("pidf", 1, 0.5, 0.5, 0.1),  # rep 0: 1 dominates 0
        ("pidf", 0, 2.0, 2.0, 0.1),
    ]  # rep 1 (same trial number, other replicate)
    c = candidate_frame(trials_table(pts, replicate=[0, 0, 1]), OBJS)
    assert [(r.replicate, r.trial, r.layer) for r in c.itertuples()] == [
        (0, 1, 1),
        (0, 0, 2),
        (1, 0, 1),
    ]


def test_no_feasible_trial_gives_no_candidates() -> None:
    t = trials_table([("pidf", 0, 1.0, 1.0, 0.1)])
    t["feasible"] = False
    c = candidate_frame(t, OBJS)
    assert c.empty and {"controller", "trial", "replicate"} <= set(c.columns)
    assert math.isnan(float("nan"))


# ---- end to end ---------------------------------------------------------------------------

TINY_DECIDE = """
[study]
name = "tinydec"
seed = 3
trials = 6
population = 3
controllers = ["bsmc", "pidf"]

[simulation]
duration = 0.2
t_skip = 0.05

[uncertainty]
scenarios = 2
delta_f = [-0.3, 0.3]

[stability]
constraint = "off"

[validation]
scenarios = 8
corners = false
top = 1
worst_popsize = 1
worst_maxiter = 1
"""


@pytest.mark.slow
def test_cli_tune_decide_report(tmp_path: Path) -> None:
    study = tmp_path / "tinydec.toml"
    study.write_text(TINY_DECIDE)
    root = tmp_path / "res"
    run = [sys.executable, "-m", "ehstune"]
    p = subprocess.run([*run, "tune", str(study), "--results", str(root), "--quiet"],
                       capture_output=True, text=True, timeout=600)  # fmt: skip
    assert p.returncode == 0, p.stderr
    res = root / "tinydec"
    p = subprocess.run([*run, "decide", str(res), "--no-worst"], capture_output=True, text=True,
                       timeout=600)  # fmt: skip
    dec = read_decision(res)
    assert dec is not None and (res / "validation.parquet").is_file()
    lines = p.stdout.splitlines()
    if dec.controller is None:
        assert p.returncode == 1 and lines[0] == "deploy: nothing (verdict none)"
    else:
        assert p.returncode == 0, p.stderr
        assert (
            lines[0] == f"deploy: {dec.controller} trial {dec.trial} (verdict {dec.verdict_text})"
        )
        assert "seed spread not measured" in lines[0]
        assert lines[1].startswith("validated (max over the validation set): rms_error_deg ")
        chosen = dec.candidate((dec.controller, int(dec.trial or 0), 0))
        assert chosen is not None and chosen.deployable and chosen.dominated_by is None
        assert dec.validation["total"] >= 8 and dec.margins is None  # --no-worst
    assert lines[-1] == f"decision: {res / 'decision.json'}"
    stamp = (res / "decision.json").stat().st_mtime_ns
    p = subprocess.run([*run, "report", str(res), "--format", "md", "--no-worst"],
                       capture_output=True, text=True, timeout=600)  # fmt: skip
    assert p.returncode == 0, p.stderr
    md = (res / "report.md").read_text()
    assert (res / "decision.json").stat().st_mtime_ns == stamp  # current: read, not recomputed
    head = md.split("## Decision", 1)[1]
    want = "**No deployable point.**" if dec.controller is None else "**Deploy "
    assert head.lstrip().startswith(want)
    assert (
        "(tuning / validated)" in head and "a description of the fronts, not the decision" in head
    )
    assert "without worst-case searches" in head
    # --no-worst ran no search: that decision is current only for a caller without searches
    from ehstune.decide.run import current_decision

    assert dec.validation["searched"] is False
    assert current_decision(res, searches=False) is not None
    assert current_decision(res, searches=True) is None and current_decision(res) is not None
    # with the searches (margins off): another digest; the other mode's file is not current
    full = decide(res, margins=False)
    assert full.validation["searched"] is True and full.margins is None
    assert full.digest != dec.digest
    assert current_decision(res, searches=False) is None
    assert current_decision(res, searches=True) is not None


def test_cli_decide_without_candidates(tmp_path: Path) -> None:
    from synthetic_results import make_results_dir

    config = {
        "study": {"name": "nocand", "seed": 4, "trials": 2, "controllers": ["bsmc"]},
        "simulation": {"duration": 0.2, "sample_time": 1e-4},
        "uncertainty": {"scenarios": 2, "delta_f": [-0.2, 0.2]},
        "stability": {"constraint": "off"},
    }
    path, _ = make_results_dir(tmp_path / "nocand", config)
    t = pd.read_parquet(path / "trials.parquet")
    t["feasible"] = False
    t.to_parquet(path / "trials.parquet", index=False)
    p = subprocess.run([sys.executable, "-m", "ehstune", "decide", str(path)],
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert p.returncode == 2 and p.stdout == ""
    err = p.stderr.strip()
    assert "\n" not in err and err.startswith("ehstune decide: error: ")
    assert "no candidate: no controller has a feasible completed trial" in err
    dec = read_decision(path)
    assert dec is not None and dec.controller is None and dec.verdict == "none"


@pytest.fixture(scope="module")
def quickstart_decision(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Decision]:
    src = Path(__file__).resolve().parents[1] / "results" / "quickstart"
    dst = tmp_path_factory.mktemp("qs") / "quickstart"
    shutil.copytree(src, dst)
    small = ValidationConfig(scenarios=16, corners=True, top=1, worst_popsize=2, worst_maxiter=2)
    return dst, decide(dst, worst=False, validation=small)


@pytest.mark.slow
def test_committed_quickstart_deploys_no_dominated_point(
    quickstart_decision: tuple[Path, Decision],
) -> None:
    _, d = quickstart_decision
    assert d.controller is not None and d.verdict in ("clear", "equivalent")
    ok = [c for c in d.candidates if c.deployable]
    objs = ["rms_error_deg", "chattering", "saturation"]
    F = {c.key: np.array([c.validated[m] for m in objs]) for c in ok}
    mine = F[(d.controller, int(d.trial or 0), 0)]
    assert not any(np.all(f <= mine) and np.any(f < mine) for f in F.values())
    assert d.validated["saturation"] <= 0.5 and d.validated["rail_reversal_hz"] <= 100.0
    # every feasible front point of every controller is a candidate (counted independently
    # on trials.parquet), plus up to NEAR_FRONT_MAX second-layer points each
    from ehstune.tune.pareto import front
    from ehstune.tune.results import load_results

    path, _ = quickstart_decision
    t = load_results(path).trials
    n_front = sum(len(front(g, objs)) for _, g in t.groupby("controller"))
    layers = [c.layer for c in d.candidates]
    assert n_front > 0 and layers.count(1) == n_front
    assert 0 < layers.count(2) <= 4 * NEAR_FRONT_MAX
    # each front's knee (what the old rule compared) is a candidate; a dominated one is never
    # the deployed point
    fronts = pd.read_csv(path / "fronts.csv")
    for _, r in fronts[fronts["recommended"].astype(bool)].iterrows():
        k = d.candidate((str(r["controller"]), int(r["trial"]), 0))
        assert k is not None
        if k.dominated_by is not None:
            assert (d.controller, d.trial) != (k.key[0], k.key[1])


@pytest.mark.slow
def test_export_defaults_to_the_decided_point(
    quickstart_decision: tuple[Path, Decision], tmp_path: Path
) -> None:
    import json

    from ehstune.deploy.exportdir import ExportError, export_from_results
    from ehstune.errors import ConfigError

    path, d = quickstart_decision
    # the decision was made on a smaller validation set than the study's: not current
    with pytest.raises(ExportError, match=r"decision\.json is missing or stale"):
        export_from_results(path, None, tmp_path / "x")
    s = export_from_results(path, "stabc", tmp_path / "rec")  # another controller: recommended
    assert s.gains_file.controller == "stabc"
    with pytest.raises(ConfigError, match="expected decided, recommended"):
        export_from_results(path, None, tmp_path / "y", pick="knee")
    # a current decision (its digest refreshed as `ehstune decide` would write it)
    from ehstune.decide.decisionfile import write_decision
    from ehstune.decide.run import candidates_of, decision_digest
    from ehstune.tune.results import load_results

    res = load_results(path)
    cur = replace(d, digest=decision_digest(res, candidates_of(res), res.study.validation))
    write_decision(path, cur)
    s = export_from_results(path, None, tmp_path / "dec")
    doc = json.loads((tmp_path / "dec" / "gains.json").read_text())
    assert s.gains_file.controller == d.controller and doc["provenance"]["trial"] == d.trial
