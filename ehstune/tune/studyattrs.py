"""The study attributes a tuning run keeps beside each optuna study, read once and written in
one transaction per study.

Each study holds the user attributes ``objectives``, ``gain_names`` (written when the study
is created), ``evaluation_digest`` (what decides a trial's values: a run evaluated otherwise
must not add trials to it), ``constraint_names`` (the order of the dashboard's constraint
list) and optuna's metric names (the system attribute of ``Study.set_metric_names``). Through
optuna's API each is a transaction of its own and each check a read; on a database server
that was about a hundred round trips for a four-controller study. On optuna's RDB storage
the writes go to optuna's own tables with optuna's JSON encoding (as :mod:`.batchwrite`);
any other storage gets them through its public API.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

import optuna
import sqlalchemy
from optuna.storages import BaseStorage, RDBStorage
from optuna.storages._rdb import models
from optuna.storages._rdb.storage import _create_scoped_session

from ..errors import ConfigError

#: optuna's system attribute for the objective names (``Study.set_metric_names``).
METRIC_NAMES_KEY = optuna.study.study._SYSTEM_ATTR_METRIC_NAMES


class StudyAttrs:
    """What one study needs written: ``user`` and ``system`` attributes (key → value)."""

    def __init__(self) -> None:
        self.user: dict[str, Any] = {}
        self.system: dict[str, Any] = {}


def needed_attrs(
    storage: BaseStorage,
    study_id: int,
    name: str,
    expected: Mapping[str, Any],
    digest: str,
) -> StudyAttrs:
    """Read the study's attributes (two reads) and return those to write: ``expected`` (user
    attributes, e.g. ``constraint_names``) where they differ, ``objectives`` as the metric
    names, the digest when there is none. Raises ``ConfigError`` (key ``study``) when the
    stored digest differs: the storage holds this study evaluated otherwise."""
    user = storage.get_study_user_attrs(study_id)
    system = storage.get_study_system_attrs(study_id)
    old = user.get("evaluation_digest")
    if old is not None and old != digest:
        raise ConfigError(
            "study",
            f"storage already holds {name!r} evaluated differently (changed seed, "
            "[uncertainty], [plant], [simulation], [reference], [objectives], [stability] "
            "or [search]); use a new study name or storage",
        )
    out = StudyAttrs()
    if old is None:
        out.user["evaluation_digest"] = digest
    for k, v in expected.items():
        if k == "gain_names" and k in user:
            continue  # written once, with ``objectives``, when the study was created
        if k == "objectives" and "gain_names" in user:
            continue
        if user.get(k) != v:
            out.user[k] = v
    objectives = list(expected["objectives"])
    if system.get(METRIC_NAMES_KEY) != objectives:
        out.system[METRIC_NAMES_KEY] = objectives
    return out


def write_attrs(storage: BaseStorage, study_id: int, attrs: StudyAttrs) -> None:
    """Write ``attrs`` (one transaction on an RDB)."""
    if not attrs.user and not attrs.system:
        return
    if not isinstance(storage, RDBStorage):
        for k, v in attrs.user.items():
            storage.set_study_user_attr(study_id, k, v)
        for k, v in attrs.system.items():
            storage.set_study_system_attr(study_id, k, v)
        return
    with _create_scoped_session(storage.scoped_session, True) as session:
        models.StudyModel.find_or_raise_by_id(study_id, session, for_update=True)
        _upsert(session, models.StudyUserAttributeModel.__table__, study_id, attrs.user)
        _upsert(session, models.StudySystemAttributeModel.__table__, study_id, attrs.system)


def _upsert(session: Any, table: Any, study_id: int, kv: Mapping[str, Any]) -> None:
    if not kv:
        return
    have = set(
        session.execute(
            sqlalchemy.select(table.c.key).where(
                table.c.study_id == study_id, table.c.key.in_(list(kv))
            )
        ).scalars()
    )
    ins = [
        {"study_id": study_id, "key": k, "value_json": json.dumps(v)}
        for k, v in kv.items()
        if k not in have
    ]
    if ins:
        session.execute(sqlalchemy.insert(table), ins)
    for k in have:  # rare: a changed constraint list or metric names
        session.execute(
            sqlalchemy.update(table)
            .where(table.c.study_id == study_id, table.c.key == k)
            .values(value_json=json.dumps(kv[k]))
        )


def describe(
    storage: BaseStorage,
    studies: Mapping[str, tuple[int, str, Mapping[str, Any]]],
    digest: str,
) -> None:
    """For each controller's study (study id, name, expected user attributes) check the
    digest and write what is missing; every digest is checked before anything is written."""
    plans = [
        (sid, needed_attrs(storage, sid, name, exp, digest)) for sid, name, exp in studies.values()
    ]
    for sid, plan in plans:
        write_attrs(storage, sid, plan)


def expected_attrs(
    objectives: Sequence[str], gain_names: Sequence[str], constraints: Sequence[str]
) -> dict[str, Any]:
    """The user attributes of one controller's study (``objectives`` and ``gain_names`` are
    written once, when the study is created)."""
    return {
        "objectives": list(objectives),
        "gain_names": list(gain_names),
        "constraint_names": list(constraints),
    }
