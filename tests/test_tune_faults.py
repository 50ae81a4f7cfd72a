"""Fault injection (issue 10): kill -9 the tuner at many moments, then resume.

Each round runs ``ehstune tune`` with a slightly higher target and kills it with SIGKILL: while
it writes the results (a temporary results file is seen), right after it created a trial
(inside ``ask``, before the first heartbeat), or after a seeded random delay, which lands in
start-up, storage creation, the baseline, batches, ``tell`` and waiting for stale trials. The
moments are observed from outside; there are no test hooks in the library. After every kill:
no COMPLETE trial is lost or changed (values and parameters by trial number), the paper
baseline once stored never changes, no process of the run is left (with ``--workers`` the
workers die with their parent) and an existing results directory loads.
A final resume must reach exactly the target with nothing RUNNING or WAITING.
"""

from __future__ import annotations

import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import optuna
import pytest
import sqlalchemy
from tuning_helpers import alive, by_state, children, cli, evaluated, write_study

from ehstune.tune.baseline import BASELINE
from ehstune.tune.results import load_results

ROUNDS = 20
#: Random kill delays are uniform in [0, SPREAD × the wall time of a first, unkilled run], so
#: they cover start-up to the end on a fast or a loaded machine alike.
SPREAD = 1.0
Snapshot = dict[tuple[str, int], tuple[tuple[float, ...], tuple[tuple[str, float], ...]]]


def _snapshot(url: str, name: str, controllers: tuple[str, ...]) -> tuple[Snapshot, dict[str, Any]]:
    """COMPLETE trials (values, params) by (controller, number) and the baseline records."""
    snap: Snapshot = {}
    base: dict[str, Any] = {}
    for c in controllers:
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


def _n_trials(engine: sqlalchemy.Engine, name: str) -> int:
    """Trial rows of every ``<name>/*`` study, read with plain SQL (0 before the schema)."""
    q = sqlalchemy.text(
        "SELECT count(*) FROM trials JOIN studies ON trials.study_id = studies.study_id "
        "WHERE studies.study_name LIKE :n"
    )
    try:
        with engine.connect() as conn:
            return int(conn.execute(q, {"n": f"{name}/%"}).scalar_one())
    except sqlalchemy.exc.DBAPIError:
        return 0


def _tmp_files(d: Path) -> set[str]:
    return {f for f in os.listdir(d) if f.endswith(".tmp")} if d.is_dir() else set()


def _await_phase(
    proc: subprocess.Popen[str], phase: str, engine: sqlalchemy.Engine, name: str, out: Path
) -> bool:
    """Wait (≤ 120 s) until the run is in ``phase``: ``ask`` (a new trial row appeared) or
    ``write`` (a temporary results file exists); False if it ended first."""
    n0 = _n_trials(engine, name) if phase == "ask" else 0
    old = _tmp_files(out)  # left by an earlier kill while writing: not this run's
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        if phase == "ask" and _n_trials(engine, name) > n0:
            return True
        if phase == "write" and _tmp_files(out) - old:
            return True
        time.sleep(0.002 if phase == "write" else 0.01)
    return proc.poll() is None


def _kill(proc: subprocess.Popen[str], group: bool) -> None:
    """SIGKILL the tuner (``group``: with its workers) and wait until none of them is left."""
    family = _descendants(proc.pid)
    if group:
        os.killpg(proc.pid, signal.SIGKILL)
    else:
        os.kill(proc.pid, signal.SIGKILL)  # the workers must die with it by themselves
    proc.communicate()
    deadline = time.monotonic() + 60
    while any(alive(p) for p in family) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(alive(p) for p in family), f"orphans {family}"


