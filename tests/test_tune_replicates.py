"""[study] replicates: replicate 0 is the plain run bit for bit, the others differ, resume."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import optuna
import pandas as pd
import pytest
from test_tuning import write_tiny
from tuning_helpers import cli

from ehstune.errors import ConfigError
from ehstune.study import load_study
from ehstune.tune.loop import sampler_seed
from ehstune.tune.recommended import trial_gains
from ehstune.tune.results import ResultsError, load_results
from ehstune.tune.runner import TuneOptions, tune

#: Columns that differ between two runs of the same trials (wall time).
TIMING = ["duration_s"]


def _run(path: Path, root: Path, **kw: int) -> pd.DataFrame:
    tune(load_study(path), TuneOptions(results_root=str(root), **kw), quiet=True)
    return load_results(root / "tiny").trials


def test_replicate_zero_is_the_plain_run_and_the_others_differ(tmp_path: Path) -> None:
    path = write_tiny(tmp_path, trials=8)
    plain = _run(path, tmp_path / "plain")
    three = _run(path, tmp_path / "three", replicates=3)
    assert set(plain["replicate"]) == {0}
    zero = three[three["replicate"] == 0].reset_index(drop=True)
    pd.testing.assert_frame_equal(plain.drop(columns=TIMING), zero.drop(columns=TIMING))
    sizes = three.groupby(["controller", "replicate"]).size().to_dict()
    # 8 trials per replicate; the paper baseline only in replicate 0
    assert sizes == {(c, r): 8 + (r == 0) for c in ("bsmc", "stabc") for r in range(3)}
    for c in ("bsmc", "stabc"):
        gains = [
            three[(three["controller"] == c) & (three["replicate"] == r) & (three["trial"] >= 0)]
            .sort_values("trial")[["c", "k1"]]
            .to_numpy()
            for r in range(3)
        ]
        for a in range(3):
            for b in range(a + 1, 3):
                assert (gains[a] != gains[b]).all(), (c, a, b)  # no proposal repeats
    url = f"sqlite:///{tmp_path / 'three' / 'tiny' / 'study.db'}"
    names = {s.study_name for s in optuna.get_all_study_summaries(url)}
    assert names == {f"tiny/{c}{r}" for c in ("bsmc", "stabc") for r in ("", "/r1", "/r2")}
    meta = json.loads((tmp_path / "three" / "tiny" / "study.json").read_text())
    assert meta["replicates"] == 3 and meta["config"]["study"]["replicates"] == 3
    assert meta["replicate_seeds"]["bsmc"] == [sampler_seed(3, "bsmc", 0, 0, r) for r in range(3)]
    assert meta["replicate_seeds"]["bsmc"][0] == sampler_seed(3, "bsmc", 0, 0)


def test_adding_replicates_later_resumes_to_the_same_trials(tmp_path: Path) -> None:
    """One replicate, then three (the first is at its target: nothing added) stores what one
    run with three stores; a bigger target then completes every replicate."""
    path = write_tiny(tmp_path, trials=4, controllers='["bsmc"]')
    once = _run(path, tmp_path / "once", replicates=3)
    _run(path, tmp_path / "twice", replicates=1)
    twice = _run(path, tmp_path / "twice", replicates=3)
    pd.testing.assert_frame_equal(once.drop(columns=TIMING), twice.drop(columns=TIMING))
    more = _run(path, tmp_path / "twice", replicates=3, trials=8)
    assert more.groupby("replicate")["trial"].max().to_dict() == {0: 7, 1: 7, 2: 7}
    res = load_results(tmp_path / "twice" / "tiny")
    assert len(res.controller_trials("bsmc")) == 9  # replicate 0 by default (with baseline)
    assert len(res.controller_trials("bsmc", None)) == 25
    n, g = trial_gains(res, "bsmc", 2, replicate=1)
    row = res.controller_trials("bsmc", 1).set_index("trial").loc[2]
    assert n == 2 and g.to_dict()["c"] == row["c"]
    with pytest.raises(ConfigError, match="no replicate 5"):
        trial_gains(res, "bsmc", 2, replicate=5)


def test_results_without_the_column_read_as_replicate_zero(tmp_path: Path) -> None:
    path = write_tiny(tmp_path, trials=4, controllers='["bsmc"]')
    _run(path, tmp_path / "r")
    f = tmp_path / "r" / "tiny" / "trials.parquet"
    df = pd.read_parquet(f)
    df.drop(columns="replicate").to_parquet(f, index=False)
    got = load_results(tmp_path / "r" / "tiny").trials
    assert got["replicate"].tolist() == [0] * 5 and got["replicate"].dtype == "int64"
    pd.testing.assert_frame_equal(got, df)
    df.assign(replicate=-1).to_parquet(f, index=False)
    with pytest.raises(ResultsError, match="replicate: replicate numbers must be >= 0"):
        load_results(tmp_path / "r" / "tiny")
    pd.concat([df, df.assign(replicate=1)]).to_parquet(f, index=False)
    assert len(load_results(tmp_path / "r" / "tiny").trials) == 10  # two replicates: fine
    pd.concat([df, df]).to_parquet(f, index=False)
    with pytest.raises(ResultsError, match=r"\(controller, replicate, trial\) triple repeats"):
        load_results(tmp_path / "r" / "tiny")


def test_replicates_are_validated() -> None:
    with pytest.raises(ConfigError, match="replicates"):
        TuneOptions(replicates=0)
    with pytest.raises(ConfigError, match="replicates"):
        TuneOptions(replicates=17)


@pytest.mark.slow
def test_cli_replicates_with_workers(tmp_path: Path) -> None:
    path = write_tiny(tmp_path, trials=4, controllers='["bsmc"]')
    root = tmp_path / "res"
    base = ["tune", str(path), "--results", str(root), "--quiet"]
    bad = subprocess.run(cli(*base, "--replicates", "0"), capture_output=True, text=True)
    assert bad.returncode == 2 and "--replicates: must be in [1, 16]" in bad.stderr
    run = subprocess.run(
        cli(*base, "--replicates", "2", "--workers", "2"), capture_output=True, text=True
    )
    assert run.returncode == 0, run.stderr
    assert "bsmc/r1: 4 evaluated trials" in run.stdout
    one = _run(path, tmp_path / "one", replicates=2)  # one worker: the same trials
    got = load_results(root / "tiny").trials
    pd.testing.assert_frame_equal(got.drop(columns=TIMING), one.drop(columns=TIMING))
