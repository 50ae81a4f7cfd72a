"""[adaptive]: worst cases of the box added to the tuning set while tuning."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import optuna
import pandas as pd
import pytest
from test_tuning import write_tiny

from ehstune.errors import ConfigError
from ehstune.study import load_study
from ehstune.tune.adaptive import ADAPTIVE, TuningSet, local_evaluate
from ehstune.tune.evaluation import evaluate_batch
from ehstune.tune.mirror import Mirror
from ehstune.tune.recommended import trial_gains
from ehstune.tune.results import load_results
from ehstune.tune.runner import TuneOptions, evaluation_digest, tune
from ehstune.tune.storage import open_storage

ADAPT = """
[adaptive]
worst_every = {every}
worst_max = {most}
worst_points = ["best"]
worst_popsize = 3
worst_maxiter = 3
"""
TIMING = ["duration_s"]


def _study(tmp: Path, every: int = 1, most: int = 1, **kw: object) -> Path:
    path = write_tiny(tmp, controllers='["bsmc"]', **kw)
    path.write_text(path.read_text() + ADAPT.format(every=every, most=most))
    return path


def _tune(path: Path, root: Path, **kw: int) -> None:
    tune(load_study(path), TuneOptions(results_root=str(root), **kw), quiet=True)


def test_added_scenarios_and_every_value_on_the_final_set(tmp_path: Path) -> None:
    path = _study(tmp_path, every=1, most=2)
    _tune(path, tmp_path / "r", trials=12)
    res = load_results(tmp_path / "r" / "tiny")
    study = res.study
    src = list(res.scenarios.source)
    assert src[:2] == ["sobol", "sobol"] and src[2:] == ["worst", "worst"]  # 2 added, the cap
    searches = res.meta["adaptive"]["searches"]["tiny/bsmc"]
    assert [e["search"] for e in searches] == [1, 2] and searches[0]["after_trials"] == 4
    assert res.meta["n_scenarios"] == 4 and res.meta["adaptive"]["base_scenarios"] == 2
    stored = optuna.load_study(study_name="tiny/bsmc", storage=f"sqlite:///{res.path}/study.db")
    assert stored.user_attrs[ADAPTIVE] == searches  # the record a resume rebuilds from
    rows = res.controller_trials("bsmc")
    done = rows[rows["state"] == "COMPLETE"]
    # trials 0-3 were told on the 2 scenarios of the file, 4-7 on 3, 8-11 on 4
    first = dict(zip(rows["trial"], rows["first_scenarios"], strict=True))
    assert [first[n] for n in range(12) if n in set(done["trial"])] == [
        2 + (n >= 4) + (n >= 8) for n in range(12) if n in set(done["trial"])
    ]
    assert first[-1] == 2  # the paper baseline, evaluated once on the study's own set
    # every stored metric is the value on the final set of 4 scenarios (baseline included)
    for n in [-1, *done["trial"].head(6)]:
        row = rows[rows["trial"] == n].iloc[0]
        gains = trial_gains(res, "bsmc", n)[1] if n >= 0 else None
        if gains is None:
            from ehstune.tune.baseline import baseline_gains

            gains = baseline_gains(study, "bsmc")
        assert gains is not None
        (ev,) = evaluate_batch(study, "bsmc", [gains], res.scenarios, _bounds(res))
        for m in ("rms_error_deg", "chattering", "saturation"):
            assert row[m] == ev.metrics[m], (n, m)
    # optuna keeps what it was first told: trial 0's stored value is on 2 scenarios
    t0 = stored.trials[0]
    if t0.state.name == "COMPLETE":
        (ev2,) = evaluate_batch(
            study, "bsmc", [trial_gains(res, "bsmc", 0)[1]], res.scenarios.subset([0, 1]),
            _bounds(res),
        )  # fmt: skip
        assert t0.values == ev2.values


def _bounds(res: object) -> object:
    from ehstune.analysis.bounds import PerturbationBounds

    return PerturbationBounds.from_dict(res.meta["bounds"])  # type: ignore[attr-defined]


def test_the_samplers_copy_is_on_the_current_set(tmp_path: Path) -> None:
    """A fresh in-memory copy of the stored study, brought in step by TuningSet.step, holds
    every COMPLETE trial re-evaluated on the set rebuilt from the storage's record."""
    path = _study(tmp_path, every=1, most=1)
    _tune(path, tmp_path / "r", trials=8)
    res = load_results(tmp_path / "r" / "tiny")
    storage = open_storage(f"sqlite:///{res.path}/study.db")
    mirror = Mirror(storage, "tiny/bsmc")
    before = {t.number: t.values for t in mirror.study.get_trials(deepcopy=False)}
    base = res.study.scenario_set()
    tset = TuningSet(
        res.study, "bsmc", 0, base, storage, mirror.study_id,
        local_evaluate(res.study, _bounds(res)),  # type: ignore[arg-type]
    )  # fmt: skip
    tset.step(mirror, 8)
    assert len(tset.scenarios) == 3 and tset.scenarios.digest() == res.scenarios.digest()
    after = mirror.study.get_trials(deepcopy=False)
    changed = [t.number for t in after if t.values != before[t.number]]
    assert changed and all(n < 4 for n in changed)  # only those told on 2 scenarios
    for t in after:
        if t.state.name == "COMPLETE":
            assert t.user_attrs["ehstune"]["scenarios"] == 3
            row = res.controller_trials("bsmc").set_index("trial").loc[t.number]
            assert t.values[0] == row["rms_error_deg"]
    stored = optuna.load_study(study_name="tiny/bsmc", storage=storage)
    assert {t.number: t.values for t in stored.trials} == before  # the storage is untouched


