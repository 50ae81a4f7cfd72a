"""Stale RUNNING trials: failed (and retried) whether or not they ever sent a heartbeat.

A trial is created with its heartbeat row and its owner (system attributes :data:`WORKER`,
``host:pid``, and :data:`WORKER_START`, the process's start time) in one transaction, and its
owner's heartbeat thread beats every ``HEARTBEAT_S`` until its result is stored. A RUNNING
trial is stale when

- its owner is a process of this host that no longer exists (at once: the pid is gone or now
  belongs to a process started at another time), or
- its owner is not known to be alive (another host, or no owner recorded) and its last
  heartbeat, or its start when it has none, is older than the grace period ``GRACE_S``.

A trial whose owner is a live process of this host is never failed as stale, however long the
machine's load keeps its heartbeat thread from running. The reason is stored on the trial
(system attribute :data:`FAIL_REASON`) before it is failed, and the storage's stale-trial
callback (a retry with the same parameters) runs as in optuna.
"""

from __future__ import annotations

import copy
import datetime as dt
import os
import socket
from pathlib import Path
from typing import NamedTuple

import optuna
import sqlalchemy
from optuna.storages import RDBStorage
from optuna.storages._rdb import models
from optuna.trial import TrialState

from .journal import HeartbeatJournalStorage
from .storage import Storage

#: Trial system attribute: who asked the trial (``host:pid``).
WORKER = "ehstune:worker"
#: Trial system attribute: when the process that asked the trial started (clock ticks since
#: boot, ``/proc/<pid>/stat``; 0 where unknown), so that a reused pid is not taken for it.
WORKER_START = "ehstune:worker_start"
#: Trial system attribute: why ehstune failed the trial (stale, interrupted, ...).
FAIL_REASON = "ehstune:fail_reason"


def worker_tag(pid: int | None = None) -> str:
    """A process of this host (default: this one) as the owner of trials: ``host:pid``."""
    return f"{socket.gethostname()}:{os.getpid() if pid is None else pid}"


