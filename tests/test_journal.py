"""optuna's JournalStorage (file and Redis backends) as ``--storage``: the same trials as
SQLite, workers, heartbeats and stale trials, SIGKILL and resume, the dashboard, clear errors.

The Redis tests use the server on 127.0.0.1:6379 with a key prefix of their own (deleted
afterwards), so they run in parallel with each other and with other users of the server.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import random
import re
import signal
import subprocess
import time
import urllib.request
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import optuna
import pandas as pd
import pytest
from optuna.trial import TrialState
from tuning_helpers import alive, cli, evaluated, write_study

from ehstune.study import load_study
from ehstune.tune.journal import HEARTBEAT, HeartbeatJournalStorage, journal_file
from ehstune.tune.results import load_results
from ehstune.tune.runner import TuneOptions, tune
from ehstune.tune.stale import (
    FAIL_REASON,
    WORKER,
    WORKER_START,
    process_start,
    running_trials,
    worker_tag,
)
from ehstune.tune.storage import GRACE_S, claim_lock, open_storage

REDIS = "redis://127.0.0.1:6379/0"


def _redis_up() -> bool:
    import redis

    try:
        return bool(redis.Redis.from_url(REDIS, socket_connect_timeout=2).ping())
    except redis.exceptions.RedisError:
        return False


@pytest.fixture
def redis_url() -> Iterator[str]:
    """A Redis storage URL with a unique key prefix; its keys are deleted afterwards."""
    import redis

    if not _redis_up():
        pytest.skip(f"no Redis server answers on {REDIS}")
    prefix = f"ehstune-test-{uuid.uuid4().hex[:12]}"
    yield f"{REDIS}?prefix={prefix}"
    r = redis.Redis.from_url(REDIS)
    keys = list(r.scan_iter(f"{prefix}:*"))
    if keys:
        r.delete(*keys)


@pytest.fixture(params=["file", "redis"])
def journal_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "file":
        return f"journal:///{tmp_path / 'study.log'}"
    return str(request.getfixturevalue("redis_url"))


def by_state(url: str, name: str) -> dict[str, list[optuna.trial.FrozenTrial]]:
    s = optuna.load_study(study_name=name, storage=open_storage(url))
    out: dict[str, list[optuna.trial.FrozenTrial]] = {}
    for t in s.get_trials(deepcopy=False):
        out.setdefault(t.state.name, []).append(t)
    return out


def _comparable(df: pd.DataFrame) -> pd.DataFrame:
    return df.drop(columns=["duration_s"]).reset_index(drop=True)


def test_journal_url_forms(tmp_path: Path) -> None:
    assert journal_file("journal:///results/x.log") == Path("results/x.log")
    assert journal_file("journal:////srv/x.log") == Path("/srv/x.log")
    assert journal_file(REDIS) is None
    for bad in ("journal://x.log", "journal:///"):
        with pytest.raises(Exception, match="journal:///PATH"):
            journal_file(bad)


def test_journal_gives_the_sqlite_trials_and_resumes(tmp_path: Path, journal_url: str) -> None:
    path = write_study(tmp_path, trials=6, population=3, controllers='["bsmc", "stabc"]')
    sq = tune(load_study(path), TuneOptions(results_root=str(tmp_path / "sq")), quiet=True)
    opts = TuneOptions(results_root=str(tmp_path / "j"), storage=journal_url)
    summary = tune(load_study(path), opts, quiet=True)
    assert summary.counts == sq.counts and summary.storage == journal_url
    ref = load_results(tmp_path / "sq" / "rel").trials
    got = load_results(tmp_path / "j" / "rel").trials
    pd.testing.assert_frame_equal(_comparable(got), _comparable(ref))  # bit-identical
    more = TuneOptions(results_root=str(tmp_path / "j"), storage=journal_url, trials=9)
    assert tune(load_study(path), more, quiet=True).counts["bsmc"][0] == 9
    st = by_state(journal_url, "rel/bsmc")
    assert set(st) <= {"COMPLETE", "PRUNED"} and evaluated(st) == 9
    for t in st["COMPLETE"]:  # every trial beat while it ran, on the backend's clock
        assert abs(float(t.system_attrs[HEARTBEAT]) - time.time()) < 600


def test_journal_heartbeats_and_stale_trials(tmp_path: Path, journal_url: str) -> None:
    path = write_study(tmp_path, trials=3, population=3)
    opts = TuneOptions(results_root=str(tmp_path / "r"), storage=journal_url)
    tune(load_study(path), opts, quiet=True)
    storage = open_storage(journal_url)
    assert isinstance(storage, HeartbeatJournalStorage)
    assert optuna.storages._heartbeat.is_heartbeat_enabled(storage)
    sid = storage.get_study_id_from_name("rel/bsmc")
    # a ghost that never beat (killed between ask and its first heartbeat), one that beat long
    # ago, and a live one
    ghosts = []
    for ago in (60.0, 30.0, 0.0):
        tmpl = optuna.trial.create_trial(state=TrialState.RUNNING)
        tmpl.datetime_start = dt.datetime.now() - dt.timedelta(seconds=ago)
        tid = storage.create_new_trial(sid, template_trial=tmpl)
        storage.set_trial_system_attr(tid, WORKER, f"ghost:{int(ago)}")
        ghosts.append(tid)
    storage.set_trial_system_attr(ghosts[1], HEARTBEAT, storage.clock() - 45.0)
    storage.record_heartbeat(ghosts[2])
    # this host: an owner that is gone (stale at once, though it beat just now) and a live one
    # silent for a minute (never stale): the owner rule of ehstune.tune.stale on a journal
    dead = subprocess.Popen([cli()[0], "-c", "pass"])
    dead.wait()
    local = {}
    for who, start in ((dead.pid, 0), (os.getpid(), process_start(os.getpid()))):
        tmpl = optuna.trial.create_trial(state=TrialState.RUNNING)
        tid = storage.create_new_trial(sid, template_trial=tmpl)
        storage.set_trial_system_attr(tid, WORKER, worker_tag(who))
        storage.set_trial_system_attr(tid, WORKER_START, start)
        local[who] = tid
    storage.record_heartbeat(local[dead.pid])
    storage.set_trial_system_attr(local[os.getpid()], HEARTBEAT, storage.clock() - 60.0)
    idle = {r.trial_id: r for r in running_trials(storage, sid)}
    assert set(idle) == {*ghosts, *local.values()}
    assert (
        idle[ghosts[0]].idle_s == pytest.approx(60.0, abs=5) and not idle[ghosts[0]].has_heartbeat
    )
    assert idle[ghosts[1]].idle_s == pytest.approx(45.0, abs=5) and idle[ghosts[1]].has_heartbeat
    assert idle[ghosts[2]].idle_s < 5
    assert idle[local[dead.pid]].alive is False and idle[local[dead.pid]].stale(GRACE_S)
    mine = idle[local[os.getpid()]]
    assert mine.alive is True and mine.idle_s > GRACE_S and not mine.stale(GRACE_S)
    # optuna's rule: beats only
    assert storage._get_stale_trial_ids(sid) == [ghosts[1], local[os.getpid()]]
    storage.set_trial_state_values(local[os.getpid()], TrialState.FAIL)  # ours: not resumed
    # the live one finishes; a resume fails the two stale ones (retried) and finishes
    storage.set_trial_state_values(ghosts[2], TrialState.FAIL)
    storage.record_heartbeat(ghosts[2])  # a late beat on a finished trial is dropped quietly
    more = TuneOptions(results_root=str(tmp_path / "r"), storage=journal_url, trials=6)
    assert tune(load_study(path), more, quiet=True).counts["bsmc"][0] == 6
    st = by_state(journal_url, "rel/bsmc")
    assert "RUNNING" not in st and evaluated(st) == 6
    reasons = {t._trial_id: t.system_attrs.get(FAIL_REASON, "") for t in st["FAIL"]}
    assert reasons[ghosts[0]].startswith("stale: no heartbeat (none sent since its start)")
    assert reasons[ghosts[1]].startswith("stale: no heartbeat for")
    assert (
        reasons[local[dead.pid]] == f"stale: its worker {worker_tag(dead.pid)} is no longer running"
    )


def test_claim_lock_excludes_other_processes(tmp_path: Path, journal_url: str) -> None:
    storage = open_storage(journal_url)
    code = (
        "import sys, time; from ehstune.tune.storage import claim_lock, open_storage\n"
        "s = open_storage(sys.argv[1]); print('ready', flush=True)\n"
        "with claim_lock(s, 'n'): print(time.time(), flush=True)\n"
    )
    with claim_lock(storage, "n"):
        proc = subprocess.Popen(
            [cli()[0], "-c", code, journal_url], stdout=subprocess.PIPE, text=True
        )
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(1.0)
        released = time.time()
    out, _ = proc.communicate(timeout=60)
    assert float(out) >= released  # it got the lock only once this process let it go
    with claim_lock(storage, "n"):  # and it is free again
        pass


@pytest.mark.slow
def test_two_workers_on_redis_survive_sigkill_rounds(tmp_path: Path, redis_url: str) -> None:
    """SIGKILL the tuner and its two workers at random moments, resume, and lose nothing."""
    path = write_study(tmp_path, trials=6, population=3, controllers='["bsmc", "stabc"]')
    base = cli("tune", str(path), "--storage", redis_url, "--results", str(tmp_path / "r"))
    base += ["--workers", "2", "--quiet"]
    first = subprocess.run([*base, "--trials", "6"], capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr
    rng = random.Random(7)
    target, kills = 6, 0
    before = {t.number: t.values for t in by_state(redis_url, "rel/bsmc")["COMPLETE"]}
    for _ in range(3):
        target += 6
        proc = subprocess.Popen(
            [*base, "--trials", str(target)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            start_new_session=True,
        )
        try:
            proc.wait(timeout=rng.uniform(2.0, 8.0))
        except subprocess.TimeoutExpired:
            family = _descendants(proc.pid)
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            deadline = time.monotonic() + 60
            while any(alive(p) for p in family) and time.monotonic() < deadline:
                time.sleep(0.1)
            kills += 1
        now = {t.number: t.values for t in by_state(redis_url, "rel/bsmc")["COMPLETE"]}
        assert all(now.get(n) == v for n, v in before.items()), "a COMPLETE trial was lost"
        before = now
    assert kills >= 1
    final = subprocess.run([*base, "--trials", str(target)], capture_output=True, text=True)
    assert final.returncode == 0, final.stderr
    for c in ("bsmc", "stabc"):
        st = by_state(redis_url, f"rel/{c}")
        assert evaluated(st) == target and set(st) <= {"COMPLETE", "PRUNED", "FAIL"}, c
    states = load_results(tmp_path / "r" / "rel").trials["state"]
    assert states.isin(["COMPLETE", "PRUNED"]).sum() == 2 * target


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    stat = Path(f"/proc/{entry}/stat").read_text()
                except OSError:
                    continue
                if int(stat.rsplit(")", 1)[1].split()[1]) == p:
                    out.append(int(entry))
                    todo.append(int(entry))
    return out


@pytest.mark.slow
def test_sigkill_and_resume_on_a_journal_file(tmp_path: Path) -> None:
    path = write_study(tmp_path, trials=30, population=3, duration=0.3)
    url = f"journal:///{tmp_path / 'study.log'}"
    cmd = cli("tune", str(path), "--storage", url, "--results", str(tmp_path / "r"), "--quiet")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        time.sleep(0.3)
        assert proc.poll() is None, "tune finished before it could be killed"
        if (tmp_path / "study.log").exists():
            try:
                if len(by_state(url, "rel/bsmc").get("COMPLETE", [])) >= 6:
                    break
            except KeyError:  # the study is not created yet
                continue
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate()
    before = {t.number: t.values for t in by_state(url, "rel/bsmc")["COMPLETE"]}
    assert 6 <= len(before) < 30
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    st = by_state(url, "rel/bsmc")
    assert evaluated(st) == 30 and set(st) <= {"COMPLETE", "PRUNED", "FAIL"}
    assert all({t.number: t.values for t in st["COMPLETE"]}[n] == v for n, v in before.items())


def test_dashboard_serves_a_journal_storage(tmp_path: Path, journal_url: str) -> None:
    pytest.importorskip("optuna_dashboard", reason="extra 'dashboard' not installed")
    path = write_study(tmp_path, trials=3, population=3)
    opts = TuneOptions(results_root=str(tmp_path / "r"), storage=journal_url)
    tune(load_study(path), opts, quiet=True)
    for args in (["--storage", journal_url], [str(tmp_path / "r" / "rel")]):  # URL, study.json
        proc = subprocess.Popen(
            cli("dashboard", *args, "--port", "0"), stdout=subprocess.PIPE, text=True
        )
        try:
            assert proc.stdout is not None
            m = re.search(r"http://127\.0\.0\.1:\d+/", proc.stdout.readline())
            assert m, proc.poll()
            with urllib.request.urlopen(m.group(0) + "api/studies", timeout=120) as r:
                studies = json.loads(r.read())["study_summaries"]
            assert [s["study_name"] for s in studies] == ["rel/bsmc"]
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=120)  # a loaded machine may take long to wind it down
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                pytest.fail("the dashboard did not stop on SIGTERM within 120 s")


@pytest.mark.parametrize(
    ("url", "says"),
    [
        ("journal://x.log", "journal:///PATH"),
        ("journal:///no/such/dir/x.log", "directory no/such/dir does not exist"),
        ("redis://127.0.0.1:1/0", "cannot open storage 'redis://127.0.0.1:1/0'"),
    ],
)
def test_bad_journal_urls_are_one_line(tmp_path: Path, url: str, says: str) -> None:
    path = write_study(tmp_path, trials=2, population=2)
    proc = subprocess.run(
        cli("tune", str(path), "--storage", url, "--results", str(tmp_path / "r")),
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 2
    err = proc.stderr.strip()
    assert len(err.splitlines()) == 1 and says in err and "--storage" in err, err


@pytest.fixture(params=["sqlite", "file", "redis"])
def any_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'm.db'}"
    if request.param == "file":
        return f"journal:///{tmp_path / 'm.log'}"
    return str(request.getfixturevalue("redis_url"))


def _pruned_rounds(tell_in: optuna.Study, ask: Any, publish: Any, rounds: int) -> None:
    """``rounds`` generations of 4: x > 0.6 'diverges' (PRUNED, constraint violated), the
    others COMPLETE with two objectives; constraints stored as ehstune stores them."""
    from ehstune.tune.dashboard import record_constraints

    for _ in range(rounds):
        asked = ask()
        for t in asked:
            t.suggest_float("x", 0.0, 1.0)
            t.suggest_float("y", 0.0, 1.0)
        publish(asked)
        for t in asked:
            x, y = t.params["x"], t.params["y"]
            record_constraints(t, {"divergence": 1.0 if x > 0.6 else -1.0})
            if x > 0.6:
                tell_in.tell(t, state=TrialState.PRUNED)
            else:
                tell_in.tell(t, [x + y, (1 - x) ** 2 + y])
        publish(asked)


def test_mirror_sees_pruned_trials_as_optuna_does(tmp_path: Path, any_url: str) -> None:
    """The in-memory copy with ehstune's NSGA-II, writing through batchwrite (RDB) or the
    public storage API (journal file, Redis), proposes what optuna's own NSGA-II proposes on
    the storage when diverged trials are PRUNED: same parameters, states and generations."""
    from ehstune.tune.loop import _NSGAIISampler
    from ehstune.tune.mirror import Mirror
    from ehstune.tune.stale import owner_attrs

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    ref = optuna.create_study(
        directions=["minimize"] * 2,
        sampler=optuna.samplers.NSGAIISampler(population_size=4, seed=3),
    )
    _pruned_rounds(ref, lambda: [ref.ask() for _ in range(4)], lambda _: None, 6)
    storage = open_storage(any_url)
    optuna.create_study(storage=storage, study_name="m", directions=["minimize"] * 2)
    mirror = Mirror(storage, "m")
    mirror.use_sampler(_NSGAIISampler(population_size=4, seed=3))

    def ask() -> list[optuna.trial.Trial]:
        mirror.sync()
        return mirror.ask(4, owner_attrs())

    _pruned_rounds(mirror.study, ask, mirror.publish, 6)
    got = optuna.load_study(study_name="m", storage=open_storage(any_url)).get_trials()
    want = ref.get_trials()
    assert sum(t.state == TrialState.PRUNED for t in want) >= 3  # the case is exercised
    assert [(t.state, t.params, t.values) for t in got] == [
        (t.state, t.params, t.values) for t in want
    ]
    key = optuna.samplers.NSGAIISampler._GENERATION_KEY
    assert [t.system_attrs[key] for t in got] == [t.system_attrs[key] for t in want]
    assert all(t.values is None for t in got if t.state == TrialState.PRUNED)


def test_journal_file_read_only_opening_and_links(tmp_path: Path) -> None:
    """Reading (``create=False``: dashboard) never creates a journal file; writing refuses a
    log file or claim lock that is a symbolic link, before anything is created."""
    from ehstune.errors import ConfigError

    missing = tmp_path / "missing.log"
    with pytest.raises(ConfigError, match="no such journal file"):
        open_storage(f"journal:///{missing}", create=False)
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "link.log").symlink_to(tmp_path / "elsewhere.log")
    with pytest.raises(ConfigError, match="symbolic link"):
        open_storage(f"journal:///{tmp_path / 'link.log'}")
    (tmp_path / "ok.log.claim").symlink_to(tmp_path / "elsewhere.claim")
    with pytest.raises(ConfigError, match="symbolic link"):
        open_storage(f"journal:///{tmp_path / 'ok.log'}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.log", "ok.log.claim"]
    made = open_storage(f"journal:///{tmp_path / 'new.log'}")
    assert isinstance(made, HeartbeatJournalStorage) and (tmp_path / "new.log").is_file()
    again = open_storage(f"journal:///{tmp_path / 'new.log'}", create=False)
    assert again.get_all_studies() == []
