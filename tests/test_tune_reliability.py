"""Tuning reliability (issue 10): stale trials, the paper baseline, signals, storage faults."""

from __future__ import annotations

import ast
import datetime as dt
import hashlib
import logging
import os
import signal
import sqlite3
import subprocess
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import optuna
import pytest
from optuna.trial import TrialState
from tuning_helpers import alive, by_state, children, cli, count_complete, evaluated, write_study

from ehstune.errors import ConfigError, EhstuneError
from ehstune.study import load_study
from ehstune.tune.baseline import BASELINE, baseline_gains
from ehstune.tune.loop import fail_unfinished
from ehstune.tune.results import load_results, write_results
from ehstune.tune.runner import TuneOptions, tune
from ehstune.tune.stale import FAIL_REASON, WORKER

TUNE_DIR = Path(__file__).resolve().parents[1] / "ehstune" / "tune"


def _add_running(url: str, name: str, started_ago_s: float) -> int:
    """A RUNNING trial with no heartbeat row, as a kill between ask() and the first heartbeat
    leaves it; returns its number."""
    storage = optuna.storages.RDBStorage(url)
    sid = storage.get_study_id_from_name(name)
    tmpl = optuna.trial.create_trial(state=TrialState.RUNNING)
    tmpl.datetime_start = dt.datetime.now() - dt.timedelta(seconds=started_ago_s)
    tid = storage.create_new_trial(sid, template_trial=tmpl)
    storage.set_trial_system_attr(tid, WORKER, "ghost:1")
    return storage.get_trial(tid).number


