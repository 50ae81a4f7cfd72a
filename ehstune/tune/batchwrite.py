"""Batched writes of a generation's trials to the shared storage: one transaction each.

A worker's round writes three times: it claims the trials (RUNNING, each with its heartbeat
row and owner, :func:`claim_trials`), stores their parameters (:func:`publish`, after the
sampler proposed them), and stores their results (:func:`publish` again: values, constraints,
user attributes, state). On optuna's RDB storage each is one transaction through optuna's own
tables and encodings (``optuna.storages._rdb.models``), so optuna, optuna-dashboard and a
resume read the trials as if optuna had written them one call at a time. Any other storage
(optuna's journal storage, for example) gets the same writes through optuna's public storage
API, one call at a time.

A result is stored only while the trial is still RUNNING in the storage: a trial finished or
failed elsewhere meanwhile is left as it is and reported back (never an exception).
"""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any

import optuna
import sqlalchemy
from optuna.distributions import distribution_to_json
from optuna.storages import BaseStorage, RDBStorage
from optuna.storages._heartbeat import BaseHeartbeat
from optuna.storages._rdb import models
from optuna.storages._rdb.storage import _create_scoped_session
from optuna.trial import FrozenTrial, TrialState

__all__ = ["beat", "claim_trials", "publish"]


def claim_trials(
    storage: BaseStorage,
    study_id: int,
    waiting: Sequence[int],
    n_new: int,
    attrs: Mapping[str, Any],
    session: Any = None,
) -> list[tuple[int, int]]:
    """Make the WAITING trials ``waiting`` RUNNING and create ``n_new`` RUNNING trials, each
    with a heartbeat and the system attributes ``attrs``; their (trial id, number) in order
    (the waiting ones first, as ``Study.ask`` pops them). Raises ``RuntimeError`` if a waiting
    trial was taken meanwhile (the caller holds the claim lock, so only a foreign client can).
    ``session``: an open session of the RDB (:func:`.roundtx.round_transaction`) to write in,
    left uncommitted; else one transaction of its own."""
    if isinstance(storage, RDBStorage):
        with _session(storage, session) as s:
            return _claim_rdb(s, study_id, waiting, n_new, attrs)
    out = []
    for tid in waiting:
        if not storage.set_trial_state_values(tid, state=TrialState.RUNNING):
            raise RuntimeError(f"trial id {tid} was taken from the queue by another client")
        out.append((tid, storage.get_trial_number_from_id(tid)))
    for _ in range(n_new):
        tid = storage.create_new_trial(study_id)
        out.append((tid, storage.get_trial_number_from_id(tid)))
    for tid, _ in out:
        if isinstance(storage, BaseHeartbeat):
            storage.record_heartbeat(tid)
        for k, v in attrs.items():
            storage.set_trial_system_attr(tid, k, v)
    return out


def _utc(t: dt.datetime) -> dt.datetime:
    """A local naive time as the naive UTC time optuna's tables hold."""
    return t.astimezone(dt.UTC).replace(tzinfo=None)


@contextmanager
def _session(storage: RDBStorage, session: Any) -> Iterator[Any]:
    """``session`` if given (the caller commits), else a transaction of the storage's own."""
    if session is not None:
        yield session
        return
    with _create_scoped_session(storage.scoped_session, True) as own:
        yield own


def _claim_rdb(
    session: Any,
    study_id: int,
    waiting: Sequence[int],
    n_new: int,
    attrs: Mapping[str, Any],
) -> list[tuple[int, int]]:
    T = models.TrialModel.__table__
    # optuna's own lock for numbering new trials (a row lock on the study)
    models.StudyModel.find_or_raise_by_id(study_id, session, for_update=True)
    now = _utc(dt.datetime.now())
    out: list[tuple[int, int]] = []
    if waiting:
        rows = session.execute(
            sqlalchemy.select(T.c.trial_id, T.c.number, T.c.state)
            .where(T.c.trial_id.in_(list(waiting)))
            .with_for_update()
        ).all()
        found = {r.trial_id: r for r in rows}
        for tid in waiting:
            r = found.get(tid)
            if r is None or r.state != TrialState.WAITING:
                raise RuntimeError(f"trial id {tid} was taken from the queue by another client")
            out.append((tid, r.number))
        session.execute(
            sqlalchemy.update(T)
            .where(T.c.trial_id.in_(list(waiting)))
            .values(state=TrialState.RUNNING, datetime_start=now)
        )
    if n_new:
        first = session.execute(
            sqlalchemy.select(sqlalchemy.func.count(T.c.trial_id)).where(T.c.study_id == study_id)
        ).scalar_one()
        new = [
            {"study_id": study_id, "number": first + i, "state": TrialState.RUNNING,
             "datetime_start": now}
            for i in range(n_new)
        ]  # fmt: skip
        if session.get_bind().dialect.name == "sqlite":
            # SQLite's driver would send a RETURNING insert one row at a time
            session.execute(sqlalchemy.insert(T), new)
            got = dict(
                session.execute(
                    sqlalchemy.select(T.c.number, T.c.trial_id).where(
                        T.c.study_id == study_id, T.c.number >= first
                    )
                ).all()
            )
            ids = [got[first + i] for i in range(n_new)]
        else:
            ids = (
                session.execute(
                    sqlalchemy.insert(T).returning(T.c.trial_id, sort_by_parameter_order=True),
                    new,
                )
                .scalars()
                .all()
            )
        out += [(int(tid), first + i) for i, tid in enumerate(ids)]
    ids = [tid for tid, _ in out]
    # new trials have no attributes yet; queued ones may (a retried trial's)
    have = None if waiting else set[tuple[int, str]]()
    _upsert(session, models.TrialSystemAttributeModel, {t: dict(attrs) for t in ids}, have)
    hb = models.TrialHeartbeatModel.__table__
    beats = [{"trial_id": t, "heartbeat": sqlalchemy.func.now()} for t in ids]
    session.execute(sqlalchemy.insert(hb).values(beats))
    return out


