"""The tuning loop of one worker: batch ask → one kernel call → tell, until the target.

The sampler works on an in-memory copy of each study (:mod:`.mirror`); a round claims one
generation of trials in the storage (one transaction: RUNNING, heartbeat, owner), asks the
sampler for them, stores their parameters, evaluates them in one kernel call (or shares the
batch out to evaluation processes, :mod:`.workers`) and stores their results (one
transaction), in the order they were asked. Several workers (processes or machines) may share
one storage: counting the missing trials and claiming them happens under the storage's claim
lock; stale RUNNING trials are failed (and retried with the same parameters) by whichever
worker sees them first. Stop signals are honoured at safe points
(:mod:`ehstune.tune.signals`): the unfinished trials of the round are failed, with the reason
stored, and never a trial that was already told.
"""

from __future__ import annotations

import signal
import sys
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, NamedTuple

import numpy as np
import optuna
import redis.exceptions
import sqlalchemy.exc
from optuna.distributions import BaseDistribution
from optuna.samplers import BaseSampler
from optuna.storages import BaseStorage
from optuna.study._tell import _tell_with_warning
from optuna.trial import FrozenTrial, Trial, TrialState

from ..analysis.stability import PerturbationBounds
from ..controllers import REGISTRY, Gains, get
from ..errors import ConfigError, EhstuneError, Interrupted
from ..sim.governor import Governor
from ..sim.scenarios import ScenarioSet
from ..study import Study
from .adaptive import TuningSet
from .clock import Clock
from .dashboard import record_constraints
from .evaluation import Evaluation, evaluate_batch
from .mirror import Mirror
from .records import INFO, counts, info_record, study_name, told_state
from .roundtx import round_transaction
from .signals import StopSignals
from .stale import FAIL_REASON, fail_stale_trials, owner_attrs, running_trials, waiting_note
from .storage import GRACE_S, HEARTBEAT_S, BatchHeartbeat, Storage, open_storage

Progress = Callable[[str, int, int, int, optuna.Study], None]


def sampler_seed(seed: int, controller: str, worker: int, n_before: int, replicate: int = 0) -> int:
    """Sampler seed of one worker: distinct per controller, worker, resume point and replicate.

    A fresh single-worker run (worker 0, no trials yet) is reproducible from ``seed``; parallel
    workers and resumed runs do not repeat each other's proposals. Replicate 0 has the seeds
    of a study without replicates; replicate r ≥ 1 appends r to the entropy.
    """
    key = [seed, REGISTRY.index(controller), worker, n_before]
    ss = np.random.SeedSequence([*key, replicate] if replicate else key)
    return int(ss.generate_state(1)[0])


def replicate_seeds(study: Study) -> dict[str, list[int]]:
    """Controller → the sampler seed of each replicate's fresh single-worker run
    (:func:`sampler_seed` of worker 0 before any trial; a resumed or parallel run derives its
    own by the same rule): ``study.json``'s ``replicate_seeds``."""
    seed, reps = study.study.seed, range(study.study.replicates)
    return {c: [sampler_seed(seed, c, 0, 0, r) for r in reps] for c in study.study.controllers}


class _NSGAIISampler(optuna.samplers.NSGAIISampler):
    """optuna's NSGA-II, with each generation's parent population looked up once.

    optuna finds the cached parents of a generation by scanning every trial of the study
    for their ids, once per proposal: a cost that grows with the square of the trial count.
    Parents are finished trials, which never change, so the lookup is kept per generation
    and cached id list: the same trials, in the same order, as optuna's scan returns.
    """

    def __init__(self, population_size: int, seed: int) -> None:
        super().__init__(population_size=population_size, seed=seed)
        self._parents: dict[tuple[int, int, tuple[int, ...]], list[FrozenTrial]] = {}
        self._space: dict[str, BaseDistribution] = {}
        self._space_key: tuple[int, int, int] | None = None

    def infer_relative_search_space(
        self, study: optuna.Study, trial: FrozenTrial
    ) -> dict[str, BaseDistribution]:
        """optuna's intersection search space, computed again only when a trial was added or
        completed since: it depends on the completed trials alone, so it is the same for
        every trial of a generation's ask (optuna deep-copied it for each, a third of the
        sampler's time per trial). The distributions are shared, never changed."""
        trials = study._get_trials(deepcopy=False, use_cache=False)
        done = sum(1 for t in trials if t.state == TrialState.COMPLETE)
        key = (study._study_id, len(trials), done)
        if key != self._space_key:
            self._space = super().infer_relative_search_space(study, trial)
            self._space_key = key
        return dict(self._space)

    def get_parent_population(self, study: optuna.Study, generation: int) -> list[FrozenTrial]:
        if generation == 0:
            return []
        key = self._get_parent_cache_key_prefix() + str(generation)
        ids = study._storage.get_study_system_attrs(study._study_id).get(key)
        if ids is None:  # not selected yet: optuna selects and stores them
            return super().get_parent_population(study, generation)
        memo = (study._study_id, generation, tuple(ids))
        if memo not in self._parents:
            self._parents[memo] = super().get_parent_population(study, generation)
        return list(self._parents[memo])


