"""The start of a tuning round in one transaction: the claim lock, the sync of the in-memory
copy, the claim of the new trials and their parameters.

A round used to open a transaction for each of these (two reads for the sync, a connection of
its own for the claim lock, the claim, the parameters): on a database server each is a round
trip or several, which the server answers only when it gets the CPU. On optuna's RDB storage
:func:`round_transaction` opens one session for all of them; on PostgreSQL the claim lock is
then the transaction's own advisory lock (released by its commit), elsewhere the lock of
:func:`~ehstune.tune.storage.claim_lock` held until the commit. Nothing of the round is seen
by other clients before the commit, and a kill before it leaves nothing behind. Other storages
(a journal) get the claim lock and optuna's API, one call at a time, as before.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import sqlalchemy
import sqlalchemy.orm
from optuna.storages import BaseStorage, RDBStorage
from optuna.storages._rdb import models
from optuna.trial import FrozenTrial

from .storage import Storage, claim_lock, lock_key

__all__ = ["read_session", "read_since", "read_study", "round_transaction"]


@contextmanager
def read_session(storage: BaseStorage) -> Iterator[Any]:
    """One session (one transaction) of an RDB ``storage`` for several reads; None for any
    other storage (read through its API)."""
    if not isinstance(storage, RDBStorage):
        yield None
        return
    with sqlalchemy.orm.Session(storage.engine) as session, session.begin():
        yield session


def read_study(
    storage: BaseStorage, name: str, session: Any = None
) -> tuple[int, list[Any], dict[str, Any]]:
    """The id, directions and user attributes of study ``name`` (in ``session`` when given,
    with optuna's own queries; raises ``KeyError`` when there is no such study)."""
    if session is None:
        sid = storage.get_study_id_from_name(name)
        return sid, list(storage.get_study_directions(sid)), storage.get_study_user_attrs(sid)
    study = models.StudyModel.find_or_raise_by_name(name, session)
    sid = study.study_id
    dirs = sorted(
        models.StudyDirectionModel.where_study_id(sid, session), key=lambda d: d.objective
    )
    attrs = models.StudyUserAttributeModel.where_study_id(sid, session)
    return sid, [d.direction for d in dirs], {a.key: json.loads(a.value_json) for a in attrs}


@contextmanager
def round_transaction(storage: Storage, name: str, merged: bool = True) -> Iterator[Any]:
    """Hold the claim lock of study ``name`` and yield one open session of ``storage`` (an
    RDB, with ``merged``), committed on leaving (rolled back on an error); else yield None
    under :func:`~ehstune.tune.storage.claim_lock`."""
    if not merged or not isinstance(storage, RDBStorage):
        with claim_lock(storage, name):
            yield None
        return
    if storage.engine.dialect.name == "postgresql":
        with sqlalchemy.orm.Session(storage.engine) as session, session.begin():
            session.execute(
                sqlalchemy.text("SELECT pg_advisory_xact_lock(:k)"), {"k": lock_key(name)}
            )
            yield session
        return
    with claim_lock(storage, name):  # released after the commit
        with sqlalchemy.orm.Session(storage.engine) as session, session.begin():
            yield session


def read_since(
    storage: BaseStorage, study_id: int, ids: set[int], after_id: int, session: Any = None
) -> tuple[list[FrozenTrial], dict[str, Any]]:
    """The trials of ``ids`` and those with an id above ``after_id`` (by id), and the study's
    system attributes; in ``session`` when given (an RDB's, :func:`round_transaction`)."""
    if session is None or not isinstance(storage, RDBStorage):
        if isinstance(storage, RDBStorage):
            trials = storage._get_trials(study_id, None, ids, after_id)
        else:
            trials = [
                t
                for t in storage.get_all_trials(study_id, deepcopy=True)
                if t._trial_id in ids or t._trial_id > after_id
            ]
        return trials, storage.get_study_system_attrs(study_id)
    T = models.TrialModel
    ids = {i for i in ids if i <= after_id}
    newer = T.trial_id > after_id
    query = (
        session.query(T)
        .options(
            sqlalchemy.orm.selectinload(T.params),
            sqlalchemy.orm.selectinload(T.values),
            sqlalchemy.orm.selectinload(T.user_attributes),
            sqlalchemy.orm.selectinload(T.system_attributes),
            sqlalchemy.orm.selectinload(T.intermediate_values),
        )
        .filter(T.study_id == study_id)
        .filter(sqlalchemy.or_(T.trial_id.in_(ids), newer) if ids else newer)
        .order_by(T.trial_id)
    )  # optuna's own query (RDBStorage._get_trials), in this session
    trials = [storage._build_frozen_trial_from_trial_model(t) for t in query.all()]
    m = models.StudySystemAttributeModel.__table__
    rows = session.execute(
        sqlalchemy.select(m.c.key, m.c.value_json)
        .where(m.c.study_id == study_id)
        .order_by(m.c.study_system_attribute_id)
    )
    return trials, {k: json.loads(v) for k, v in rows}