def beat(storage: BaseStorage, trial_ids: Sequence[int]) -> None:
    """Record a heartbeat for every trial of ``trial_ids`` (one transaction on an RDB)."""
    if not trial_ids:
        return
    if isinstance(storage, RDBStorage):
        hb = models.TrialHeartbeatModel
        with _create_scoped_session(storage.scoped_session, True) as session:
            session.execute(
                sqlalchemy.update(hb)
                .where(hb.trial_id.in_(list(trial_ids)))
                .values(heartbeat=sqlalchemy.func.now())
            )
    elif isinstance(storage, BaseHeartbeat):
        for tid in trial_ids:
            storage.record_heartbeat(tid)


def _diff(old: Mapping[str, Any], new: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in new.items() if k not in old or old[k] != v}


def publish(
    storage: BaseStorage,
    study_id: int,
    changes: Sequence[tuple[FrozenTrial, FrozenTrial]],
    study_attrs: Mapping[str, Any],
    session: Any = None,
) -> set[int]:
    """Write what changed from ``old`` to ``new`` for each (old, new) pair of ``changes`` (new
    parameters, changed system and user attributes, the values and a finished state) and the
    study system attributes ``study_attrs``, in one transaction on an RDB. ``old`` is the
    trial as the storage holds it. Returns the ids of the trials left alone because the
    storage no longer has them RUNNING. ``session``: the open session of the transaction
    that claimed these trials (:func:`claim_trials`), which holds them; else a transaction
    of its own, which first checks that the storage still has them RUNNING."""
    if isinstance(storage, RDBStorage):
        with _session(storage, session) as s:
            return _publish_rdb(s, study_id, changes, study_attrs, session is not None)
    skipped: set[int] = set()
    for k, v in study_attrs.items():
        storage.set_study_system_attr(study_id, k, v)
    for old, new in changes:
        tid = new._trial_id
        if storage.get_trial(tid).state != TrialState.RUNNING:
            skipped.add(tid)
            continue
        try:
            for name in new.params.keys() - old.params.keys():
                d = new.distributions[name]
                storage.set_trial_param(tid, name, d.to_internal_repr(new.params[name]), d)
            for k, v in _diff(old.system_attrs, new.system_attrs).items():
                storage.set_trial_system_attr(tid, k, v)
            for k, v in _diff(old.user_attrs, new.user_attrs).items():
                storage.set_trial_user_attr(tid, k, v)
            if new.state.is_finished():
                storage.set_trial_state_values(tid, new.state, new.values)
        except optuna.exceptions.UpdateFinishedTrialError:
            skipped.add(tid)
    return skipped


