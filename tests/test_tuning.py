"""Tuning studies: resume after SIGKILL, determinism, constraints, distributed PostgreSQL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import optuna
import pandas as pd
import pytest
from tuning_helpers import count_complete

from ehstune.errors import ConfigError
from ehstune.study import load_study
from ehstune.tune.results import load_results
from ehstune.tune.runner import TuneOptions, sampler_seed, trials_frame, tune

TINY = """
[study]
name = "{name}"
seed = {seed}
trials = {trials}
population = {population}
controllers = {controllers}

[simulation]
duration = {duration}
t_skip = 0.05

[uncertainty]
scenarios = {scenarios}
delta_f = [{df_lo}, {df_hi}]

[stability]
constraint = "{constraint}"
"""


def write_tiny(tmp: Path, **kw: object) -> Path:
    opts: dict[str, object] = {
        "name": "tiny",
        "seed": 3,
        "trials": 12,
        "population": 4,
        "controllers": '["bsmc", "stabc"]',
        "duration": 0.2,
        "scenarios": 2,
        "df_lo": -0.3,
        "df_hi": 0.3,
        "constraint": "lmi",
    }
    opts.update(kw)
    path = tmp / f"{opts['name']}.toml"
    path.write_text(TINY.format(**opts))
    return path


def states(url: str, name: str) -> dict[str, list[optuna.trial.FrozenTrial]]:
    s = optuna.load_study(study_name=name, storage=url)
    out: dict[str, list[optuna.trial.FrozenTrial]] = {}
    for t in s.get_trials(deepcopy=False):
        out.setdefault(t.state.name, []).append(t)
    return out


def ehstune_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "ehstune.cli", *args]


def test_determinism_same_seed(tmp_path: Path) -> None:
    path = write_tiny(tmp_path, trials=10)
    frames = []
    for run in ("a", "b"):
        s = tune(load_study(path), TuneOptions(results_root=str(tmp_path / run)), quiet=True)
        assert {c: done for c, (done, _) in s.counts.items()} == {"bsmc": 10, "stabc": 10}
        frames.append(load_results(tmp_path / run / "tiny").trials)
    cols = [
        "controller",
        "trial",
        "c",
        "k1",
        "eta1",
        "eta2",
        "eta3",
        "lambda",
        "rms_error_deg",
        "chattering",
        "saturation",
        "feasible",
    ]
    a, b = (f[cols].sort_values(["controller", "trial"]).reset_index(drop=True) for f in frames)
    pd.testing.assert_frame_equal(a, b)
    assert len(a) == 22  # exactly the target per controller, plus one paper baseline each
    base = frames[0][frames[0]["is_paper"]]
    assert base["trial"].tolist() == [-1, -1] and set(base["state"]) == {"BASELINE"}
    assert base["eta2"].tolist() == [5e10, 1e9]  # the paper's gains, η2 outside the range


@pytest.mark.parametrize("sampler", ["tpe", "random", "gp"])
def test_other_samplers(tmp_path: Path, sampler: str) -> None:
    if sampler == "gp":
        pytest.importorskip("torch", reason="optuna's GPSampler needs PyTorch (extra 'gp')")
    path = write_tiny(tmp_path, trials=6, controllers='["stabc"]')
    path.write_text(
        path.read_text().replace("[simulation]", f'sampler = "{sampler}"\n\n[simulation]')
    )
    s = tune(load_study(path), TuneOptions(results_root=str(tmp_path / "r")), quiet=True)
    assert s.counts["stabc"][0] == 6
    trials = load_results(tmp_path / "r" / "tiny").trials
    trials = trials[trials["state"].isin(["COMPLETE", "PRUNED"])]  # PRUNED: diverged
    assert trials["eta2"].nunique() == 6  # the sampler proposed distinct points


def test_gp_without_torch_is_a_clear_error(tmp_path: Path) -> None:
    try:
        import torch  # noqa: F401

        pytest.skip("PyTorch is installed, so the GP sampler is available")
    except ImportError:
        pass
    path = write_tiny(tmp_path, trials=2)
    path.write_text(path.read_text().replace("[simulation]", 'sampler = "gp"\n\n[simulation]'))
    with pytest.raises(ConfigError, match="PyTorch"):
        tune(load_study(path), TuneOptions(results_root=str(tmp_path / "r")), quiet=True)
    assert not (tmp_path / "r").exists()  # refused before anything was written


def test_sampler_seeds_differ_per_worker_and_resume() -> None:
    seeds = {sampler_seed(7, c, w, n) for c in ("bsmc", "stabc") for w in range(4) for n in (0, 32)}
    assert len(seeds) == 16
    assert sampler_seed(7, "stabc", 0, 0) == sampler_seed(7, "stabc", 0, 0)


def test_results_files_and_target_is_total(tmp_path: Path) -> None:
    path = write_tiny(tmp_path, trials=6)
    root = str(tmp_path / "res")
    tune(load_study(path), TuneOptions(results_root=root), quiet=True)
    s2 = tune(load_study(path), TuneOptions(results_root=root), quiet=True)  # nothing to add
    assert {c: n for c, (n, _) in s2.counts.items()} == {"bsmc": 6, "stabc": 6}
    res = load_results(Path(root) / "tiny")
    assert len(res.trials) == 14  # 6 trials per controller and one paper baseline each
    assert set(res.meta) >= {"config", "seed", "scenario_digest", "versions", "bounds"}
    assert res.meta["scenario_digest"] == res.scenarios.digest()
    for f in ("trials.parquet", "trials.csv", "scenarios.parquet", "study.json", "study.db"):
        assert (Path(root) / "tiny" / f).is_file()


def test_trials_table_is_what_the_storage_holds(tmp_path: Path) -> None:
    """trials.parquet is built from the worker's in-memory copies: it must equal the table
    built by reading every trial back from the storage (a fresh run, then a resume)."""
    path = write_tiny(tmp_path, trials=6)
    root = tmp_path / "res"
    for n in (6, 10):
        tune(load_study(path), TuneOptions(results_root=str(root), trials=n), quiet=True)
        url = f"sqlite:///{root / 'tiny' / 'study.db'}"
        studies = {
            c: optuna.load_study(study_name=f"tiny/{c}", storage=url) for c in ("bsmc", "stabc")
        }
        stored = trials_frame(studies)
        written = pd.read_parquet(root / "tiny" / "trials.parquet")
        assert len(written) == 2 * n + 2
        pd.testing.assert_frame_equal(written, stored, check_exact=True)


def test_resume_with_changed_evaluation_is_refused(tmp_path: Path) -> None:
    path = write_tiny(tmp_path, trials=4, controllers='["bsmc"]')
    root = str(tmp_path / "res")
    tune(load_study(path), TuneOptions(results_root=root), quiet=True)
    path.write_text(path.read_text() + '\n[objectives]\nnames = ["rms_error_deg"]\n')
    with pytest.raises(ConfigError, match="evaluated differently"):
        tune(load_study(path), TuneOptions(results_root=root, trials=8), quiet=True)


def test_infeasible_paper_constraint_completes(tmp_path: Path) -> None:
    """±50 % Δf makes the paper's inequality demand η2 ≳ 1e14 at ε ≤ 0.5: none within η2 ≤ 1e10.

    (With ε in a window around √(δ2/2) the printed bound turns negative and any η2 passes, so
    the ranges keep ε = η3/(2η2) ≤ 0.5.)
    """
    path = write_tiny(
        tmp_path, trials=8, controllers='["stabc"]', df_lo=-0.5, df_hi=0.5, constraint="paper"
    )
    extra = '\n[search.stabc]\neta2 = [1e8, 1e10, "log"]\neta3 = [1e4, 1e8, "log"]\n'
    text = path.read_text() + extra
    path.write_text(text)
    root = tmp_path / "res"
    proc = subprocess.run(
        ehstune_cmd("tune", str(path), "--results", str(root), "--quiet"),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    assert "stabc: 8 evaluated trials, 0 feasible" in proc.stdout
    assert "no trial is feasible" in proc.stdout
    res = load_results(root / "tiny")
    assert not res.trials["feasible"].any()
    assert (res.trials["margin_paper"] < 0).all()  # the paper baseline's too


def test_lmi_constraint_has_feasible_front(tmp_path: Path) -> None:
    path = write_tiny(
        tmp_path,
        trials=24,
        population=8,
        controllers='["stabc"]',
        df_lo=-0.5,
        df_hi=0.5,
        constraint="lmi",
    )
    s = tune(load_study(path), TuneOptions(results_root=str(tmp_path / "r")), quiet=True)
    assert s.counts["stabc"][1] > 0


@pytest.mark.slow
def test_sigkill_and_resume(tmp_path: Path) -> None:
    target = 24
    path = write_tiny(tmp_path, trials=target, population=4, duration=0.3)
    root = tmp_path / "res"
    db = root / "tiny" / "study.db"
    url = f"sqlite:///{db}"
    cmd = ehstune_cmd("tune", str(path), "--results", str(root), "--quiet")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    names = ("tiny/bsmc", "tiny/stabc")

    def complete() -> dict[tuple[str, int], tuple[float, ...]]:
        out = {}
        for name in names:
            st = states(url, name)  # evaluated: COMPLETE, and PRUNED (diverged, no values)
            done = st.get("COMPLETE", []) + st.get("PRUNED", [])
            out.update({(name, t.number): tuple(t.values or ()) for t in done})
        return out

    # Polled read-only: opening the file through optuna while the tuner creates its schema
    # raced it (optuna creates missing tables on open; CI once failed "table study_directions
    # already exists"). The controllers are tuned one after the other, each in a second or two.
    while time.monotonic() < deadline:
        time.sleep(0.01)
        if proc.poll() is not None:
            pytest.fail(f"tune finished before it could be killed: {proc.stderr.read()!r}")
        if sum(count_complete(db, name) for name in names) >= 8:
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    before = complete()
    assert 8 <= len(before) < 2 * target, "the kill must land mid-way"
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    for name in names:
        st = states(url, name)
        assert len(st["COMPLETE"]) + len(st.get("PRUNED", [])) == target
        assert "RUNNING" not in st and "WAITING" not in st
    after = complete()
    assert all(after[k] == v for k, v in before.items())  # nothing completed was lost
    res = load_results(root / "tiny")
    assert res.trials["state"].isin(["COMPLETE", "PRUNED"]).sum() == 2 * target


@pytest.mark.slow
def test_four_workers_on_postgresql(tmp_path: Path) -> None:
    url = os.environ.get("EHSTUNE_TEST_PG_URL")
    if not url:
        pytest.skip("EHSTUNE_TEST_PG_URL is not set (.ci/run sets it to the local PostgreSQL)")
    name = f"pgtest_{uuid.uuid4().hex[:10]}"
    path = write_tiny(tmp_path, name=name, trials=24, population=3)
    try:
        proc = subprocess.run(
            ehstune_cmd(
                "tune",
                str(path),
                "--storage",
                url,
                "--workers",
                "4",
                "--results",
                str(tmp_path / "res"),
                "--quiet",
            ),
            capture_output=True,
            text=True,
            timeout=900,
        )
        assert proc.returncode == 0, proc.stderr
        for c in ("bsmc", "stabc"):
            st = states(url, f"{name}/{c}")
            done = st["COMPLETE"] + st.get("PRUNED", [])
            assert len(done) == 24
            assert set(st) <= {"COMPLETE", "PRUNED", "FAIL"}
            # workers are seeded apart; identically seeded ones would repeat each other's whole
            # first generation (12 proposals, 3 distinct). NSGA-II children may still repeat.
            params = {tuple(sorted(t.params.items())) for t in done}
            assert len(params) >= 18, f"{24 - len(params)} duplicated proposals"
    finally:
        for c in ("bsmc", "stabc"):
            try:
                optuna.delete_study(study_name=f"{name}/{c}", storage=url)
            except KeyError:
                pass


def test_study_attributes_are_written_once_and_checked(tmp_path: Path) -> None:
    """Each study holds its objective, gain and constraint names, optuna's metric names and the
    evaluation digest after a run (written in one transaction per study); a resume writes
    none of them again, and a refused resume (another digest) writes nothing."""
    import sqlalchemy
    from sqlalchemy.engine import Engine

    from ehstune.controllers import get
    from ehstune.tune.evaluation import constraint_keys

    path = write_tiny(tmp_path, trials=3, controllers='["bsmc", "stabc"]')
    root = str(tmp_path / "res")
    study = load_study(path)
    tune(study, TuneOptions(results_root=root), quiet=True)
    url = f"sqlite:///{tmp_path / 'res' / 'tiny' / 'study.db'}"
    before: dict[str, dict[str, object]] = {}
    for c in ("bsmc", "stabc"):
        s = optuna.load_study(study_name=f"tiny/{c}", storage=url)
        assert s.metric_names == list(study.objectives.names)
        assert s.user_attrs["objectives"] == list(study.objectives.names)
        assert s.user_attrs["gain_names"] == list(get(c).gain_names)
        assert s.user_attrs["constraint_names"] == constraint_keys(study, c)
        assert len(s.user_attrs["evaluation_digest"]) == 64
        before[c] = s.user_attrs
    writes: list[str] = []

    def _count(conn: object, cur: object, stmt: str, *args: object) -> None:
        if stmt.lstrip().upper().startswith(("INSERT INTO STUDY", "UPDATE STUDY")):
            writes.append(stmt)

    sqlalchemy.event.listen(Engine, "before_cursor_execute", _count)
    try:
        tune(study, TuneOptions(results_root=root), quiet=True)  # target reached: a resume
        assert writes == []
        path.write_text(path.read_text() + '\n[objectives]\nnames = ["rms_error_deg"]\n')
        with pytest.raises(ConfigError, match="'tiny/bsmc' evaluated differently"):
            tune(load_study(path), TuneOptions(results_root=root), quiet=True)
        assert writes == []
    finally:
        sqlalchemy.event.remove(Engine, "before_cursor_execute", _count)
    for c in ("bsmc", "stabc"):
        s = optuna.load_study(study_name=f"tiny/{c}", storage=url)
        assert s.user_attrs == before[c]
