"""Fault injection (issue 10): kill -9 the tuner at random moments, then resume.

Each round runs ``ehstune tune`` with a slightly higher target and kills it with SIGKILL after a
random wall-clock delay (seeded), so over the rounds the kill lands in every phase: start-up,
storage creation, the baseline, ``ask``, a batch, ``tell``, waiting for stale trials and
writing the results (a round that finishes first writes them). There are no test hooks in the
library. After every kill: no COMPLETE trial is lost or changed (values and parameters by trial
number), the paper baseline once stored never changes, no process of the run is left (with
``--workers`` the workers die with their parent) and an existing results directory loads.
A final resume must reach exactly the target with nothing RUNNING or WAITING.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import time
import uuid
from pathlib import Path
from typing import Any

import optuna
import pytest
from tuning_helpers import alive, by_state, children, cli, write_study

from ehstune.tune.baseline import BASELINE
from ehstune.tune.results import load_results

ROUNDS = 20
#: Kill delays are uniform in [0, SPREAD × the wall time of a first, unkilled run], so they
#: cover start-up to the final write on a fast or a loaded machine alike.
SPREAD = 1.0
CONTROLLERS = ("bsmc", "stabc")
Snapshot = dict[tuple[str, int], tuple[tuple[float, ...], tuple[tuple[str, float], ...]]]


def _snapshot(url: str, name: str) -> tuple[Snapshot, dict[str, Any]]:
    """COMPLETE trials (values, params) by (controller, number) and the baseline records."""
    snap: Snapshot = {}
    base: dict[str, Any] = {}
    for c in CONTROLLERS:
        try:
            s = optuna.load_study(study_name=f"{name}/{c}", storage=url)
        except KeyError:  # not created yet
            continue
        if BASELINE in s.user_attrs:
            base[c] = s.user_attrs[BASELINE]
        for t in by_state(url, f"{name}/{c}").get("COMPLETE", []):
            snap[(c, t.number)] = (tuple(t.values), tuple(sorted(t.params.items())))
    return snap, base


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        kids = children(todo.pop())
        out += kids
        todo += kids
    return out


def _run_rounds(tmp: Path, storage: str | None, workers: int) -> tuple[int, int]:
    """``ROUNDS`` runs killed at random (some finish first) and the final resume; returns
    (rounds survived, rounds killed)."""
    name = f"fi_{uuid.uuid4().hex[:8]}"
    path = write_study(
        tmp, name=name, trials=6, population=4, controllers='["bsmc", "stabc"]', duration=0.15
    )
    root = tmp / "res"
    url = storage or f"sqlite:///{root / name / 'study.db'}"
    base_cmd = cli("tune", str(path), "--results", str(root), "--quiet")
    if storage:
        base_cmd += ["--storage", storage]
    if workers > 1:
        base_cmd += ["--workers", str(workers)]
    rng = random.Random(20240610)
    t0 = time.monotonic()  # an unkilled first run sets the time scale of the kills
    first = subprocess.run([*base_cmd, "--trials", "6"], capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    scale = SPREAD * (time.monotonic() - t0)
    survived, killed, target, (before, base0) = 0, 0, 6, _snapshot(url, name)
    for r in range(ROUNDS):
        target += 2
        proc = subprocess.Popen(
            [*base_cmd, "--trials", str(target)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        try:
            _, err = proc.communicate(timeout=rng.uniform(0.0, scale))
            assert proc.returncode == 0, f"round {r}: {err}"
        except subprocess.TimeoutExpired:
            killed += 1
            family = _descendants(proc.pid)
            os.kill(proc.pid, signal.SIGKILL)
            proc.communicate()
            deadline = time.monotonic() + 60
            while any(alive(p) for p in family) and time.monotonic() < deadline:
                time.sleep(0.1)
            assert not any(alive(p) for p in family), f"round {r}: orphans {family}"
        after, base = _snapshot(url, name)
        lost = {k for k, v in before.items() if after.get(k) != v}
        assert not lost, f"round {r}: COMPLETE trials lost or changed: {sorted(lost)}"
        assert all(base.get(c) == rec for c, rec in base0.items()), f"round {r}: baseline changed"
        if (root / name / "study.json").exists():
            load_results(root / name)  # a kill while writing leaves the previous files whole
        before, base0 = after, base
        survived += 1
    final = subprocess.run(
        [*base_cmd, "--trials", str(target)], capture_output=True, text=True, timeout=600
    )
    assert final.returncode == 0, final.stderr
    for c in CONTROLLERS:
        st = by_state(url, f"{name}/{c}")
        assert len(st["COMPLETE"]) == target, c
        assert set(st) <= {"COMPLETE", "FAIL"}, sorted(st)
    after, base = _snapshot(url, name)
    assert all(after.get(k) == v for k, v in before.items())
    assert set(base) == set(CONTROLLERS)  # both have paper gains
    res = load_results(root / name)
    paper = res.trials[res.trials["is_paper"]]
    assert sorted(paper["controller"]) == sorted(CONTROLLERS)
    assert set(paper["state"]) == {"BASELINE"}
    assert (res.trials["state"] == "COMPLETE").sum() == len(CONTROLLERS) * target
    if storage:
        for c in CONTROLLERS:
            optuna.delete_study(study_name=f"{name}/{c}", storage=storage)
    return survived, killed


@pytest.mark.slow
def test_kill9_rounds_on_sqlite(tmp_path: Path) -> None:
    n, killed = _run_rounds(tmp_path, None, 1)
    print(f"fault injection, SQLite, 1 worker: {n} rounds survived ({killed} killed by -9)")
    assert n == ROUNDS and killed >= ROUNDS // 3


@pytest.mark.slow
def test_kill9_rounds_on_postgresql_with_workers(tmp_path: Path) -> None:
    url = os.environ.get("EHSTUNE_TEST_PG_URL")
    if not url:
        pytest.skip("EHSTUNE_TEST_PG_URL is not set (.ci/run sets it to the local PostgreSQL)")
    n, killed = _run_rounds(tmp_path, url, 2)
    print(f"fault injection, PostgreSQL, 2 workers: {n} rounds survived ({killed} killed by -9)")
    assert n == ROUNDS and killed >= ROUNDS // 3
