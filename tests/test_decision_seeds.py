"""Seed stability of the decision (issue 21): on a small study whose requirements decide the
choice, three study seeds (other tuning sets, sampler streams and validation sets) deploy the
same controller, with other trials and gains, never a dominated point; the old rule on the
same runs (the lowest tuning-set rms among each controller's knee) does not agree."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from ehstune.decide.run import decide
from ehstune.study import parse_study
from ehstune.tune.pareto import recommend
from ehstune.tune.results import Results, load_results
from ehstune.tune.runner import TuneOptions, tune

#: Three controllers, 16 trials each on two 0.2 s scenarios; a validation set of 32 draws and
#: the corners with small worst-case searches; a chattering limit of 0.1 (the sliding-mode
#: points chatter) besides the default saturation and rail-reversal limits.
STUDY = """
[study]
name = "seedstab"
seed = 0
trials = 16
population = 4
controllers = ["bsmc", "stabc_aw", "pidf"]

[simulation]
duration = 0.2
t_skip = 0.05

[uncertainty]
scenarios = 2
delta_f = [-0.3, 0.3]

[stability]
constraint = "off"

[validation]
scenarios = 32
corners = true
top = 2
worst_popsize = 2
worst_maxiter = 3

[requirements.limits]
saturation = 0.5
rail_reversal_hz = 100.0
chattering = 0.1
"""
SEEDS = (1, 2, 3)
OBJS = ["rms_error_deg", "chattering", "saturation"]


def _knee_rule(res: Results) -> str:
    """The rule the decision replaced: each controller's knee ([report] rule on its tuning-set
    front), then the lowest tuning-set rms_error_deg among the knees."""
    st = res.study
    knees = []
    for c in st.study.controllers:
        t = res.controller_trials(c)
        k = recommend(t, OBJS, st.report)
        knees.append((float(t.loc[t["trial"] == k, "rms_error_deg"].iloc[0]), c))
    return min(knees)[1]


@pytest.mark.slow
def test_the_deployed_controller_agrees_over_three_seeds(tmp_path: Path) -> None:
    decisions, knees, gains = [], [], []
    for seed in SEEDS:
        cfg = tomllib.loads(STUDY)
        cfg["study"]["seed"] = seed
        root = tmp_path / f"seed{seed}"
        tune(parse_study(cfg), TuneOptions(results_root=str(root)), quiet=True)
        d = decide(root / "seedstab", margins=False)
        res = load_results(root / "seedstab")
        assert d.controller is not None and d.verdict in ("clear", "equivalent")
        # never a dominated point: no deployable candidate is as good on every validated
        # objective and better on one
        ok = [c for c in d.candidates if c.deployable]
        mine = np.array([d.validated[m] for m in OBJS])
        for c in ok:
            f = np.array([c.validated[m] for m in OBJS])
            assert not (np.all(f <= mine) and np.any(f < mine)), (seed, c.key)
        assert d.validated["chattering"] <= 0.1 and d.validated["saturation"] <= 0.5
        decisions.append(d)
        knees.append(_knee_rule(res))
        t = res.trials[res.trials["trial"] >= 0].sort_values(["controller", "trial"])
        gains.append(t[["kp", "ki", "kd"]].to_numpy(dtype=float))
    assert [d.controller for d in decisions] == ["pidf"] * 3
    # three different runs: other trials everywhere, other deployed gains
    for a in range(3):
        for b in range(a + 1, 3):
            assert not np.array_equal(gains[a], gains[b], equal_nan=True)
            assert decisions[a].gains != decisions[b].gains
    # the decision compares controllers: another controller has a deployable candidate
    assert any(c.deployable and c.controller != "pidf" for d in decisions for c in d.candidates)
    # and it is the decision that agrees: the knee rule on the same runs does not
    assert len(set(knees)) > 1, knees
