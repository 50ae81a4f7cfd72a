"""``--workers K`` stores the same trials as one worker, also on a loaded machine (issue 20).

The tuner asks each generation in order, shares its evaluations out to the worker processes
and stores the results in the order asked, so the trials (parameters, values, constraints,
the info record but its wall-time share) are bit-identical whatever K is; and no live trial is
ever failed as stale, however slow the machine.
"""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import optuna
import pytest
from tuning_helpers import cli, write_study

from ehstune.tune.batchwrite import publish
from ehstune.tune.mirror import Mirror
from ehstune.tune.stale import WORKER, WORKER_START, owner_alive, owner_attrs
from ehstune.tune.workers import shares

OWNER = {WORKER, WORKER_START}


@contextmanager
def _busy() -> Iterator[None]:
    """A process spinning on a core beside the test (artificial load)."""
    p = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        yield
    finally:
        p.kill()
        p.wait()


def _trials(url: str, name: str, controllers: tuple[str, ...]) -> dict[Any, Any]:
    out = {}
    for c in controllers:
        s = optuna.load_study(study_name=f"{name}/{c}", storage=url)
        for t in s.get_trials(deepcopy=False):
            info = dict(t.user_attrs.get("ehstune") or {})
            info.pop("duration_s")
            sys_attrs = {k: v for k, v in t.system_attrs.items() if k not in OWNER}
            out[(c, t.number)] = (t.state.name, t.values, t.params, info, sys_attrs)
    return out


def _tune(path: Path, root: Path, workers: int, storage: str | None) -> None:
    cmd = cli("tune", str(path), "--results", str(root), "--quiet", "--workers", str(workers))
    if storage:
        cmd += ["--storage", storage]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr


def _check_workers_match_one(tmp_path: Path, storage: str | None) -> None:
    controllers = ("bsmc", "stabc")
    runs = {}
    for workers in (1, 2):
        name = f"w{workers}_{uuid.uuid4().hex[:8]}"
        path = write_study(
            tmp_path, name=name, trials=10, population=5, controllers='["bsmc", "stabc"]'
        )
        root = tmp_path / f"res{workers}"
        url = storage or f"sqlite:///{root / name / 'study.db'}"
        try:
            with _busy():
                _tune(path, root, workers, storage)
            runs[workers] = _trials(url, name, controllers)
        finally:
            if storage:
                for c in controllers:
                    optuna.delete_study(study_name=f"{name}/{c}", storage=storage)
    one, two = runs[1], runs[2]
    assert len(one) == 20 and {v[0] for v in one.values()} <= {"COMPLETE", "PRUNED"}  # no FAIL
    assert two == one


def test_two_workers_store_the_trials_of_one_under_load(tmp_path: Path) -> None:
    _check_workers_match_one(tmp_path, None)


def test_two_workers_store_the_trials_of_one_on_postgresql(tmp_path: Path) -> None:
    url = os.environ.get("EHSTUNE_TEST_PG_URL")
    if not url:
        pytest.skip("EHSTUNE_TEST_PG_URL is not set (.ci/run sets it to the local PostgreSQL)")
    _check_workers_match_one(tmp_path, url)


def test_shares_are_contiguous_and_in_order() -> None:
    assert shares(7, 3) == [slice(0, 3), slice(3, 5), slice(5, 7)]
    assert shares(2, 4) == [slice(0, 1), slice(1, 2)]


def test_owner_liveness() -> None:
    me = owner_attrs()
    assert owner_alive(str(me[WORKER]), int(me[WORKER_START])) is True
    assert owner_alive(str(me[WORKER]), int(me[WORKER_START]) + 1) is False  # a reused pid
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    host = str(me[WORKER]).rpartition(":")[0]
    assert owner_alive(f"{host}:{dead.stdout.strip()}", 0) is False
    assert owner_alive("another-host:1", 0) is None


def test_a_result_for_a_trial_failed_elsewhere_is_left_alone(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'x.db'}"
    optuna.create_study(storage=url, study_name="x")
    storage = optuna.storages.RDBStorage(url)
    m = Mirror(storage, "x")
    a, b = m.ask(2, owner_attrs())
    for t in (a, b):
        t.suggest_float("p", 0.0, 1.0)
    assert m.publish([a, b]) == set()
    storage.set_trial_state_values(b._trial_id, optuna.trial.TrialState.FAIL)  # elsewhere
    m.study.tell(a, 1.0)
    m.study.tell(b, 2.0)
    assert m.publish([a, b]) == {b._trial_id}
    got = optuna.load_study(study_name="x", storage=url).get_trials(deepcopy=False)
    assert [(t.state.name, t.values, t.params) for t in got] == [
        ("COMPLETE", [1.0], {"p": a.params["p"]}),
        ("FAIL", None, {"p": b.params["p"]}),
    ]
    assert publish(storage, m.study_id, [], {}) == set()
