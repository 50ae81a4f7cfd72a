"""Tuning studies on optuna: batch ask → one kernel call → tell, resumable and distributable.

One multi-objective optuna study per controller, named ``<study>/<controller>``, both in the
same storage (SQLite at ``results/<name>/study.db`` by default, any optuna RDB URL
otherwise). ``trials`` is the total target of COMPLETE trials: re-running after a crash
completes the missing ones. Trials left RUNNING by a dead worker are failed through optuna's
heartbeat and retried with the same parameters.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import optuna
import pandas as pd
from optuna.samplers import BaseSampler
from optuna.storages import RDBStorage, fail_stale_trials
from optuna.study import StudyDirection
from optuna.trial import FrozenTrial, Trial, TrialState

from ..analysis.stability import PerturbationBounds, estimate_study_bounds
from ..controllers import REGISTRY, Gains, get
from ..errors import ConfigError, EhstuneError
from ..sim.metrics import METRIC_NAMES
from ..sim.scenarios import ScenarioSet
from ..study import Study
from .dashboard import describe_study, record_constraints
from .evaluation import Evaluation, constraint_keys, diverged_values, evaluate_batch
from .progress import TuneProgress
from .results import TRIAL_BASE_COLUMNS, build_meta, gain_columns, write_results
from .storage import HEARTBEAT_S, BatchHeartbeat, claim_lock, open_storage, storage_url
from .workers import run_processes


@dataclass(frozen=True)
class TuneOptions:
    """Options of one ``tune`` run (command-line overrides of the study file)."""

    trials: int | None = None  # total target per controller; None = [study].trials
    storage: str | None = None  # optuna RDB URL; None = [study].storage or SQLite default
    seed: int | None = None  # None = [study].seed
    results_root: str = "results"

    def __post_init__(self) -> None:
        if self.trials is not None and self.trials < 1:
            raise ConfigError("--trials", "must be >= 1")
        if self.seed is not None and not 0 <= self.seed < 2**32:
            raise ConfigError("--seed", "must be in [0, 2^32)")


def study_name(study: Study, controller: str) -> str:
    """Name of the optuna study of ``controller``: ``<study>/<controller>``."""
    return f"{study.name}/{controller}"


def trial_info(t: FrozenTrial) -> dict[str, Any]:
    """ehstune's record of a trial (metrics, margins, gains, feasibility, reason)."""
    return dict(t.user_attrs.get("ehstune") or {})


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
    """Suggest the free gains of ``controller`` from its ``[search]`` ranges (derived ones
    such as ε follow)."""
    values = {}
    for name, r in study.ranges(controller).items():
        fixed = r.fixed
        values[name] = r.low if fixed else trial.suggest_float(name, r.low, r.high, log=r.log)
    return get(controller).make_gains(values, study.options(controller))


def create_studies(study: Study, storage: RDBStorage) -> dict[str, optuna.Study]:
    """Create (or load) one optuna study per controller; enqueue the paper's gains first
    (for a controller that has paper gains)."""
    out: dict[str, optuna.Study] = {}
    directions: list[StudyDirection] = [StudyDirection.MINIMIZE] * len(study.objectives.names)
    for c in study.study.controllers:
        s = optuna.create_study(
            storage=storage,
            study_name=study_name(study, c),
            directions=directions,
            load_if_exists=True,
        )
        if not s.trials:
            spec = get(c)
            if spec.paper is not None:
                free = {n for n, r in study.ranges(c).items() if not r.fixed}
                params = {k: v for k, v in spec.paper.items() if k in free}
                s.enqueue_trial(params, user_attrs={"is_paper": True}, skip_if_exists=True)
            s.set_user_attr("objectives", list(study.objectives.names))
            s.set_user_attr("gain_names", list(spec.gain_names))
        out[c] = s
    return out


def _counts(s: optuna.Study) -> tuple[int, int, int]:
    """(complete, running, feasible) trial counts."""
    trials = s.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.RUNNING))
    done = [t for t in trials if t.state == TrialState.COMPLETE]
    feas = sum(1 for t in done if trial_info(t).get("feasible"))
    return len(done), len(trials) - len(done), feas


def _finite(d: dict[str, float]) -> dict[str, float | str | None]:
    """JSON-safe copy: ±inf become the strings "inf"/"-inf", NaN becomes None."""
    return {k: (v if math.isfinite(v) else None if math.isnan(v) else str(v)) for k, v in d.items()}


def _unjson(v: float | str | None) -> float:
    return math.nan if v is None else float(v)


