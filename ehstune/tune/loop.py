"""The tuning loop of one worker: batch ask → one kernel call → tell, until the target.

Several workers (processes or machines) may share one storage. Counting the missing trials and
asking for them happens under the storage's claim lock; stale RUNNING trials are failed (and
retried with the same parameters) by whichever worker sees them first. Stop signals are
honoured at safe points (:mod:`ehstune.tune.signals`): the unfinished trials of the round are
failed, with the reason stored, and never a trial that was already told.
"""

from __future__ import annotations

import signal
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np
import optuna
import redis.exceptions
import sqlalchemy.exc
from optuna.samplers import BaseSampler
from optuna.trial import Trial, TrialState

from ..analysis.stability import PerturbationBounds
from ..controllers import REGISTRY, Gains, get
from ..errors import ConfigError, EhstuneError, Interrupted
from ..sim.governor import Governor
from ..sim.scenarios import ScenarioSet
from ..study import Study
from .dashboard import record_constraints
from .evaluation import Evaluation, evaluate_batch
from .records import INFO, counts, info_record, study_name, told_state
from .signals import StopSignals
from .stale import FAIL_REASON, WORKER, fail_stale_trials, running_trials, waiting_note, worker_tag
from .storage import GRACE_S, HEARTBEAT_S, BatchHeartbeat, Storage, claim_lock, open_storage

Progress = Callable[[str, int, int, int, optuna.Study], None]


def sampler_seed(seed: int, controller: str, worker: int, n_before: int) -> int:
    """Sampler seed of one worker: distinct per controller, worker and resume point.

    A fresh single-worker run (worker 0, no trials yet) is reproducible from ``seed``; parallel
    workers and resumed runs do not repeat each other's proposals.
    """
    ss = np.random.SeedSequence([seed, REGISTRY.index(controller), worker, n_before])
    return int(ss.generate_state(1)[0])


def make_sampler(study: Study, controller: str, seed: int) -> BaseSampler:
    """The study's sampler with the given seed (constraints come from ``set_constraint``)."""
    s = seed
    kind = study.study.sampler
    if kind == "nsga2":
        return optuna.samplers.NSGAIISampler(population_size=study.study.population, seed=s)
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
) -> None:
    """Work on every controller's study until each has ``target`` evaluated trials.

    Each round asks up to one population of trials, evaluates them in one kernel call and
    tells them. ``worker`` is this worker's index, which enters its sampler seed; ``note``
    receives what the worker waits for when it has nothing to ask and trials are silent.
    """
    storage = open_storage(url)
    tag = worker_tag()
    for c in study.study.controllers:
        name = study_name(study, c)
        study_id = storage.get_study_id_from_name(name)
        n_before = len(storage.get_all_trials(study_id, deepcopy=False))
        s = optuna.load_study(
            study_name=name,
            storage=storage,
            sampler=make_sampler(study, c, sampler_seed(seed, c, worker, n_before)),
        )
        while True:
            stop.check()
            fail_stale_trials(s, storage, GRACE_S)
            done, running, feas = counts(s)
            if progress:
                progress(c, done, target, feas, s)
            if done >= target:
                break
            with claim_lock(storage, s.study_name):
                done, running, _ = counts(s)
                k = min(study.study.population, target - done - running)
                asked = _ask(s, k, stop, tag) if k > 0 else []
            if not asked:  # the rest is being worked on elsewhere (or is about to go stale)
                msg = waiting_note(running_trials(storage, study_id), GRACE_S, 2 * HEARTBEAT_S)
                if msg and note:
                    note(f"{c}: {msg}")
                stop.sleep(HEARTBEAT_S)
                continue
            _round(s, storage, study, c, asked, scenarios, bounds, stop)


def _ask(s: optuna.Study, k: int, stop: StopSignals, tag: str) -> list[Trial]:
    """Ask ``k`` trials, each with its first heartbeat and owner at once (stale detection).

    A stop signal fails the trials asked so far, so none is left RUNNING.
    """
    asked: list[Trial] = []
    try:
        with _quiet_optuna():
            for _ in range(k):
                t = s.ask()
                asked.append(t)
                s._storage.record_heartbeat(t._trial_id)  # type: ignore[attr-defined]
                s._storage.set_trial_system_attr(t._trial_id, WORKER, tag)
                stop.check()
    except BaseException as err:
        fail_unfinished(s, asked, _why(err))
        raise
    return asked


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
    n = 0
    for t in trials:
        try:
            if s._storage.get_trial(t._trial_id).state != TrialState.RUNNING:
                continue
            s._storage.set_trial_system_attr(t._trial_id, FAIL_REASON, reason)
            if s._storage.set_trial_state_values(t._trial_id, state=TrialState.FAIL):
                n += 1
        except optuna.exceptions.UpdateFinishedTrialError:
            continue
        except (sqlalchemy.exc.SQLAlchemyError, optuna.exceptions.StorageInternalError):
            break
        except redis.exceptions.RedisError:  # a journal storage on a lost Redis server
            break
    return n


def _tell(
    s: optuna.Study, trial: Trial, ev: Evaluation, gains: Gains, gov: Governor | None = None
) -> None:
    """Store constraints (by name and as the dashboard's list), one info record, the values."""
    record_constraints(trial, ev.constraints)
    trial.set_user_attr(INFO, info_record(ev, gains, gov))
    state = told_state(ev.diverged)
    frozen = s.tell(trial, ev.values if state == TrialState.COMPLETE else None, state=state)
    if frozen.state != state:  # optuna refused the values: never loop on that
        raise EhstuneError(f"optuna stored trial {trial.number} as {frozen.state.name}")


def _round(
    s: optuna.Study,
    storage: Storage,
    study: Study,
    c: str,
    asked: list[Trial],
    scenarios: ScenarioSet,
    bounds: PerturbationBounds,
    stop: StopSignals,
) -> None:
    """Evaluate the ``asked`` trials in one kernel call and tell them.

    A stop signal during the batch is honoured after the tells (the results are there); on an
    error the trials of this round that are not told yet are failed, so that a later run asks
    new ones at once instead of waiting for them to go stale.
    """
    told: set[int] = set()
    try:
        gains, govs, ok, bad = [], [], [], []
        for t in asked:
            try:
                g = suggest_gains(t, study, c)
                govs.append(suggest_governor(t, study))
                gains.append(g)
                ok.append(t)
            except ValueError as err:  # e.g. a non-positive cross-term denominator
                bad.append((t, str(err).splitlines()[-1]))
        with BatchHeartbeat(storage, [t._trial_id for t in asked]):
            evals = evaluate_batch(study, c, gains, scenarios, bounds, govs)
        for t, ev, g, gv in zip(ok, evals, gains, govs, strict=True):
            _tell(s, t, ev, g, gv)
            told.add(t.number)
        for t, why in bad:  # recorded as infeasible, so a bad range cannot loop forever
            record_constraints(t, {"invalid_gains": 1.0})
            info = {"feasible": False, "diverged": False, "reason": f"invalid gains: {why}"}
            t.set_user_attr(INFO, info)
            s.tell(t, state=told_state(True))
            told.add(t.number)
    except BaseException as err:
        fail_unfinished(s, [t for t in asked if t.number not in told], _why(err))
        raise
    stop.check()