def _publish_rdb(
    session: Any,
    study_id: int,
    changes: Sequence[tuple[FrozenTrial, FrozenTrial]],
    study_attrs: Mapping[str, Any],
    claimed: bool,
) -> set[int]:
    T = models.TrialModel.__table__
    skipped: set[int] = set()
    ids = [new._trial_id for _, new in changes]
    states: dict[int, TrialState] = (
        dict.fromkeys(ids, TrialState.RUNNING)  # claimed in this same transaction
        if claimed
        else dict(
            session.execute(
                sqlalchemy.select(T.c.trial_id, T.c.state)
                .where(T.c.trial_id.in_(ids))
                .with_for_update()
            ).all()
        )
    )
    now = dt.datetime.now()
    sys_attrs: dict[int, dict[str, Any]] = {}
    user_attrs: dict[int, dict[str, Any]] = {}
    # the rows the storage holds: ``old`` is the trial as stored, and a RUNNING trial
    # (locked above) is written by its owner only
    have_sys: set[tuple[int, str]] = set()
    have_user: set[tuple[int, str]] = set()
    params: list[dict[str, Any]] = []
    values: list[dict[str, Any]] = []
    finished: list[dict[str, Any]] = []
    for old, new in changes:
        tid = new._trial_id
        if states.get(tid) != TrialState.RUNNING:
            skipped.add(tid)
            continue
        for name in new.params.keys() - old.params.keys():
            d = new.distributions[name]
            params.append({
                "trial_id": tid, "param_name": name,
                "param_value": d.to_internal_repr(new.params[name]),
                "distribution_json": distribution_to_json(d),
            })  # fmt: skip
        sys_attrs[tid] = _diff(old.system_attrs, new.system_attrs)
        user_attrs[tid] = _diff(old.user_attrs, new.user_attrs)
        have_sys.update((tid, k) for k in old.system_attrs)
        have_user.update((tid, k) for k in old.user_attrs)
        if new.state.is_finished():
            for objective, v in enumerate(new.values or []):
                stored, kind = models.TrialValueModel.value_to_stored_repr(v)
                values.append(
                    {"trial_id": tid, "objective": objective, "value": stored,
                     "value_type": kind}
                )  # fmt: skip
            finished.append({
                "b_id": tid, "b_state": new.state,
                "b_done": _utc(new.datetime_complete or now),
            })  # fmt: skip
    if params:
        session.execute(sqlalchemy.insert(models.TrialParamModel.__table__), params)
    if values:
        session.execute(sqlalchemy.insert(models.TrialValueModel.__table__), values)
    _upsert(session, models.TrialSystemAttributeModel, sys_attrs, have_sys)
    _upsert(session, models.TrialUserAttributeModel, user_attrs, have_user)
    if finished:
        _finish(session, finished)
    if study_attrs:
        m = models.StudySystemAttributeModel.__table__
        have = set(
            session.execute(
                sqlalchemy.select(m.c.key).where(
                    m.c.study_id == study_id, m.c.key.in_(list(study_attrs))
                )
            ).scalars()
        )
        for k, v in study_attrs.items():
            if k in have:
                session.execute(
                    sqlalchemy.update(m)
                    .where(m.c.study_id == study_id, m.c.key == k)
                    .values(value_json=json.dumps(v))
                )
            else:
                session.execute(
                    sqlalchemy.insert(m).values(study_id=study_id, key=k, value_json=json.dumps(v))
                )
    return skipped


def _finish(session: Any, finished: Sequence[Mapping[str, Any]]) -> None:
    """Set the state and completion time of many trials with one UPDATE statement per state
    (the times a CASE on the trial id): an executemany UPDATE is one round trip per row on
    some drivers (psycopg2), which on a busy server cost more than the rest of the write."""
    T = models.TrialModel.__table__
    by_state: dict[TrialState, list[Mapping[str, Any]]] = {}
    for f in finished:
        by_state.setdefault(f["b_state"], []).append(f)
    for state, rows in by_state.items():
        done = {
            f["b_id"]: sqlalchemy.literal(f["b_done"], T.c.datetime_complete.type) for f in rows
        }
        session.execute(
            sqlalchemy.update(T)
            .where(T.c.trial_id.in_([f["b_id"] for f in rows]))
            .values(state=state, datetime_complete=sqlalchemy.case(done, value=T.c.trial_id))
        )


def _upsert(
    session: Any,
    model: type[models.TrialSystemAttributeModel] | type[models.TrialUserAttributeModel],
    attrs: Mapping[int, Mapping[str, Any]],
    have: set[tuple[int, str]] | None = None,
) -> None:
    """Set the attributes ``attrs`` (trial id → key → value) of ``model``'s table: existing
    rows are updated, missing ones inserted (two statements, each for many rows). ``have``:
    the (trial id, key) rows the table holds for these trials, when the caller knows them;
    else they are read."""
    attrs = {t: a for t, a in attrs.items() if a}
    if not attrs:
        return
    table = model.__table__
    if have is None:
        have = set(
            session.execute(
                sqlalchemy.select(table.c.trial_id, table.c.key).where(
                    table.c.trial_id.in_(list(attrs))
                )
            ).all()
        )
    ins, upd = [], []
    for tid, kv in attrs.items():
        for k, v in kv.items():
            if (tid, k) in have:
                upd.append({"b_id": tid, "b_key": k, "b_json": json.dumps(v)})
            else:
                ins.append({"trial_id": tid, "key": k, "value_json": json.dumps(v)})
    if ins:
        session.execute(sqlalchemy.insert(table), ins)
    if upd:
        session.execute(
            sqlalchemy.update(table)
            .where(
                table.c.trial_id == sqlalchemy.bindparam("b_id"),
                table.c.key == sqlalchemy.bindparam("b_key"),
            )
            .values(value_json=sqlalchemy.bindparam("b_json")),
            upd,
        )