# optuna names a GA sampler's storage keys after its class: keep NSGA-II's, so that stored
# studies, resumes and the dashboard see the same attributes as with optuna's own sampler.
_NSGAIISampler._GENERATION_KEY = optuna.samplers.NSGAIISampler._GENERATION_KEY
_NSGAIISampler._PARENT_CACHE_KEY_PREFIX = optuna.samplers.NSGAIISampler._PARENT_CACHE_KEY_PREFIX


def make_sampler(study: Study, controller: str, seed: int) -> BaseSampler:
    """The study's sampler with the given seed (constraints come from ``set_constraint``)."""
    s = seed
    kind = study.study.sampler
    if kind == "nsga2":
        return _NSGAIISampler(population_size=study.study.population, seed=s)
    if kind == "tpe":
        return optuna.samplers.TPESampler(seed=s, multivariate=True, constant_liar=True)
    if kind == "random":
        return optuna.samplers.RandomSampler(seed=s)
    try:
        import torch  # noqa: F401
    except ImportError:
        raise ConfigError(
            "study.sampler", "'gp' needs PyTorch: pip install 'ehstune[gp]'"
        ) from None
    return optuna.samplers.GPSampler(seed=s)


def suggest_gains(trial: Trial, study: Study, controller: str) -> Gains:
    """Suggest the free gains of ``controller`` from its ``[search]`` ranges (ε derived)."""
    values = {}
    for name, r in study.ranges(controller).items():
        fixed = r.fixed
        values[name] = r.low if fixed else trial.suggest_float(name, r.low, r.high, log=r.log)
    return get(controller).make_gains(values, study.options(controller))


def suggest_governor(trial: Trial, study: Study) -> Governor:
    """The study's ``[governor]`` with the ``[search.governor]`` parameters suggested (optuna
    parameters ``governor.<name>``; a fixed range gives its value)."""
    values = {}
    for name, r in study.governor_ranges().items():
        values[name] = (
            r.low if r.fixed else trial.suggest_float(f"governor.{name}", r.low, r.high, log=r.log)
        )
    return study.governor.with_params(values) if values else study.governor


