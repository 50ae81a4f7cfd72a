"""Where a study's time goes: ``ehstune bench --study STUDY.toml`` tunes it afresh and prints
the wall time of the simulations, the stability checks, the one-time start-up inside the run
(numba's kernel loads, cvxpy's import), the sampler, the storage and the result files, with
the rest (opening the storage, scenarios, bounds, creating the studies) as ``other``."""

from __future__ import annotations

import resource
import tempfile
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import optuna

from ..study import Study
from .clock import KINDS, Clock
from .records import study_name
from .runner import TuneOptions, tune


@dataclass(frozen=True)
class StudyProfile:
    """Wall time [s] of one fresh ``tune`` of a study, by kind of work, and its CPU time."""

    study: str
    trials: int
    workers: int
    storage: str
    wall_s: float
    cpu_s: float  # this process and its finished children (evaluation workers) [s]
    seconds: dict[str, float] = field(default_factory=dict)
    cpu_seconds: dict[str, float] = field(default_factory=dict)

    @property
    def other_s(self) -> float:
        return max(0.0, self.wall_s - sum(self.seconds.values()))

    def to_dict(self) -> dict[str, Any]:
        return {
            "study": self.study,
            "trials": self.trials,
            "workers": self.workers,
            "storage": self.storage,
            "wall_s": self.wall_s,
            "cpu_s": self.cpu_s,
            "seconds": {**self.seconds, "other": self.other_s},
            "cpu_seconds": {
                **self.cpu_seconds,
                "other": max(0.0, self.cpu_s - sum(self.cpu_seconds.values())),
            },
        }

    def to_text(self) -> str:
        lines = [
            f"study {self.study}: {self.trials} trials per controller, {self.workers} worker(s)",
            f"storage {self.storage}",
            f"{'':12}{'wall s':>9}{'share':>8}{'CPU s':>9}",
        ]
        cpu_other = max(0.0, self.cpu_s - sum(self.cpu_seconds.values()))
        rows = [(k, self.seconds.get(k, 0.0), self.cpu_seconds.get(k, 0.0)) for k in KINDS]
        rows.append(("other", self.other_s, cpu_other))
        for k, v, c in rows:
            lines.append(f"{k:12}{v:9.2f}{v / self.wall_s:8.1%}{c:9.2f}")
        sc = self.seconds.get("simulation", 0.0) + self.seconds.get("checks", 0.0)
        lines.append(f"{'total':12}{self.wall_s:9.2f}   (CPU {self.cpu_s:.2f} s)")
        cc = self.cpu_seconds.get("simulation", 0.0) + self.cpu_seconds.get("checks", 0.0)
        start = self.seconds.get("startup", 0.0)
        lines.append(
            f"simulation + checks: {sc / self.wall_s:.1%} of the wall time, "
            f"{cc / max(self.cpu_s, 1e-9):.1%} of the CPU time; "
            f"{sc / max(self.wall_s - start, 1e-9):.1%} of the wall time but the start-up"
        )
        return "\n".join(lines)


def _cpu_s() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def profile_study(
    study: Study, trials: int | None = None, storage: str | None = None, workers: int = 1
) -> StudyProfile:
    """Tune ``study`` from scratch (a temporary SQLite file, or ``storage`` under a fresh
    study name that is deleted afterwards) and time it; nothing is left behind."""
    if storage:
        meta = study.study.model_copy(update={"name": f"{study.name}-bench-{uuid.uuid4().hex[:8]}"})
        study = study.model_copy(update={"study": meta})
    clock = Clock()
    with tempfile.TemporaryDirectory(prefix="ehstune-bench-") as root:
        opts = TuneOptions(trials=trials, storage=storage, results_root=root)
        cpu0, t0 = _cpu_s(), time.perf_counter()
        try:
            summary = tune(study, opts, workers=workers, quiet=True, clock=clock)
            wall, cpu = time.perf_counter() - t0, _cpu_s() - cpu0
        finally:
            if storage:
                reps = range(study.study.replicates)
                names = [study_name(study, c, r) for r in reps for c in study.study.controllers]
                if study.tunes_twin:
                    twin = study.without_effects()
                    names += [study_name(twin, c, r) for r in reps for c in twin.study.controllers]
                for name in names:
                    try:
                        optuna.delete_study(study_name=name, storage=storage)
                    except KeyError:
                        pass
    n = trials if trials is not None else study.study.trials
    where = summary.storage if storage else "sqlite (a temporary file)"
    return StudyProfile(
        study.name, n, workers, where, wall, cpu, dict(clock.seconds), dict(clock.cpu_seconds)
    )
