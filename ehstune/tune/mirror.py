"""The sampler's in-memory copy of one controller's optuna study, kept in step with the storage.

optuna's samplers read every trial of the study for each proposal (``suggest_float`` reads
them all again, per parameter), which on an RDB costs SQL that grows with the square of the
trial count. Here the sampler works on an :class:`optuna.storages.InMemoryStorage` copy of
the study whose trials carry the storage's own trial ids and numbers, so it sees exactly
what it would read from the storage and proposes the same parameters. The copy is brought up
to date from the storage before each generation (:meth:`Mirror.sync`: only trials created
since, and those not finished, are read), and what the worker and the sampler write into it
is written back in batches (:mod:`.batchwrite`): claiming a generation, its parameters, its
results, each in one transaction.
"""

from __future__ import annotations

import copy
import logging
from collections import deque
from collections.abc import Mapping
from typing import Any

import optuna
from optuna.samplers import BaseSampler
from optuna.storages import BaseStorage, InMemoryStorage
from optuna.trial import FrozenTrial, Trial, TrialState

from .batchwrite import claim_trials, publish
from .roundtx import read_session, read_since, read_study


class _IdStorage(InMemoryStorage):
    """An in-memory storage whose trials have the ids the shared storage gave them."""

    def __init__(self) -> None:
        super().__init__()
        self.next_ids: deque[int] = deque()

    def create_new_trial(self, study_id: int, template_trial: FrozenTrial | None = None) -> int:
        if template_trial is None and self.next_ids:
            self._set_next_id(self.next_ids.popleft())
        return super().create_new_trial(study_id, template_trial)

    def _set_next_id(self, trial_id: int) -> None:
        if trial_id <= self._max_trial_id:
            raise RuntimeError(f"trial id {trial_id} is not newer than {self._max_trial_id}")
        self._max_trial_id = trial_id - 1

    def add_copy(self, study_id: int, trial: FrozenTrial) -> None:
        """Add a copy of the storage's ``trial`` (same id, same number)."""
        self._set_next_id(trial._trial_id)
        self.create_new_trial(study_id, template_trial=trial)
        if self.get_trial(trial._trial_id).number != trial.number:
            raise RuntimeError(f"trial {trial.number}: the in-memory copy is out of step")

    def replace(self, trial: FrozenTrial) -> None:
        """Replace the copy of ``trial`` by the storage's current version."""
        self._set_trial(trial._trial_id, copy.deepcopy(trial))


def _empty_running(trial_id: int, number: int) -> FrozenTrial:
    return FrozenTrial(number, TrialState.RUNNING, None, None, None, {}, {}, {}, {}, {}, trial_id)