def _tell(s: optuna.Study, trial: Trial, ev: Evaluation, gains: Gains) -> None:
    """Store constraints (by name and as the dashboard's list), one info record, the values."""
    record_constraints(trial, ev.constraints)
    info = {
        "metrics": _finite(ev.metrics),
        "margins": _finite(ev.margins),
        "gains": gains.to_dict(),
        "feasible": ev.feasible,
        "diverged": ev.diverged,
        "reason": ev.reason,
        "duration_s": ev.duration_s,
    }
    trial.set_user_attr("ehstune", info)
    frozen = s.tell(trial, ev.values)
    if frozen.state != TrialState.COMPLETE:  # optuna refused the values: never loop on that
        raise EhstuneError(f"optuna stored trial {trial.number} as {frozen.state.name}")


Progress = Callable[[str, int, int, int, optuna.Study], None]


def run_worker(
    study: Study,
    url: str,
    target: int,
    seed: int,
    scenarios: ScenarioSet,
    bounds: PerturbationBounds,
    progress: Progress | None = None,
    worker: int = 0,
) -> None:
    """Work on every controller's study until each has ``target`` COMPLETE trials.

    Each round asks up to one population of trials, evaluates them in one kernel call and
    tells them. Several workers (processes or machines) may share ``url``; ``worker`` is this
    one's index, which enters its sampler seed.
    """
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    logging.getLogger("optuna").setLevel(logging.WARNING)
    storage = open_storage(url)
    for c in study.study.controllers:
        name = study_name(study, c)
        n_before = len(storage.get_all_trials(storage.get_study_id_from_name(name), deepcopy=False))
        s = optuna.load_study(
            study_name=name,
            storage=storage,
            sampler=make_sampler(study, c, sampler_seed(seed, c, worker, n_before)),
        )
        while True:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                fail_stale_trials(s)
            done, running, feas = _counts(s)
            if progress:
                progress(c, done, target, feas, s)
            if done >= target:
                break
            with claim_lock(storage, s.study_name):
                done, running, _ = _counts(s)
                k = min(study.study.population, target - done - running)
                asked = _ask(s, storage, k) if k > 0 else []
            if not asked:  # the rest is being worked on elsewhere (or is about to go stale)
                time.sleep(HEARTBEAT_S)
                continue
            _round(s, storage, study, c, asked, scenarios, bounds)


def _ask(s: optuna.Study, storage: RDBStorage, k: int) -> list[Trial]:
    """Ask ``k`` trials and record their first heartbeat at once (stale detection)."""
    asked = []
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Heartbeat of storage", UserWarning)
        for _ in range(k):
            t = s.ask()
            storage.record_heartbeat(t._trial_id)
            asked.append(t)
    return asked


def _round(
    s: optuna.Study,
    storage: RDBStorage,
    study: Study,
    c: str,
    asked: list[Trial],
    scenarios: ScenarioSet,
    bounds: PerturbationBounds,
) -> None:
    """Evaluate the ``asked`` trials in one kernel call and tell them.

    On an interruption the trials of this round that are not told yet are marked FAIL, so
    that a later run asks new ones at once instead of waiting for them to go stale.
    """
    told: set[int] = set()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # enqueued paper gains may lie outside ranges
            gains, ok, bad = [], [], []
            for t in asked:
                try:
                    gains.append(suggest_gains(t, study, c))
                    ok.append(t)
                except ValueError as err:  # e.g. a non-positive cross-term denominator
                    bad.append((t, str(err).splitlines()[-1]))
        with BatchHeartbeat(storage, [t._trial_id for t in asked]):
            evals = evaluate_batch(study, c, gains, scenarios, bounds)
        for t, ev, g in zip(ok, evals, gains, strict=True):
            _tell(s, t, ev, g)
            told.add(t.number)
        for t, why in bad:  # recorded as infeasible, so a bad range cannot loop forever
            record_constraints(t, {"invalid_gains": 1.0})
            info = {"feasible": False, "diverged": False, "reason": f"invalid gains: {why}"}
            t.set_user_attr("ehstune", info)
            s.tell(t, diverged_values(study))
            told.add(t.number)
    except BaseException:
        for t in asked:
            if t.number not in told:
                s.tell(t, state=TrialState.FAIL)
        raise