def test_resume_rebuilds_the_same_set(tmp_path: Path) -> None:
    """A run stopped after the last addition and resumed has the same scenarios, searches and
    values of the trials before the stop as an uninterrupted run, bit for bit."""
    path = _study(tmp_path, every=1, most=1)
    _tune(path, tmp_path / "once", trials=12)
    _tune(path, tmp_path / "twice", trials=8)
    _tune(path, tmp_path / "twice", trials=12)
    a, b = (load_results(tmp_path / d / "tiny") for d in ("once", "twice"))
    assert a.scenarios.digest() == b.scenarios.digest() and len(a.scenarios) == 3
    assert a.meta["adaptive"]["searches"] == b.meta["adaptive"]["searches"]
    first = [t for t in range(-1, 8)]
    ta = a.trials[a.trials["trial"].isin(first)].drop(columns=TIMING).reset_index(drop=True)
    tb = b.trials[b.trials["trial"].isin(first)].drop(columns=TIMING).reset_index(drop=True)
    pd.testing.assert_frame_equal(ta, tb, check_exact=True)
    assert len(b.trials) == 13


def test_off_by_default_and_the_digest(tmp_path: Path) -> None:
    plain = load_study(write_tiny(tmp_path, name="p", controllers='["bsmc"]'))
    assert not plain.adaptive.on and plain.adaptive.worst_every == 0
    off = _study(tmp_path, every=0, most=7, name="off")
    on = _study(tmp_path, every=1, name="on")
    scen = plain.scenario_set()
    dig = evaluation_digest(plain, scen)
    assert evaluation_digest(load_study(off), scen) == dig  # off: studies keep their digest
    assert evaluation_digest(load_study(on), scen) != dig
    assert not load_study("studies/quickstart.toml").adaptive.on
    for name in ("robust", "hardware"):
        s = load_study(f"studies/{name}.toml")
        assert s.adaptive.on and not s.without_effects().adaptive.on


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("worst_every = -1", "worst_every"),
        ("worst_max = 0", "worst_max"),
        ('worst_points = ["best", "best"]', "adaptive.worst_points: must not repeat"),
        ('worst_points = ["middle"]', "worst_points"),
        ("worst_popsize = 0", "worst_popsize"),
        ("unknown = 1", "unknown"),
    ],
)
def test_section_is_validated(tmp_path: Path, text: str, key: str) -> None:
    path = write_tiny(tmp_path)
    path.write_text(path.read_text() + f"\n[adaptive]\n{text}\n")
    with pytest.raises(ConfigError, match=key):
        load_study(path)


@pytest.mark.slow
def test_workers_and_replicates_store_the_same(tmp_path: Path) -> None:
    """--workers 2 gives the trials of --workers 1 (the pool evaluates on the current set);
    each replicate has its own searches; results read back."""
    path = _study(tmp_path, every=1, most=1)
    tune(
        load_study(path), TuneOptions(results_root=str(tmp_path / "w1"), trials=8, replicates=2),
        quiet=True,
    )  # fmt: skip
    tune(
        load_study(path), TuneOptions(results_root=str(tmp_path / "w2"), trials=8, replicates=2),
        workers=2, quiet=True,
    )  # fmt: skip
    a, b = (load_results(tmp_path / d / "tiny") for d in ("w1", "w2"))
    pd.testing.assert_frame_equal(a.trials.drop(columns=TIMING), b.trials.drop(columns=TIMING))
    assert set(a.meta["adaptive"]["searches"]) == {"tiny/bsmc", "tiny/bsmc/r1"}
    assert a.meta["adaptive"]["added_scenarios"] == len(a.scenarios) - 2
    meta = json.loads((tmp_path / "w1" / "tiny" / "study.json").read_text())
    assert meta["n_scenarios"] == len(a.scenarios)
    assert np.isfinite(a.trials["rms_error_deg"].to_numpy(float)).any()
    assert not math.isnan(a.trials["first_scenarios"].astype(float).sum())


@pytest.mark.slow
def test_journal_storage_stores_what_sqlite_stores(tmp_path: Path) -> None:
    path = _study(tmp_path, every=1, most=1)
    study = load_study(path)
    tune(study, TuneOptions(results_root=str(tmp_path / "a"), trials=8), quiet=True)
    url = f"journal:///{tmp_path}/s.log"
    tune(study, TuneOptions(results_root=str(tmp_path / "b"), trials=8, storage=url), quiet=True)
    a, b = (load_results(tmp_path / d / "tiny") for d in "ab")
    pd.testing.assert_frame_equal(a.trials.drop(columns=TIMING), b.trials.drop(columns=TIMING))
    assert a.scenarios.digest() == b.scenarios.digest() and len(a.scenarios) == 3
