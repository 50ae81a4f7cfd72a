"""Tuning studies on optuna: the entry point ``tune`` (run or resume, locally or distributed).

One multi-objective optuna study per controller, named ``<study>/<controller>``, all in the
same storage: SQLite at ``results/<name>/study.db`` by default, any optuna RDB URL
otherwise. A study with deployment effects has an ideal twin, ``<study>-ideal/<controller>``
in the same storage, tuned after it by the same code (results in ``results/<name>/ideal/``).
``trials`` is the total target of COMPLETE trials: re-running after a crash completes the
missing ones. Trials left RUNNING by a dead worker are failed once silent for
the grace period (with or without a heartbeat) and retried with the same parameters. The
paper's gains are a baseline evaluation stored beside each study (:mod:`.baseline`), not a
trial. SIGINT/SIGTERM stop the run at a safe point: results are written and
:class:`~ehstune.errors.Interrupted` is raised.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import optuna
import pandas as pd
from optuna.storages import BaseStorage
from optuna.study import StudyDirection
from optuna.trial import FrozenTrial

from ..analysis.flowbudget import counted, objective_scenarios
from ..analysis.stability import PerturbationBounds, estimate_study_bounds
from ..controllers import get
from ..credentials import redact_url
from ..errors import ConfigError
from ..sim.scenarios import ScenarioSet
from ..study import MAX_REPLICATES, Study
from .adaptivefinal import fill_first_scenarios, on_final_set
from .baseline import ensure_baselines
from .capacity import check_workers
from .clock import Clock
from .evaluation import constraint_keys
from .frame import trials_frame
from .loop import make_sampler, replicate_seeds, run_worker, sampler_seed
from .mirror import Mirror
from .progress import TuneProgress
from .records import counts, study_name
from .results import IDEAL_DIR, build_meta, write_results
from .signals import StopSignals
from .storage import open_storage, storage_errors, storage_url
from .studyattrs import describe, expected_attrs
from .workers import EvaluationPool

__all__ = [
    "TuneOptions",
    "TuneSummary",
    "create_studies",
    "evaluation_digest",
    "resolve_study",
    "sampler_seed",
    "study_name",
    "trials_frame",
    "tune",
]


@dataclass(frozen=True)
class TuneOptions:
    """Options of one ``tune`` run (overrides of the study file)."""

    trials: int | None = None  # total target per controller; None = [study].trials
    storage: str | None = (
        None  # optuna storage URL (RDB, journal, Redis); None = [study].storage or SQLite
    )
    seed: int | None = None  # None = [study].seed
    results_root: str = "results"
    replicates: int | None = None  # None = [study].replicates

    def __post_init__(self) -> None:
        if self.trials is not None and self.trials < 1:
            raise ConfigError("trials", "must be >= 1")
        if self.replicates is not None and not 1 <= self.replicates <= MAX_REPLICATES:
            raise ConfigError("replicates", f"must be in [1, {MAX_REPLICATES}]")
        if self.seed is not None and not 0 <= self.seed < 2**32:
            raise ConfigError("seed", "must be in [0, 2^32)")


def create_studies(
    study: Study, storage: BaseStorage, digest: str, replicate: int = 0
) -> dict[str, optuna.Study]:
    """Create (or load) one optuna study per controller (of replicate ``replicate``), with its
    attributes (:mod:`.studyattrs`: objective, gain and constraint names, ``digest``, the
    :func:`evaluation_digest`). Raises ``ConfigError`` when a stored study was evaluated
    otherwise (another digest); nothing is written then."""
    out: dict[str, optuna.Study] = {}
    directions: list[StudyDirection] = [StudyDirection.MINIMIZE] * len(study.objectives.names)
    plan = {}
    for c in study.study.controllers:
        s = optuna.create_study(
            storage=storage,
            study_name=study_name(study, c, replicate),
            directions=directions,
            load_if_exists=True,
        )
        out[c] = s
        names = study.objectives.names
        expected = expected_attrs(names, get(c).gain_names, constraint_keys(study, c))
        plan[c] = (s._study_id, s.study_name, expected)
    describe(storage, plan, digest)
    return out


class TuneSummary(NamedTuple):
    """What a ``tune`` run produced; ``twin`` is the ideal twin's (``[report] transfer``)."""

    results_dir: Path
    storage: str
    counts: dict[str, tuple[int, int]]  # controller → (evaluated, feasible)
    wall_s: float
    files: list[Path]
    twin: TuneSummary | None = None

    def to_text(self) -> str:
        lines = [f"storage: {redact_url(self.storage)}"]
        for c, (done, feas) in self.counts.items():
            note = "" if feas else "  — no trial is feasible under the enforced constraints"
            lines.append(f"{c}: {done} evaluated trials, {feas} feasible{note}")
        if self.twin is not None:
            lines.append("ideal twin (every deployment effect off, for the transfer gap):")
            for c, (done, feas) in self.twin.counts.items():
                lines.append(f"  {c}: {done} evaluated trials, {feas} feasible")
        lines.append(f"wall time: {self.wall_s:.1f} s")
        lines.append(f"results in {self.results_dir}/:")
        lines += [f"  {p.relative_to(self.results_dir)}" for p in self.files]
        return "\n".join(lines)