def trials_frame(studies: dict[str, optuna.Study]) -> pd.DataFrame:
    """All trials of every controller as one table (the ``trials.parquet`` contract)."""
    gain_cols = gain_columns(list(studies))
    rows = []
    for c, s in studies.items():
        for t in s.get_trials(deepcopy=False):
            ua = trial_info(t)
            row: dict[str, Any] = {
                "controller": c,
                "trial": t.number,
                "state": t.state.name,
                "feasible": bool(ua.get("feasible", False)) and t.state == TrialState.COMPLETE,
                "diverged": bool(ua.get("diverged", False)),
                "reason": str(ua.get("reason", "")),
                "is_paper": bool(t.user_attrs.get("is_paper", False)),
                "duration_s": float(ua.get("duration_s", math.nan)),
            }
            gains = ua.get("gains") or {}
            for g in gain_cols:
                row[g] = float(gains[g]) if g in gains else float(t.params.get(g, math.nan))
            metrics = ua.get("metrics") or {}
            for m in METRIC_NAMES:
                row[m] = _unjson(metrics.get(m)) if t.state == TrialState.COMPLETE else math.nan
            for k, v in (ua.get("margins") or {}).items():
                row[f"margin_{k}"] = _unjson(v)
            cons = t.constraints
            row["constraint_max"] = float(max(cons.values())) if cons else math.nan
            rows.append(row)
    cols = [*TRIAL_BASE_COLUMNS, *gain_cols, *METRIC_NAMES]
    df = pd.DataFrame(rows)
    if df.empty:
        return pd.DataFrame(columns=cols)
    margin_cols = sorted(c for c in df.columns if c.startswith("margin_"))
    return df[[*cols, *margin_cols, "constraint_max"]]


class TuneSummary(NamedTuple):
    """What a ``tune`` run produced."""

    results_dir: Path
    storage: str
    counts: dict[str, tuple[int, int]]  # controller → (complete, feasible)
    wall_s: float
    files: list[Path]

    def to_text(self) -> str:
        lines = [f"storage: {self.storage}"]
        for c, (done, feas) in self.counts.items():
            note = "" if feas else "  — no trial is feasible under the enforced constraints"
            lines.append(f"{c}: {done} complete trials, {feas} feasible{note}")
        lines.append(f"wall time: {self.wall_s:.1f} s")
        lines.append(f"results in {self.results_dir}/:")
        lines += [f"  {p.name}" for p in self.files]
        return "\n".join(lines)


def resolve_study(study: Study, opts: TuneOptions) -> Study:
    """The study with the command-line overrides (``--trials``, ``--seed``) applied."""
    meta = study.study.model_copy(
        update={
            "trials": opts.trials if opts.trials is not None else study.study.trials,
            "seed": opts.seed if opts.seed is not None else study.study.seed,
        }
    )
    return study.model_copy(update={"study": meta})


def evaluation_digest(study: Study, scenarios: ScenarioSet) -> str:
    """SHA-256 of everything that decides a trial's values: trials of two runs may share a
    storage only if this is equal (scenarios, plant, grid, reference, objectives, stability,
    search ranges)."""
    cfg = study.model_dump(mode="json", by_alias=True)
    cfg.pop("study")
    cfg.pop("report")
    cfg["scenario_digest"] = scenarios.digest()
    return hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()


def _check_same_evaluation(studies: dict[str, optuna.Study], digest: str) -> None:
    for s in studies.values():
        old = s.user_attrs.get("evaluation_digest")
        if old is None:
            s.set_user_attr("evaluation_digest", digest)
        elif old != digest:
            raise ConfigError(
                "study",
                f"storage already holds {s.study_name!r} evaluated differently (changed seed, "
                "[uncertainty], [plant], [simulation], [reference], [objectives], [stability] "
                "or [search]); use a new study name or storage",
            )


def tune(
    study: Study, opts: TuneOptions = TuneOptions(), workers: int = 1, quiet: bool = False
) -> TuneSummary:
    """Run (or resume) the study until every controller has ``trials`` COMPLETE trials.

    ``workers`` > 1 starts that many local worker processes sharing the storage. Results are
    written to ``<results_root>/<name>/`` at the end (also after an interruption).
    """
    if workers < 1:
        raise ConfigError("--workers", "must be >= 1")
    study = resolve_study(study, opts)
    make_sampler(study, study.study.controllers[0], 0)  # a missing sampler dependency fails here
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    t0 = time.perf_counter()
    url = storage_url(study, opts)
    storage = open_storage(url)
    scenarios = study.scenario_set()
    bounds = estimate_study_bounds(study)
    studies = create_studies(study, storage)
    _check_same_evaluation(studies, evaluation_digest(study, scenarios))
    for c, s in studies.items():  # after the check: names must match the stored trials
        describe_study(s, study.objectives.names, constraint_keys(study, c))
    target, seed = study.study.trials, study.study.seed
    out_dir = Path(opts.results_root) / study.name
    try:
        with TuneProgress(study, target, quiet) as bar:
            if workers == 1:
                run_worker(study, url, target, seed, scenarios, bounds, bar.update)
            else:
                run_processes(study, url, target, seed, workers, studies, bar)
    finally:
        files = write_results(
            out_dir,
            study,
            trials_frame(studies),
            scenarios,
            build_meta(study, url, scenarios, bounds),
        )
    counts = {c: _counts(s)[::2] for c, s in studies.items()}
    return TuneSummary(out_dir, url, counts, time.perf_counter() - t0, files)