@contextmanager
def _quiet_optuna() -> Iterator[None]:
    """Hide only optuna's notices about heartbeats outside ``Study.optimize``."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
        warnings.filterwarnings("ignore", "Heartbeat of storage", UserWarning)
        yield


#: Evaluate one batch of gain sets (and their governors) of a controller on a scenario set.
Evaluate = Callable[[str, list[Gains], list[Governor], ScenarioSet], list[Evaluation]]


def run_worker(
    study: Study,
    url: str,
    target: int,
    seed: int,
    scenarios: ScenarioSet,
    bounds: PerturbationBounds,
    stop: StopSignals,
    progress: Progress | None = None,
    worker: int = 0,
    note: Callable[[str], None] | None = None,
    evaluate: Evaluate | None = None,
    clock: Clock | None = None,
    storage: Storage | None = None,
    replicate: int = 0,
    studies: dict[str, optuna.Study] | None = None,
) -> dict[str, Mirror]:
    """Work on every controller's study until each has ``target`` evaluated trials; returns
    each controller's in-memory copy (:class:`.Mirror`), from which the results are built.

    Each round claims up to one population of trials, evaluates them in one kernel call (or
    with ``evaluate``, which must return what :func:`evaluate_batch` would) and tells them.
    ``worker`` is this worker's index, which enters its sampler seed; ``note`` receives what
    the worker waits for when it has nothing to ask and trials are silent, and trials found
    finished elsewhere; ``clock`` accumulates where the time went; ``storage``: ``url``
    already open; ``replicate``: which replicate's studies (:func:`.records.study_name`);
    ``studies``: those studies of ``storage`` already loaded (controller → study).
    """
    clock = clock if clock is not None else Clock()
    log = note or _stderr_note
    if evaluate is None:

        def evaluate(
            c: str, gains: list[Gains], govs: list[Governor], scen: ScenarioSet
        ) -> list[Evaluation]:
            return evaluate_batch(study, c, gains, scen, bounds, govs, clock)

    if storage is None:
        with clock("storage"):
            storage = open_storage(url)
    owner = owner_attrs()
    mirrors: dict[str, Mirror] = {}
    for c in study.study.controllers:
        name = study_name(study, c, replicate)
        with clock("storage"):
            s = (
                studies[c]
                if studies is not None and c in studies
                else optuna.load_study(
                    study_name=name, storage=storage, sampler=optuna.samplers.RandomSampler(0)
                )
            )
            mirror = mirrors[c] = Mirror(storage, name)
        ss = sampler_seed(seed, c, worker, mirror.n_trials, replicate)
        mirror.use_sampler(make_sampler(study, c, ss))
        tset = (
            TuningSet(study, c, replicate, scenarios, storage, mirror.study_id, evaluate)
            if study.adaptive.on
            else None
        )
        while True:
            stop.check()
            with clock("storage"):
                if mirror.running():  # as of the last sync: a new one is seen a round later
                    fail_stale_trials(s, storage, GRACE_S)
                # the sync, the claim and the parameters in one transaction (not around an
                # adaptive step, which evaluates and writes through optuna's API meanwhile)
                with round_transaction(storage, name, merged=tset is None) as session:
                    mirror.sync(session)
                    if tset is not None:
                        with clock("adaptive"):
                            tset.step(mirror, target)
                    done, running, feas = counts(mirror.study)
                    k = min(study.study.population, target - done - running)
                    asked = (
                        _ask(mirror, k, stop, owner, clock, session)
                        if k > 0 and done < target
                        else []
                    )
                    proposal = _propose(mirror, study, c, asked, clock, session)
            if progress:
                progress(c, done, target, feas, mirror.study)
            if done >= target:
                break
            if not asked:  # the rest is being worked on elsewhere (or is about to go stale)
                msg = waiting_note(running_trials(storage, s._study_id), GRACE_S, 2 * HEARTBEAT_S)
                if msg:
                    log(f"{c}: {msg}")
                stop.sleep(HEARTBEAT_S)
                continue
            scen = tset.scenarios if tset is not None else scenarios
            extra = {"scenarios": len(scen)} if tset is not None else {}
            with BatchHeartbeat(storage, [t._trial_id for t in asked]):
                _round(
                    s, mirror, study, c, asked, proposal, evaluate, stop, log, clock, scen, extra
                )
    return mirrors


def _stderr_note(text: str) -> None:
    print(f"ehstune tune: {text}", file=sys.stderr, flush=True)


def _ask(
    mirror: Mirror,
    k: int,
    stop: StopSignals,
    owner: dict[str, str | int],
    clock: Clock,
    session: Any = None,
) -> list[Trial]:
    """Claim and ask ``k`` trials, each with its first heartbeat and owner at once (stale
    detection). A stop signal fails the trials asked so far, so none is left RUNNING (in
    ``session``, the round's transaction, they are rolled back instead)."""
    asked: list[Trial] = []
    try:
        with clock("sampler"), _quiet_optuna():
            asked = mirror.ask(k, owner, session)
        stop.check()
    except BaseException as err:
        if session is None:
            fail_unfinished_ids(mirror.storage, mirror.last_claimed, _why(err))
        raise
    return asked


class Proposal(NamedTuple):
    """The parameters of a round's trials: those with gains (``ok``, their ``gains`` and
    ``govs``), those whose gains are invalid (``bad``, with why) and the ids of those found
    finished in the storage before their parameters were stored (``gone``)."""

    ok: list[Trial]
    gains: list[Gains]
    govs: list[Governor]
    bad: list[tuple[Trial, str]]
    gone: set[int]


def _propose(
    mirror: Mirror,
    study: Study,
    c: str,
    asked: list[Trial],
    clock: Clock,
    session: Any = None,
) -> Proposal:
    """Suggest the ``asked`` trials' parameters and store them (in ``session``, the round's
    transaction that claimed them, or one of their own). On an error outside a session the
    trials are failed, so that a later run asks new ones at once."""
    gains: list[Gains] = []
    govs: list[Governor] = []
    ok: list[Trial] = []
    bad: list[tuple[Trial, str]] = []
    if not asked:
        return Proposal(ok, gains, govs, bad, set())
    try:
        with clock("sampler"):
            for t in asked:
                try:
                    g = suggest_gains(t, study, c)
                    govs.append(suggest_governor(t, study))
                    gains.append(g)
                    ok.append(t)
                except ValueError as err:  # e.g. a non-positive cross-term denominator
                    bad.append((t, str(err).splitlines()[-1]))
        gone = mirror.publish(asked, session)
    except BaseException as err:
        if session is None:
            fail_unfinished_ids(mirror.storage, [t._trial_id for t in asked], _why(err))
        raise
    if gone:  # failed elsewhere since they were claimed: not evaluated
        keep = [t._trial_id not in gone for t in ok]
        ok = [t for t, k in zip(ok, keep, strict=True) if k]
        gains = [g for g, k in zip(gains, keep, strict=True) if k]
        govs = [g for g, k in zip(govs, keep, strict=True) if k]
        bad = [(t, why) for t, why in bad if t._trial_id not in gone]
    return Proposal(ok, gains, govs, bad, gone)


def _why(err: BaseException) -> str:
    """The reason stored on a trial failed because of ``err``."""
    if isinstance(err, Interrupted):
        return f"interrupted by {signal.Signals(err.signum).name}"
    return f"{type(err).__name__}: {' '.join(str(err).split())[:160]}"


def fail_unfinished(s: optuna.Study, trials: list[Trial], reason: str) -> int:
    """Fail those of ``trials`` that are still RUNNING, storing ``reason``; how many.

    A trial already told (or failed elsewhere) is left alone. When the storage itself fails
    (full disk, lost server) the rest stay RUNNING and go stale, to be failed by the next run.
    """
    return fail_unfinished_ids(s._storage, [t._trial_id for t in trials], reason)


def fail_unfinished_ids(storage: BaseStorage, trial_ids: list[int], reason: str) -> int:
    """:func:`fail_unfinished` by trial id."""
    n = 0
    for tid in trial_ids:
        try:
            if storage.get_trial(tid).state != TrialState.RUNNING:
                continue
            storage.set_trial_system_attr(tid, FAIL_REASON, reason)
            if storage.set_trial_state_values(tid, state=TrialState.FAIL):
                n += 1
        except optuna.exceptions.UpdateFinishedTrialError:
            continue
        except (sqlalchemy.exc.SQLAlchemyError, optuna.exceptions.StorageInternalError):
            break
        except redis.exceptions.RedisError:  # a journal storage on a lost Redis server
            break
    return n


def _tell(
    s: optuna.Study,
    trial: Trial,
    ev: Evaluation,
    gains: Gains,
    gov: Governor | None = None,
    extra: dict[str, int] | None = None,
) -> None:
    """Store constraints (by name and as the dashboard's list), one info record, the values.

    ``Study.tell`` less its deep copy of the told trial (a third of the tell's time), which
    is only looked at for its state here."""
    record_constraints(trial, ev.constraints)
    trial.set_user_attr(INFO, info_record(ev, gains, gov) | (extra or {}))
    state = told_state(ev.diverged)
    values = ev.values if state == TrialState.COMPLETE else None
    told, _, _ = _tell_with_warning(study=s, trial=trial, value_or_values=values, state=state)
    if told != state:  # optuna refused the values: never loop on that
        raise EhstuneError(f"optuna stored trial {trial.number} as {told.name}")


def _round(
    s: optuna.Study,
    mirror: Mirror,
    study: Study,
    c: str,
    asked: list[Trial],
    proposal: Proposal,
    evaluate: Evaluate,
    stop: StopSignals,
    log: Callable[[str], None],
    clock: Clock,
    scenarios: ScenarioSet,
    extra: dict[str, int],
) -> None:
    """Evaluate the ``asked`` trials (their parameters stored: ``proposal``) in one call on
    ``scenarios`` and store their results (info records with ``extra``), in the order they
    were asked.

    A stop signal during the batch is honoured after the results are stored; on an error
    the trials of this round that are not stored yet are failed, so that a later run asks
    new ones at once instead of waiting for them to go stale. A trial found finished in the
    storage meanwhile (failed elsewhere) is reported to ``log`` and left as it is.
    """
    told: set[int] = set()
    m = mirror.study
    ok, gains, govs, bad, gone = proposal
    try:
        evals = evaluate(c, gains, govs, scenarios) if gains else []
        with clock("sampler"):
            for t, ev, g, gv in zip(ok, evals, gains, govs, strict=True):
                _tell(m, t, ev, g, gv, extra)
            for t, why in bad:  # recorded as infeasible, so a bad range cannot loop forever
                record_constraints(t, {"invalid_gains": 1.0})
                info = {"feasible": False, "diverged": False, "reason": f"invalid gains: {why}"}
                t.set_user_attr(INFO, info)
                m.tell(t, state=told_state(True))
        with clock("storage"):
            gone = gone | mirror.publish([t for t in asked if t._trial_id not in gone])
        told = {t._trial_id for t in asked}
        for t in asked:
            if t._trial_id in gone:
                log(f"{c}: trial {t.number} was already finished in the storage; its result "
                    "was not stored")  # fmt: skip
    except BaseException as err:
        left = [t._trial_id for t in asked if t._trial_id not in told]
        fail_unfinished_ids(s._storage, left, _why(err))
        raise
    stop.check()