@pytest.mark.timeout(120)  # before the fix the resume waited forever
def test_running_trial_without_heartbeat_is_failed_and_waited_for_aloud(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_study(tmp_path, trials=4)
    root = tmp_path / "res"
    tune(load_study(path), TuneOptions(results_root=str(root)), quiet=True)
    url = f"sqlite:///{root / 'rel' / 'study.db'}"
    ghost = _add_running(url, "rel/bsmc", started_ago_s=3.0)
    capsys.readouterr()
    summary = tune(load_study(path), TuneOptions(results_root=str(root), trials=8), quiet=True)
    assert summary.counts["bsmc"][0] == 8
    err = capsys.readouterr().err
    assert "waiting for 1 RUNNING trial of worker ghost:1 (silent, stale in" in err
    st = by_state(url, "rel/bsmc")
    assert "RUNNING" not in st and "WAITING" not in st and evaluated(st) == 8
    (failed,) = (t for t in st["FAIL"] if t.number == ghost)
    assert failed.system_attrs[FAIL_REASON].startswith("stale: no heartbeat (none sent")
    row = load_results(root / "rel").trials.query(f"trial == {ghost}").iloc[0]
    assert row["state"] == "FAIL" and row["reason"].startswith("stale:")


def test_paper_baseline_is_stored_beside_the_study_not_as_a_trial(tmp_path: Path) -> None:
    # The study fixes eta1 (which the paper defines) and k2 (which it does not).
    path = write_study(tmp_path, trials=4, extra="\n[search.bsmc]\neta1 = 50.0\nk2 = 3.0\n")
    root = tmp_path / "res"
    tune(load_study(path), TuneOptions(results_root=str(root)), quiet=True)
    url = f"sqlite:///{root / 'rel' / 'study.db'}"
    s = optuna.load_study(study_name="rel/bsmc", storage=url)
    rec = s.user_attrs[BASELINE]
    assert rec["gains"] == {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 5e10, "k2": 3.0}
    assert all(t.params.get("eta2") != 5e10 for t in s.trials)  # not an (out-of-range) trial
    assert all("is_paper" not in t.user_attrs for t in s.trials)
    res = load_results(root / "rel")
    paper = res.trials[res.trials["is_paper"]]
    assert paper[["trial", "state"]].values.tolist() == [[-1, "BASELINE"]]
    assert paper.iloc[0]["rms_error_deg"] > 0 and paper.iloc[0]["eta2"] == 5e10
    # Idempotent: a resume keeps the record; a lost record is recomputed identically.
    tune(load_study(path), TuneOptions(results_root=str(root), trials=6), quiet=True)
    assert s.user_attrs[BASELINE]["duration_s"] == rec["duration_s"]
    with optuna.storages.RDBStorage(url).engine.begin() as conn:
        from sqlalchemy import text

        conn.execute(text("DELETE FROM study_user_attributes WHERE key = :k"), {"k": BASELINE})
    assert BASELINE not in s.user_attrs
    tune(load_study(path), TuneOptions(results_root=str(root), trials=6), quiet=True)
    again = s.user_attrs[BASELINE]
    assert again["metrics"] == rec["metrics"] and again["gains"] == rec["gains"]


def test_report_takes_the_paper_gains_from_the_baseline_and_keeps_it_off_fronts(
    tmp_path: Path,
) -> None:
    from ehstune.report.build import build_report

    path = write_study(tmp_path, trials=6, controllers='["bsmc", "stabc"]')
    root = tmp_path / "res"
    tune(load_study(path), TuneOptions(results_root=str(root)), quiet=True)
    rep = build_report(root / "rel")
    d = rep.data
    for r in d.controllers.values():
        assert r.paper is not None and int(r.paper["trial"]) == -1
        assert r.counts["trials"] == 6 and r.counts["complete"] == 6  # the baseline is no trial
        assert -1 not in set(r.front["trial"])
        assert r.recommended is None or int(r.recommended["trial"]) >= 0
    verdict = " ".join(rep.verdict)
    assert "The paper's BSMC gains" in verdict and "The paper's STABC gains" in verdict


def test_baseline_gains_without_paper_values_take_defaults(tmp_path: Path) -> None:
    study = load_study(write_study(tmp_path, extra="\n[search.bsmc]\nk2 = [0.0, 5.0]\n"))
    g = baseline_gains(study, "bsmc")
    assert g is not None and g.to_dict()["k2"] == 0.0  # a free gain: the controller's default


def test_fail_unfinished_never_fails_a_told_trial(tmp_path: Path) -> None:
    s = optuna.create_study(storage=f"sqlite:///{tmp_path / 'x.db'}", study_name="x")
    a, b = s.ask(), s.ask()
    a.suggest_float("x", 0.0, 1.0)
    s.tell(a, 1.0)
    assert fail_unfinished(s, [a, b], "interrupted by SIGINT") == 1
    states = [t.state for t in s.get_trials(deepcopy=False)]
    assert states == [TrialState.COMPLETE, TrialState.FAIL]
    assert s.trials[1].system_attrs[FAIL_REASON] == "interrupted by SIGINT"


def _wait_complete(db: Path, name: str, n: int, proc: subprocess.Popen[str]) -> None:
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if count_complete(db, name) >= n:
            return
        time.sleep(0.2)
    pytest.fail("tune made no progress")


@pytest.mark.parametrize(("sig", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_fails_the_round_and_exits_with_one_line(
    tmp_path: Path, sig: signal.Signals, status: int
) -> None:
    path = write_study(tmp_path, trials=400, duration=0.4)
    root = tmp_path / "res"
    url = f"sqlite:///{root / 'rel' / 'study.db'}"
    proc = subprocess.Popen(
        cli("tune", str(path), "--results", str(root), "--quiet"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    _wait_complete(root / "rel" / "study.db", "rel/bsmc", 4, proc)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == status, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"ehstune tune: interrupted by {sig.name}")
    st = by_state(url, "rel/bsmc")
    assert set(st) <= {"COMPLETE", "PRUNED", "FAIL"}
    reasons = {t.system_attrs[FAIL_REASON] for t in st.get("FAIL", [])}
    assert reasons <= {f"interrupted by {sig.name}"}
    trials = load_results(root / "rel").trials
    assert trials["state"].isin(["COMPLETE", "PRUNED"]).sum() == evaluated(st)  # written


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_workers_die_with_their_parent(tmp_path: Path, sig: signal.Signals) -> None:
    path = write_study(tmp_path, trials=400, duration=0.4)
    root = tmp_path / "res"
    url = f"sqlite:///{root / 'rel' / 'study.db'}"
    proc = subprocess.Popen(
        cli("tune", str(path), "--results", str(root), "--quiet", "--workers", "2"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    _wait_complete(root / "rel" / "study.db", "rel/bsmc", 4, proc)
    workers = children(proc.pid)
    assert len(workers) >= 2, workers  # multiprocessing may add a resource tracker
    os.kill(proc.pid, sig)
    _, err = proc.communicate(timeout=60)
    deadline = time.monotonic() + 30
    while any(alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(alive(w) for w in workers), "orphaned workers keep running"
    if sig == signal.SIGTERM:
        assert proc.returncode == 143 and "Traceback" not in err, err
    assert "RUNNING" not in by_state(url, "rel/bsmc")  # the workers failed their rounds


def test_in_memory_storage_is_refused(tmp_path: Path) -> None:
    study = load_study(write_study(tmp_path, trials=2))
    opts = TuneOptions(storage="sqlite:///:memory:", results_root=str(tmp_path / "r"))
    with pytest.raises(ConfigError, match="in-memory") as info:
        tune(study, opts, quiet=True)
    assert info.value.key == "storage"
    proc = subprocess.run(
        cli("tune", str(tmp_path / "rel.toml"), "--storage", "sqlite://", "--results", "r"),
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert proc.stderr.startswith("ehstune tune: error: --storage: 'sqlite://' is an in-memory")


def _digests(d: Path) -> dict[str, str]:
    """Digest of each file of ``d``; the SQLite lock file is left out: every run that opens
    the storage writes its holder line there (ehstune.tune.sqlitelock), by design."""
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(d.iterdir())
        if not p.name.endswith(".db.lock")
    }


def test_damaged_study_db_is_one_line_and_destroys_nothing(tmp_path: Path) -> None:
    path = write_study(tmp_path, trials=4)
    root = tmp_path / "res"
    cmd = cli("tune", str(path), "--results", str(root), "--quiet")
    subprocess.run(cmd, check=True, capture_output=True)  # exits: the WAL is checkpointed
    db = root / "rel" / "study.db"
    conn = sqlite3.connect(db)
    (page,) = conn.execute("SELECT rootpage FROM sqlite_master WHERE name = 'trials'").fetchone()
    (size,) = conn.execute("PRAGMA page_size").fetchone()
    conn.close()
    with open(db, "r+b") as fh:  # garbage over the root page of the `trials` table
        fh.seek((page - 1) * size)
        fh.write(b"\xa5" * size)
    before = _digests(root / "rel")
    proc = subprocess.run([*cmd, "--trials", "8"], capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "database disk image is malformed" in proc.stderr
    assert _digests(root / "rel") == before


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A 4 MiB tmpfs (root only), unmounted afterwards."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)]).returncode:
        pytest.skip("mounting a tmpfs needs root")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_read_only_results_root_is_one_line(tmp_path: Path, tmpfs: Path) -> None:
    path = write_study(tmp_path, trials=2)
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    proc = subprocess.run(
        cli("tune", str(path), "--results", str(tmpfs / "res"), "--quiet"),
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "--results: cannot create" in proc.stderr and "Read-only" in proc.stderr


def _fill(d: Path) -> None:
    with open(d / "filler", "wb", buffering=0) as fh:  # unbuffered: closing flushes nothing
        try:
            while True:
                fh.write(b"\0" * 65536)
                fh.flush()
        except OSError:
            pass


def test_disk_full_during_tune_keeps_previous_results(tmp_path: Path, tmpfs: Path) -> None:
    path = write_study(tmp_path, trials=4)
    root = tmpfs / "res"
    tune(load_study(path), TuneOptions(results_root=str(root)), quiet=True)
    _fill(tmpfs)
    before = {k: v for k, v in _digests(root / "rel").items() if not k.startswith("study.db")}
    proc = subprocess.run(
        cli("tune", str(path), "--results", str(root), "--trials", "8", "--quiet"),
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "full" in proc.stderr or "No space" in proc.stderr, proc.stderr
    after = _digests(root / "rel")
    assert not [n for n in after if n.endswith(".tmp")]
    assert {k: v for k, v in after.items() if k in before} == before
    (tmpfs / "filler").unlink()  # with space again the same command finishes the study
    s = tune(load_study(path), TuneOptions(results_root=str(root), trials=8), quiet=True)
    assert s.counts["bsmc"][0] == 8


def test_results_write_is_all_or_nothing(tmp_path: Path, tmpfs: Path) -> None:
    path = write_study(tmp_path, trials=2)
    root = tmp_path / "res"
    tune(load_study(path), TuneOptions(results_root=str(root)), quiet=True)
    res = load_results(root / "rel")
    out = tmpfs / "rel"
    write_results(out, res.study, res.trials, res.scenarios, res.meta)
    before = _digests(out)
    _fill(tmpfs)
    with pytest.raises(EhstuneError, match="No space left"):
        write_results(out, res.study, res.trials, res.scenarios, res.meta)
    (tmpfs / "filler").unlink()
    assert _digests(out) == before  # nothing replaced, no temporary file left
    outside = tmp_path / "elsewhere.csv"
    outside.write_text("mine\n")
    (out / "trials.csv").unlink()
    (out / "trials.csv").symlink_to(outside)
    with pytest.raises(EhstuneError, match="symbolic link"):
        write_results(out, res.study, res.trials, res.scenarios, res.meta)
    assert outside.read_text() == "mine\n"
    assert {k: v for k, v in _digests(out).items() if k != "trials.csv"} == {
        k: v for k, v in before.items() if k != "trials.csv"
    }


def test_library_errors_name_parameters_and_the_cli_names_flags(tmp_path: Path) -> None:
    study = load_study(write_study(tmp_path, trials=2))
    with pytest.raises(ConfigError) as info:
        tune(study, workers=0)
    assert info.value.key == "workers" and "--" not in str(info.value)
    for kw in ({"trials": 0}, {"seed": -1}):
        with pytest.raises(ConfigError) as info:
            TuneOptions(**kw)  # type: ignore[arg-type]
        assert info.value.key == next(iter(kw))
    proc = subprocess.run(
        cli("tune", str(tmp_path / "rel.toml"), "--workers", "0"), capture_output=True, text=True
    )
    assert proc.returncode == 2 and proc.stderr == "ehstune tune: error: --workers: must be >= 1\n"
    args = ("simulate", str(tmp_path / "rel.toml"), "--controller", "bsmc", "--set", "eta2")
    proc = subprocess.run(cli(*args), capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr == "ehstune simulate: error: --set: expected NAME=VALUE, got 'eta2'\n"


def test_tune_leaves_optuna_logging_and_warning_filters_alone(tmp_path: Path) -> None:
    study = load_study(write_study(tmp_path, trials=2))
    optuna.logging.set_verbosity(optuna.logging.DEBUG)
    filters = list(warnings.filters)
    try:
        tune(study, TuneOptions(results_root=str(tmp_path / "r")), quiet=True)
        assert optuna.logging.get_verbosity() == optuna.logging.DEBUG
        assert logging.getLogger("optuna").getEffectiveLevel() == logging.DEBUG
        assert list(warnings.filters) == filters
    finally:
        optuna.logging.set_verbosity(optuna.logging.INFO)


def _imports(path: Path) -> set[str]:
    """Modules of ehstune.tune imported by ``path`` (anywhere in it, relative or absolute)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level == 1:
                out |= {mod} if mod else {a.name for a in node.names}
            elif node.level == 0 and mod.startswith("ehstune.tune."):
                out.add(mod.split(".")[2])
    return {m.split(".")[0] for m in out}


def test_tune_package_import_graph_is_acyclic() -> None:
    mods = {p.stem: _imports(p) for p in TUNE_DIR.glob("*.py") if p.stem != "__init__"}
    state: dict[str, int] = {}

    def visit(m: str, trail: tuple[str, ...]) -> None:
        if state.get(m) == 2:
            return
        assert state.get(m) != 1, f"import cycle: {' -> '.join((*trail, m))}"
        state[m] = 1
        for dep in sorted(mods.get(m, set()) & set(mods)):
            visit(dep, (*trail, m))
        state[m] = 2

    for m in sorted(mods):
        visit(m, ())


def test_progress_names_the_trial_of_each_best_value(tmp_path: Path) -> None:
    import optuna

    from ehstune.tune.progress import best_text, best_values

    s = optuna.create_study(directions=["minimize", "minimize"])
    for values in ([3.0, 1.0], [1.0, 5.0], [2.0, 0.5]):
        t = s.ask()
        t.set_user_attr("ehstune", {"feasible": True})
        s.tell(t, values)
    best, feasible = best_values(s, ["rms_error_deg", "chattering"])
    assert feasible and best == [(1.0, 1), (0.5, 2)]
    assert best_text(["rms_error_deg", "chattering"], best) == (
        "best rms_error_deg=1 (#1) chattering=0.5 (#2)"
    )


def _open_new_storage(url: str, barrier: Any, queue: Any) -> None:
    barrier.wait()
    try:
        import optuna

        from ehstune.tune.storage import open_storage

        optuna.create_study(storage=open_storage(url), study_name="s", load_if_exists=True)
        queue.put("ok")
    except Exception as err:  # the failure is the test's finding
        queue.put(f"{type(err).__name__}: {err}"[:200])


def test_processes_opening_a_new_sqlite_storage_at_once_do_not_race(tmp_path: Path) -> None:
    """Four processes open the same new SQLite file at the same instant (a barrier): optuna
    creates the schema on open, and without the creation lock most such rounds fail with
    "table ... already exists" (9 of 10 rounds when measured)."""
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    for r in range(3):
        url = f"sqlite:///{tmp_path}/race{r}/study.db"
        (tmp_path / f"race{r}").mkdir()
        barrier, queue = ctx.Barrier(4), ctx.Queue()
        procs = [
            ctx.Process(target=_open_new_storage, args=(url, barrier, queue)) for _ in range(4)
        ]
        for p in procs:
            p.start()
        for p in procs:
            p.join(120)
        assert [queue.get(timeout=5) for _ in procs] == ["ok"] * 4


def test_a_new_sqlite_storage_is_in_wal_mode_when_open_returns(tmp_path: Path) -> None:
    """The switch to WAL happens under the creation lock, before ``open_storage`` returns: two
    processes switching a new file at once fail at once with "database is locked" (the busy
    timeout does not cover it), which made the race test above fail 1 round in ~25 on CI."""
    import sqlite3

    from ehstune.tune.storage import open_storage

    path = tmp_path / "study.db"
    open_storage(f"sqlite:///{path}")
    with sqlite3.connect(path) as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone() == ("wal",)
