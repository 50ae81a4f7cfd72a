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
from collections.abc import Mapping, Sequence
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
) -> list[tuple[int, int]]:
    """Make the WAITING trials ``waiting`` RUNNING and create ``n_new`` RUNNING trials, each
    with a heartbeat and the system attributes ``attrs``; their (trial id, number) in order
    (the waiting ones first, as ``Study.ask`` pops them). Raises ``RuntimeError`` if a waiting
    trial was taken meanwhile (the caller holds the claim lock, so only a foreign client can)."""
    if isinstance(storage, RDBStorage):
        return _claim_rdb(storage, study_id, waiting, n_new, attrs)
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


def _claim_rdb(
    storage: RDBStorage,
    study_id: int,
    waiting: Sequence[int],
    n_new: int,
    attrs: Mapping[str, Any],
) -> list[tuple[int, int]]:
    T = models.TrialModel
    with _create_scoped_session(storage.scoped_session, True) as session:
        # optuna's own lock for numbering new trials (a row lock on the study)
        models.StudyModel.find_or_raise_by_id(study_id, session, for_update=True)
        now = dt.datetime.now()
        rows = []
        for tid in waiting:
            row = session.get(T, tid, with_for_update=True)
            if row is None or row.state != TrialState.WAITING:
                raise RuntimeError(f"trial id {tid} was taken from the queue by another client")
            row.state = TrialState.RUNNING
            row.datetime_start = now
            rows.append(row)
        first = None
        for i in range(n_new):
            row = T(study_id=study_id, number=None, state=TrialState.RUNNING, datetime_start=now)
            session.add(row)
            session.flush()
            if first is None:
                first = row.count_past_trials(session)
            row.number = first + i
            rows.append(row)
        session.flush()
        ids = [r.trial_id for r in rows]
        _upsert(session, models.TrialSystemAttributeModel, {t: dict(attrs) for t in ids})
        session.add_all([models.TrialHeartbeatModel(trial_id=t) for t in ids])
        out = [(r.trial_id, r.number) for r in rows]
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
) -> set[int]:
    """Write what changed from ``old`` to ``new`` for each (old, new) pair of ``changes`` (new
    parameters, changed system and user attributes, the values and a finished state) and the
    study system attributes ``study_attrs``, in one transaction on an RDB. ``old`` is the
    trial as the storage holds it. Returns the ids of the trials left alone because the
    storage no longer has them RUNNING."""
    if isinstance(storage, RDBStorage):
        return _publish_rdb(storage, study_id, changes, study_attrs)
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
    storage: RDBStorage,
    study_id: int,
    changes: Sequence[tuple[FrozenTrial, FrozenTrial]],
    study_attrs: Mapping[str, Any],
) -> set[int]:
    T = models.TrialModel
    skipped: set[int] = set()
    with _create_scoped_session(storage.scoped_session, True) as session:
        ids = [new._trial_id for _, new in changes]
        rows = {
            r.trial_id: r
            for r in session.scalars(
                sqlalchemy.select(T).where(T.trial_id.in_(ids)).with_for_update()
            )
        }
        now = dt.datetime.now()
        sys_attrs: dict[int, dict[str, Any]] = {}
        user_attrs: dict[int, dict[str, Any]] = {}
        params, values = [], []
        for old, new in changes:
            tid = new._trial_id
            row = rows.get(tid)
            if row is None or row.state != TrialState.RUNNING:
                skipped.add(tid)
                continue
            for name in new.params.keys() - old.params.keys():
                d = new.distributions[name]
                params.append(
                    models.TrialParamModel(
                        trial_id=tid,
                        param_name=name,
                        param_value=d.to_internal_repr(new.params[name]),
                        distribution_json=distribution_to_json(d),
                    )
                )
            sys_attrs[tid] = _diff(old.system_attrs, new.system_attrs)
            user_attrs[tid] = _diff(old.user_attrs, new.user_attrs)
            if new.state.is_finished():
                for objective, v in enumerate(new.values or []):
                    stored, kind = models.TrialValueModel.value_to_stored_repr(v)
                    values.append(
                        models.TrialValueModel(
                            trial_id=tid, objective=objective, value=stored, value_type=kind
                        )
                    )
                row.state = new.state
                row.datetime_complete = new.datetime_complete or now
        session.add_all(params + values)
        _upsert(session, models.TrialSystemAttributeModel, sys_attrs)
        _upsert(session, models.TrialUserAttributeModel, user_attrs)
        if study_attrs:
            m = models.StudySystemAttributeModel
            old_rows = {
                r.key: r
                for r in session.scalars(
                    sqlalchemy.select(m).where(m.study_id == study_id, m.key.in_(list(study_attrs)))
                )
            }
            for k, v in study_attrs.items():
                if k in old_rows:
                    old_rows[k].value_json = json.dumps(v)
                else:
                    session.add(m(study_id=study_id, key=k, value_json=json.dumps(v)))
    return skipped


def _upsert(
    session: Any,
    model: type[models.TrialSystemAttributeModel] | type[models.TrialUserAttributeModel],
    attrs: Mapping[int, Mapping[str, Any]],
) -> None:
    """Set the attributes ``attrs`` (trial id → key → value) of ``model``'s table: an existing
    row is updated, a missing one inserted."""
    attrs = {t: a for t, a in attrs.items() if a}
    if not attrs:
        return
    existing = {
        (r.trial_id, r.key): r
        for r in session.scalars(sqlalchemy.select(model).where(model.trial_id.in_(list(attrs))))
    }
    for tid, kv in attrs.items():
        for k, v in kv.items():
            text = json.dumps(v)
            row = existing.get((tid, k))
            if row is None:
                session.add(model(trial_id=tid, key=k, value_json=text))
            else:
                row.value_json = text