def resolve_study(study: Study, opts: TuneOptions) -> Study:
    """The study with the overrides of ``opts`` (``trials``, ``seed``, ``replicates``)
    applied."""
    over = {"trials": opts.trials, "seed": opts.seed, "replicates": opts.replicates}
    return study.with_meta(**{k: v for k, v in over.items() if v is not None})


def evaluation_digest(study: Study, scenarios: ScenarioSet) -> str:
    """SHA-256 of everything that decides a trial's values: trials of two runs may share a
    storage only if this is equal (scenarios, plant, grid, reference, objectives, stability,
    search ranges)."""
    cfg = study.model_dump(mode="json", by_alias=True)
    for key in ("study", "report", "requirements", "validation"):  # not the trials' values
        cfg.pop(key, None)
    if not study.adaptive.on:  # studies tuned before [adaptive] keep their digest
        cfg.pop("adaptive", None)
    if study.objectives.untrackable == "include":  # nor do those tuned before the option
        cfg["objectives"].pop("untrackable", None)
    cfg["scenario_digest"] = scenarios.digest()
    return hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()


def _write(
    out: Path,
    study: Study,
    studies: list[dict[str, optuna.Study]],
    url: str,
    scenarios: ScenarioSet,
    bounds: PerturbationBounds,
    mirrors: list[dict[str, Mirror]] | None = None,
) -> list[Path]:
    """Write the results directory; the trials are read first, so an unreadable storage
    raises before anything is written. ``studies``: each replicate's, in order. With
    ``mirrors`` (the worker's in-memory copies, per replicate) only what changed since their
    last sync is read; without (or for a replicate not reached), every trial is read."""
    frames = []
    trials: list[dict[str, Sequence[FrozenTrial]]] = []
    for r, reps in enumerate(studies):
        got = mirrors[r] if mirrors is not None and r < len(mirrors) else None
        trials.append(
            {c: m.trials() for c, m in got.items()}
            if got is not None
            else {c: s.get_trials(deepcopy=False) for c, s in reps.items()}
        )
    extra: dict[str, Any] = {}
    baselines = None
    if study.adaptive.on:  # every trial on the final set (and the sampler never saw unlike sets)
        scenarios, extra, trials, baselines = on_final_set(
            study, studies, trials, scenarios, bounds
        )
    for r, reps in enumerate(studies):
        frames.append(trials_frame(reps, trials[r], r, baselines[r] if baselines else None))
    frame = pd.concat(frames, ignore_index=True) if len(frames) > 1 else frames[0]
    if study.adaptive.on:
        frame = fill_first_scenarios(frame, extra["adaptive"]["base_scenarios"])
    meta = build_meta(study, url, scenarios, bounds) | extra
    meta["replicate_seeds"] = replicate_seeds(study)
    if study.objectives.untrackable == "exclude":
        meta["objective_scenarios"] = objective_scenarios(study, scenarios)
    return write_results(out, study, frame, scenarios, meta)