class Mirror:
    """An in-memory copy of the study ``name`` of ``storage`` for ``sampler`` to work on."""

    def __init__(self, storage: BaseStorage, name: str) -> None:
        self.storage = storage
        self._mem = _IdStorage()
        self._study_attrs: dict[str, Any] = {}
        self._last_id = -1
        self._stored: dict[int, FrozenTrial] = {}  # what the storage holds of our trials
        self.last_claimed: list[int] = []
        with read_session(storage) as session:  # one transaction on an RDB
            self.study_id, directions, user_attrs = read_study(storage, name, session)
            quiet = logging.getLogger(InMemoryStorage.__module__)  # no "new study in memory"
            level = quiet.level
            quiet.setLevel(logging.WARNING)
            try:
                self._sid = self._mem.create_new_study(directions, name)
            finally:
                quiet.setLevel(level)
            for k, v in user_attrs.items():
                self._mem.set_study_user_attr(self._sid, k, v)
            self.study = optuna.load_study(
                study_name=name, storage=self._mem, sampler=optuna.samplers.RandomSampler(0)
            )
            self.sync(session)

    def use_sampler(self, sampler: BaseSampler) -> None:
        self.study.sampler = sampler

    @property
    def n_trials(self) -> int:
        return len(self._mem.get_all_trials(self._sid, deepcopy=False))

    def running(self) -> int:
        """How many trials the copy holds RUNNING (as of the last :meth:`sync`)."""
        return len(
            self._mem.get_all_trials(self._sid, deepcopy=False, states=(TrialState.RUNNING,))
        )

    def sync(self, session: Any = None) -> None:
        """Read the trials created in the storage since the last sync and the current state
        of those the copy holds unfinished; the study's system attributes too (``session``:
        in that open session of the storage, :func:`.roundtx.round_transaction`)."""
        open_ = {
            t._trial_id
            for t in self._mem.get_all_trials(self._sid, deepcopy=False)
            if not t.state.is_finished()
        }
        trials, attrs = read_since(self.storage, self.study_id, open_, self._last_id, session)
        for t in trials:
            if t._trial_id > self._last_id:
                self._mem.add_copy(self._sid, t)
                self._last_id = t._trial_id
            else:
                self._mem.replace(t)
        for k, v in attrs.items():
            if self._study_attrs.get(k) != v:
                self._mem.set_study_system_attr(self._sid, k, v)
        self._study_attrs = copy.deepcopy(attrs)

    def trials(self) -> list[FrozenTrial]:
        """Every trial of the study as the storage holds it now, by number: the copy, brought
        up to date (:meth:`sync`: only the trials created since and those not finished are
        read, finished trials never change)."""
        with read_session(self.storage) as session:
            self.sync(session)
        return self._mem.get_all_trials(self._sid, deepcopy=False)

    def revise(self, trial: FrozenTrial) -> None:
        """Replace the copy of a finished trial by ``trial`` (the same trial re-evaluated on a
        larger tuning set, :mod:`.adaptive`); the storage keeps what it was told."""
        self._mem.replace(trial)

    def ask(self, k: int, attrs: Mapping[str, Any], session: Any = None) -> list[Trial]:
        """Claim ``k`` trials in the storage (one transaction, or in ``session``: RUNNING,
        heartbeat, ``attrs``) and ask them of the sampler in the same order as ``Study.ask``
        on the storage would (queued WAITING trials first). Call after :meth:`sync`, under
        the claim lock."""
        waiting = self._mem.get_all_trials(self._sid, deepcopy=False, states=(TrialState.WAITING,))
        waiting = waiting[:k]
        before = {t._trial_id: copy.deepcopy(t) for t in waiting}
        claimed = claim_trials(
            self.storage,
            self.study_id,
            [t._trial_id for t in waiting],
            k - len(waiting),
            attrs,
            session,
        )
        self.last_claimed = [tid for tid, _ in claimed]  # to fail them if the ask breaks off
        self._mem.next_ids.extend(tid for tid, _ in claimed[len(waiting) :])
        asked = []
        for tid, number in claimed:
            t = self.study.ask()
            if (t._trial_id, t.number) != (tid, number):
                raise RuntimeError(
                    f"trial {number}: the in-memory copy asked {t.number} (out of step)"
                )
            for key, v in attrs.items():
                self._mem.set_trial_system_attr(tid, key, v)
            old = before.get(tid) or _empty_running(tid, number)
            old.state = TrialState.RUNNING
            old.system_attrs.update(attrs)
            self._stored[tid] = old
            asked.append(t)
        self._last_id = max(self._last_id, *(tid for tid, _ in claimed))
        return asked

    def publish(self, trials: list[Trial], session: Any = None) -> set[int]:
        """Write what changed in ``trials`` (and the study's system attributes) to the storage
        in one transaction (or in ``session``, the one that claimed them); the ids of those
        the storage no longer had RUNNING, whose copies are replaced by the storage's
        version."""
        changes = [
            (self._stored[t._trial_id], self._mem.get_trial(t._trial_id))
            for t in trials
            if t._trial_id in self._stored
        ]
        mine = self._mem.get_study_system_attrs(self._sid)
        study_attrs = {k: v for k, v in mine.items() if self._study_attrs.get(k) != v}
        skipped = publish(self.storage, self.study_id, changes, study_attrs, session)
        self._study_attrs.update(copy.deepcopy(study_attrs))
        for _, new in changes:
            tid = new._trial_id
            if tid in skipped:
                self._mem.replace(self.storage.get_trial(tid))
                self._stored.pop(tid, None)
            elif new.state.is_finished():
                self._stored.pop(tid, None)
            else:
                self._stored[tid] = copy.deepcopy(new)
        return skipped