def _run_rounds(
    tmp: Path,
    storage: str | None,
    workers: int,
    controllers: tuple[str, ...],
    phases: tuple[str, ...],
) -> dict[str, int]:
    """``ROUNDS`` runs killed with SIGKILL (some finish first), then the final resume.

    Rounds cycle through ``phases``, the kill moments: ``write`` (during the results write),
    ``ask`` (right after a trial is created; the whole process group, workers included) and
    ``random`` (a delay in [0, SPREAD × the wall time of a first, unkilled run]; the parent
    only). Returns how many rounds survived, were killed at each moment, or finished first.
    """
    name = f"fi_{uuid.uuid4().hex[:8]}"
    listed = "[" + ", ".join(f'"{c}"' for c in controllers) + "]"
    path = write_study(tmp, name=name, trials=6, population=4, controllers=listed, duration=0.15)
    root = tmp / "res"
    url = storage or f"sqlite:///{root / name / 'study.db'}"
    # Polling must never create the SQLite file or its schema: a read-only URI.
    db = root / name / "study.db"
    engine = sqlalchemy.create_engine(storage or f"sqlite:///file:{db}?mode=ro&uri=true")
    base_cmd = cli("tune", str(path), "--results", str(root), "--quiet")
    if storage:
        base_cmd += ["--storage", storage]
    if workers > 1:
        base_cmd += ["--workers", str(workers)]
    rng = random.Random(20240610)
    t0 = time.monotonic()
    first = subprocess.run([*base_cmd, "--trials", "6"], capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    scale = SPREAD * (time.monotonic() - t0)
    tally = {"survived": 0, "write": 0, "ask": 0, "random": 0, "finished": 0}
    target, (before, base0) = 6, _snapshot(url, name, controllers)
    for r in range(ROUNDS):
        target += 2
        proc = subprocess.Popen(
            [*base_cmd, "--trials", str(target)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        phase = phases[r % len(phases)]
        if phase == "random":
            try:
                proc.wait(timeout=rng.uniform(0.0, scale))
            except subprocess.TimeoutExpired:
                pass
            hit = proc.poll() is None
        else:
            hit = _await_phase(proc, phase, engine, name, root / name)
        if hit:
            _kill(proc, group=phase == "ask")
            tally[phase] += 1
        else:
            _, err = proc.communicate(timeout=600)
            assert proc.returncode == 0, f"round {r}: {err}"
            tally["finished"] += 1
        after, base = _snapshot(url, name, controllers)
        lost = {k for k, v in before.items() if after.get(k) != v}
        assert not lost, f"round {r}: COMPLETE trials lost or changed: {sorted(lost)}"
        assert all(base.get(c) == rec for c, rec in base0.items()), f"round {r}: baseline changed"
        if (root / name / "study.json").exists():
            load_results(root / name)  # a kill while writing leaves the previous files whole
        before, base0 = after, base
        tally["survived"] += 1
    engine.dispose()
    final = subprocess.run(
        [*base_cmd, "--trials", str(target)], capture_output=True, text=True, timeout=600
    )
    assert final.returncode == 0, final.stderr
    for c in controllers:
        st = by_state(url, f"{name}/{c}")
        assert evaluated(st) == target, c
        assert set(st) <= {"COMPLETE", "PRUNED", "FAIL"}, sorted(st)
    after, base = _snapshot(url, name, controllers)
    assert all(after.get(k) == v for k, v in before.items())
    assert set(base) == set(controllers)  # all have paper gains
    res = load_results(root / name)
    paper = res.trials[res.trials["is_paper"]]
    assert sorted(paper["controller"]) == sorted(controllers)
    assert set(paper["state"]) == {"BASELINE"}
    assert res.trials["state"].isin(["COMPLETE", "PRUNED"]).sum() == len(controllers) * target
    if storage:
        for c in controllers:
            optuna.delete_study(study_name=f"{name}/{c}", storage=storage)
    return tally


@pytest.mark.slow
def test_kill9_rounds_on_sqlite(tmp_path: Path) -> None:
    tally = _run_rounds(tmp_path, None, 1, ("bsmc", "stabc"), ("write", "ask", "random", "random"))
    print(f"fault injection, SQLite, 1 worker: {tally}")
    assert tally["survived"] == ROUNDS and tally["write"] + tally["ask"] >= ROUNDS // 4


@pytest.mark.slow
def test_kill9_rounds_on_postgresql_with_workers(tmp_path: Path) -> None:
    url = os.environ.get("EHSTUNE_TEST_PG_URL")
    if not url:
        pytest.skip("EHSTUNE_TEST_PG_URL is not set (.ci/run sets it to the local PostgreSQL)")
    # One controller and few write kills (the write does not depend on the storage): a round
    # with workers starts three interpreters.
    phases = ("ask", "random", "random", "write", "random", "ask", "random", "random", "random")
    tally = _run_rounds(tmp_path, url, 2, ("bsmc",), phases)
    print(f"fault injection, PostgreSQL, 2 workers: {tally}")
    assert tally["survived"] == ROUNDS and tally["ask"] >= 3


#: Runs ``ehstune`` (argv[2:]) and SIGKILLs itself right after the argv[1]-th CREATE statement
#: any engine executes, or with ``legacy`` first creates the schema the way optuna alone does
#: (each CREATE committed by itself), killed the same way: the moment is exact, and the library
#: has no hook for it.
_KILL_AT_CREATE = """
import os, signal, sys
import sqlalchemy
from sqlalchemy import event
n, seen = int(sys.argv[1]), [0]
@event.listens_for(sqlalchemy.engine.Engine, "after_cursor_execute")
def _kill(conn, cursor, statement, *args):
    if statement.lstrip().upper().startswith("CREATE"):
        seen[0] += 1
        if seen[0] == n:
            os.kill(os.getpid(), signal.SIGKILL)
if sys.argv[2] == "legacy":
    import optuna
    optuna.storages.RDBStorage(sys.argv[3])
    sys.exit(0)
from ehstune.cli import main
sys.exit(main(sys.argv[2:]))
"""


def _schema(db: Path) -> set[str]:
    if not db.exists():
        return set()
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as conn:
        rows = conn.execute("SELECT name FROM sqlite_master WHERE name NOT LIKE 'sqlite_%'")
        return {n for (n,) in rows}


@pytest.mark.slow
def test_kill9_while_the_schema_is_created(tmp_path: Path) -> None:
    """Issue 19, item 7: ``ehstune tune`` killed after each of several CREATE statements of a
    new SQLite storage leaves no schema or a whole one, and the next run tunes on it; a schema
    half-made by optuna itself (a table without its unique index) is repaired on open."""
    from optuna.storages._rdb import models

    name = f"fc_{uuid.uuid4().hex[:8]}"
    path = write_study(tmp_path, name=name, trials=4, population=2, duration=0.1)
    root = tmp_path / "res"
    db = root / name / "study.db"
    argv = ["tune", str(path), "--results", str(root), "--quiet"]
    tables = {t.name for t in models.BaseModel.metadata.sorted_tables}
    indexes = {str(i.name) for t in models.BaseModel.metadata.sorted_tables for i in t.indexes}
    whole = tables | indexes
    n_creates = len(whole)  # optuna's own alembic stamp comes after these
    kills = 0
    # the first table without its index, a table with it, the last CREATE of the schema, and
    # optuna's version stamp after it (tests/test_storage.py kills after every CREATE)
    for n in (1, 2, n_creates, n_creates + 1):
        p = subprocess.run(
            [sys.executable, "-c", _KILL_AT_CREATE, str(n), *argv],
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert p.returncode == -signal.SIGKILL, (n, p.returncode, p.stderr)
        kills += 1
        left = _schema(db) - {"alembic_version"}
        assert left in (set(), whole), (n, sorted(whole - left))
        assert (
            _n_trials(sqlalchemy.create_engine(f"sqlite:///file:{db}?mode=ro&uri=true"), name) == 0
        )
    final = subprocess.run(cli(*argv), capture_output=True, text=True, timeout=600)
    assert final.returncode == 0, final.stderr
    assert len(by_state(f"sqlite:///{db}", f"{name}/bsmc")["COMPLETE"]) == 4
    # optuna alone (no ehstune) killed after CREATE TABLE studies, before its unique index
    legacy = root / "legacy.db"
    p = subprocess.run(
        [sys.executable, "-c", _KILL_AT_CREATE, "1", "legacy", f"sqlite:///{legacy}"],
        capture_output=True,
        timeout=600,
    )
    assert p.returncode == -signal.SIGKILL and _schema(legacy) == {"studies"}
    resumed = subprocess.run(
        cli(*argv, "--storage", f"sqlite:///{legacy}"), capture_output=True, text=True, timeout=600
    )
    assert resumed.returncode == 0, resumed.stderr
    assert whole <= _schema(legacy)  # ix_studies_study_name included
    assert len(by_state(f"sqlite:///{legacy}", f"{name}/bsmc")["COMPLETE"]) == 4
    print(f"fault injection, schema creation: {kills} kills, all or nothing")