def tune(
    study: Study,
    opts: TuneOptions = TuneOptions(),
    workers: int = 1,
    quiet: bool = False,
    clock: Clock | None = None,
) -> TuneSummary:
    """Run (or resume) the study until every controller has ``trials`` COMPLETE trials.

    ``workers`` > 1 starts that many local worker processes sharing the storage. Results are
    written to ``<results_root>/<name>/`` at the end, also after an interruption, but never
    when the storage could not be read. When the study has deployment effects (and
    ``[report] transfer`` is not false) its ideal twin (:meth:`Study.without_effects`) is
    tuned next, the same way, in the same storage, into ``<name>/ideal/``. ``clock``
    receives where the time went (:mod:`.clock`). Raises
    ``Interrupted`` after SIGINT/SIGTERM (from the main thread), ``StorageError`` for a damaged
    or full storage, ``ResultsError`` when the results cannot be written.
    """
    check_workers(workers)  # before anything is started
    study = resolve_study(study, opts)
    make_sampler(study, study.study.controllers[0], 0)  # a missing sampler dependency fails here
    t0 = time.perf_counter()
    url = storage_url(study, opts.storage, opts.results_root)
    out_dir = Path(opts.results_root) / study.name
    twin = study.without_effects() if study.tunes_twin else None
    with StopSignals() as stop:
        counts_, files = _tune_one(study, url, out_dir, workers, quiet, stop, clock=clock)
        twin_summary = None
        if twin is not None:
            t1 = time.perf_counter()
            twin_dir = out_dir / IDEAL_DIR
            twin_counts, twin_files = _tune_one(
                twin, url, twin_dir, workers, quiet, stop, "ideal ", clock
            )
            twin_summary = TuneSummary(
                twin_dir, url, twin_counts, time.perf_counter() - t1, twin_files
            )
            files += twin_files
    return TuneSummary(out_dir, url, counts_, time.perf_counter() - t0, files, twin_summary)


def _tune_one(
    study: Study,
    url: str,
    out_dir: Path,
    workers: int,
    quiet: bool,
    stop: StopSignals,
    tag: str = "",
    clock: Clock | None = None,
) -> tuple[dict[str, tuple[int, int]], list[Path]]:
    """Run or resume one study's optuna studies to their target and write ``out_dir``;
    (controller → (complete, feasible), files written)."""
    target, seed, n_rep = study.study.trials, study.study.seed, study.study.replicates
    clock = clock if clock is not None else Clock()
    counted(study, study.scenario_set())  # EhstuneError now when no scenario would count
    with storage_errors(url):
        storage = open_storage(url)
        scenarios = study.scenario_set()
        bounds = estimate_study_bounds(study)
        digest = evaluation_digest(study, scenarios)
        studies = [create_studies(study, storage, digest, r) for r in range(n_rep)]
        mirrors: list[dict[str, Mirror]] = []
        try:
            ensure_baselines(study, studies[0], scenarios, bounds, clock)
            pool = (
                EvaluationPool(study, url, workers, scenarios, bounds, clock)
                if workers > 1
                else contextlib.nullcontext(None)
            )
            with pool as evaluate:
                for r in range(n_rep):
                    rtag = f"{tag}r{r} " if n_rep > 1 else tag
                    with TuneProgress(study, target, quiet, rtag) as bar:
                        stop.check()
                        mirrors.append(
                            run_worker(
                                study, url, target, seed, scenarios, bounds, stop,
                                bar.update, 0, bar.note, evaluate=evaluate, clock=clock,
                                storage=storage, replicate=r, studies=studies[r],
                            )
                        )  # fmt: skip
        except BaseException:
            # Save what there is; a failure to do so must not hide why the run stopped.
            with contextlib.suppress(Exception):
                _write(out_dir, study, studies, url, scenarios, bounds)
            raise
        with clock("results"):
            files = _write(out_dir, study, studies, url, scenarios, bounds, mirrors)
        out: dict[str, tuple[int, int]] = {}
        for r, got in enumerate(mirrors):
            out |= {(f"{c}/r{r}" if r else c): counts(m.study)[::2] for c, m in got.items()}
        return out, files