def process_start(pid: int) -> int | None:
    """The start time of process ``pid`` (clock ticks since boot), 0 if this system does not
    tell, None if there is no such process."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return None
    except OSError:
        return _exists(pid)
    return int(stat.rsplit(")", 1)[1].split()[19])


def _exists(pid: int) -> int | None:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        pass
    return 0


def owner_attrs() -> dict[str, str | int]:
    """The system attributes that name this process as the owner of a trial."""
    return {WORKER: worker_tag(), WORKER_START: process_start(os.getpid()) or 0}


def owner_alive(tag: str, start: int | None) -> bool | None:
    """Whether the owner ``tag`` (``host:pid``, started at ``start``) is alive: None when it
    is not a process of this host (or unknown)."""
    host, _, pid = tag.rpartition(":")
    if host != socket.gethostname() or not pid.isdigit():
        return None
    now = process_start(int(pid)) if Path("/proc").is_dir() else _exists(int(pid))
    if now is None:
        return False
    return not start or not now or now == start


class Running(NamedTuple):
    """A RUNNING trial and how long it has been silent."""

    trial_id: int
    number: int
    worker: str  # WORKER attribute, "?" if unset
    idle_s: float  # since the last heartbeat, or since the start when it has none [s]
    has_heartbeat: bool
    alive: bool | None = None  # its owner: a live (dead) process of this host; None: unknown

    def stale(self, grace_s: float) -> bool:
        """Stale: its owner is dead, or not known alive and silent for over ``grace_s``."""
        return self.alive is False or (self.alive is None and self.idle_s > grace_s)


def _rdb_idle_s(storage: RDBStorage, ids: list[int]) -> dict[int, float]:
    """Seconds since the last heartbeat of the trials ``ids`` that have one, on the DB clock."""
    hb = models.TrialHeartbeatModel
    with storage.engine.connect() as conn:
        db_now = conn.execute(sqlalchemy.select(sqlalchemy.func.now())).scalar_one()
        rows = conn.execute(
            sqlalchemy.select(hb.trial_id, hb.heartbeat).where(hb.trial_id.in_(ids))
        ).all()
    db_now = db_now.replace(tzinfo=None)  # as optuna does (PostgreSQL returns an aware time)
    return {int(tid): (db_now - beat.replace(tzinfo=None)).total_seconds() for tid, beat in rows}


def running_trials(storage: Storage, study_id: int) -> list[Running]:
    """The RUNNING trials of one study with their silence (heartbeats on the storage clock:
    the database's, or a journal's :meth:`~.journal.HeartbeatJournalStorage.clock`)."""
    trials = storage.get_all_trials(study_id, deepcopy=False, states=(TrialState.RUNNING,))
    if not trials:
        return []
    if isinstance(storage, HeartbeatJournalStorage):
        beats = storage.idle_s(trials)
    else:
        beats = _rdb_idle_s(storage, [t._trial_id for t in trials])
    local_now = dt.datetime.now()  # optuna stamps datetime_start with the asker's local clock
    out = []
    for t in trials:
        beat = beats.get(t._trial_id)
        if beat is not None:
            idle = beat
        elif t.datetime_start is not None:
            idle = (local_now - t.datetime_start).total_seconds()
        else:
            idle = 0.0
        worker = str(t.system_attrs.get(WORKER, "?"))
        alive = owner_alive(worker, t.system_attrs.get(WORKER_START))
        out.append(Running(t._trial_id, t.number, worker, idle, beat is not None, alive))
    return out


def fail_stale_trials(s: optuna.Study, storage: Storage, grace_s: float) -> list[int]:
    """Fail the RUNNING trials of ``s`` silent for more than ``grace_s``; their numbers.

    A trial another process finishes (or fails) first is skipped.
    """
    failed = []
    for r in running_trials(storage, s._study_id):
        if not r.stale(grace_s):
            continue
        since = "heartbeat" if r.has_heartbeat else "heartbeat (none sent since its start)"
        why = f"stale: no {since} for {r.idle_s:.0f} s from worker {r.worker}"
        if r.alive is False:
            why = f"stale: its worker {r.worker} is no longer running"
        try:
            storage.set_trial_system_attr(r.trial_id, FAIL_REASON, why)
            if storage.set_trial_state_values(r.trial_id, state=TrialState.FAIL):
                failed.append(r.trial_id)
        except optuna.exceptions.UpdateFinishedTrialError:
            continue  # finished or failed elsewhere meanwhile
    callback = storage.get_heartbeat_stale_trial_callback()
    numbers = []
    for tid in failed:
        frozen = copy.deepcopy(storage.get_trial(tid))
        numbers.append(frozen.number)
        if callback is not None:
            callback(s, frozen)
    return numbers


def fail_trials_of(storage: Storage, study_id: int, workers: set[str], reason: str) -> int:
    """Fail the RUNNING trials of one study owned by ``workers`` (dead for sure); how many."""
    n = 0
    for r in running_trials(storage, study_id):
        if r.worker not in workers:
            continue
        try:
            storage.set_trial_system_attr(r.trial_id, FAIL_REASON, reason)
            n += bool(storage.set_trial_state_values(r.trial_id, state=TrialState.FAIL))
        except optuna.exceptions.UpdateFinishedTrialError:
            continue
    return n


def waiting_note(running: list[Running], grace_s: float, quiet_s: float) -> str | None:
    """What a worker with nothing to ask waits for, or None while every trial is beating.

    ``quiet_s``: silence that is still normal (a heartbeat interval or two).
    """
    silent = [r for r in running if r.idle_s > quiet_s]
    if not silent:
        return None
    if all(r.alive for r in silent):
        workers = sorted({r.worker for r in silent})
        return (
            f"waiting for {len(silent)} RUNNING trial{'s' if len(silent) > 1 else ''} of live "
            f"worker {', '.join(workers)} (silent under load; never failed while it runs)"
        )
    silent = [r for r in silent if not r.alive]
    workers = sorted({r.worker for r in silent})
    left = max(0.0, grace_s - max(r.idle_s for r in silent))
    n = len(silent)
    return (
        f"waiting for {n} RUNNING trial{'s' if n > 1 else ''} of worker "
        f"{', '.join(workers)} (silent, stale in {left:.0f} s)"
    )
