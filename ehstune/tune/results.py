"""The results directory of a tuning study (``results/<name>/``): names, writing, loading.

Every file of the directory, its writer and its schema are documented in one place,
``docs/results-format.md``; the file names and the validated readers are in
:mod:`ehstune.tune.resultsfiles`. Written by
:mod:`ehstune.tune.runner` (trials, scenarios, study.json), :mod:`ehstune.analysis`
(limit, sensitivity, worst) and :mod:`ehstune.report.render`; every write goes through
:mod:`ehstune.fileio` (atomic, never through a symlink).

The trials table holds one row per trial of every controller plus, for each controller
with paper gains, one row of the paper baseline (``trial`` = :data:`BASELINE_TRIAL`,
``state`` = :data:`BASELINE_STATE`, ``is_paper`` true; never on a front).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from ..controllers import all_gain_columns
from ..credentials import redact_url
from ..errors import ConfigError
from ..fileio import atomic_files
from ..sim.scenarios import ScenarioSet
from ..study import Study, parse_study
from .resultsfiles import BASELINE_STATE as BASELINE_STATE
from .resultsfiles import BASELINE_TRIAL as BASELINE_TRIAL
from .resultsfiles import EVALUATED_STATES as EVALUATED_STATES
from .resultsfiles import SCENARIOS_FILE as SCENARIOS_FILE
from .resultsfiles import STUDY_FILE as STUDY_FILE
from .resultsfiles import TRIALS_CSV as TRIALS_CSV
from .resultsfiles import TRIALS_FILE as TRIALS_FILE
from .resultsfiles import ResultsError as ResultsError
from .resultsfiles import read_scenarios, read_study_meta, read_trials

TRIAL_BASE_COLUMNS: tuple[str, ...] = (
    "controller",  # a registered controller name
    "trial",  # optuna trial number within the controller's study; -1 for the paper baseline
    "replicate",  # [study] replicates: which replicate's study (0: the study's own run)
    "state",  # optuna state name: COMPLETE, PRUNED (diverged), FAIL, RUNNING; BASELINE (paper)
    "feasible",  # all enforced constraints <= 0 and not diverged
    "diverged",  # any scenario diverged
    "reason",  # why infeasible ("" when feasible); for FAIL why ehstune failed it
    "is_paper",  # the paper baseline row
    "duration_s",  # wall time of the batch evaluation share of this trial
)


def gain_columns(controllers: Sequence[str] | None = None) -> tuple[str, ...]:
    """Gain columns of a trials table: free and derived gains of ``controllers`` (default:
    every registered one), first seen first."""
    return all_gain_columns(list(controllers) if controllers is not None else None)


#: Subdirectory holding the results of the study's ideal twin (a results directory itself).
IDEAL_DIR = "ideal"


def study_dir(name: str, root: str | Path = "results") -> Path:
    """``<root>/<name>``: where a study's results live."""
    return Path(root) / name


@dataclass(frozen=True)
class Results:
    """A loaded results directory."""

    path: Path
    study: Study
    meta: dict[str, Any]
    trials: pd.DataFrame
    scenarios: ScenarioSet

    def controller_trials(self, controller: str, replicate: int | None = 0) -> pd.DataFrame:
        """Trials of one controller (all states) of replicate ``replicate`` (default 0, the
        study's own run; None: every replicate)."""
        rows = self.trials["controller"] == controller
        if replicate is not None:
            rows &= self.trials["replicate"] == replicate
        return self.trials[rows]


def load_results(path: str | Path) -> Results:
    """Load and validate ``study.json``, ``trials.parquet`` and ``scenarios.parquet``
    (the readers of :mod:`ehstune.tune.resultsfiles`).

    Every defect (unreadable or corrupt file, missing column, wrong dtype, a scenario set that
    does not match ``study.json``) is a one-line :class:`ResultsError` naming the file.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ResultsError(f"{p}: not a results directory (it is a file)")
    for f in (STUDY_FILE, TRIALS_FILE, SCENARIOS_FILE):
        if not (p / f).is_file():
            raise ResultsError(f"{p}: no {f} (run `ehstune tune` first)")
    src = p / STUDY_FILE
    meta = read_study_meta(src)
    try:
        study = parse_study(meta["config"], str(src))
    except ConfigError as err:
        raise ResultsError(str(err)) from None
    trials = read_trials(p / TRIALS_FILE, study)
    sp = p / SCENARIOS_FILE
    scen = read_scenarios(sp, int(meta.get("seed", 0)))
    digest = meta.get("scenario_digest")
    if digest is not None and digest != scen.digest():
        raise ResultsError(f"{sp}: does not match the scenario_digest of {src}")
    n = meta.get("n_scenarios")
    if n is not None and n != len(scen):
        raise ResultsError(f"{sp}: holds {len(scen)} scenarios, {src} says {n}")
    return Results(p, study, meta, trials, scen)


def _git_commit() -> str | None:
    import subprocess

    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=Path(__file__).resolve().parent,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def package_versions() -> dict[str, str]:
    """Versions of ehstune and of the libraries that shape its numbers."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("ehstune", "numpy", "scipy", "numba", "optuna", "pandas", "cvxpy", "casadi"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def build_meta(study: Study, storage: str, scenarios: ScenarioSet, bounds: Any) -> dict[str, Any]:
    """The ``study.json`` content (see the module docstring)."""
    from datetime import UTC, datetime

    return {
        "name": study.name,
        "config": study.model_dump(mode="json", by_alias=True),
        "seed": study.study.seed,
        "scenario_digest": scenarios.digest(),
        "n_scenarios": len(scenarios),
        "bounds": bounds.to_dict(),
        "storage": redact_url(storage),  # never the password (ehstune.credentials)
        "controllers": list(study.study.controllers),
        "replicates": study.study.replicates,
        "versions": package_versions(),
        "git_commit": _git_commit(),
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def write_results(
    out: Path, study: Study, trials: pd.DataFrame, scenarios: ScenarioSet, meta: dict[str, Any]
) -> list[Path]:
    """Write ``trials.parquet``/``.csv``, ``scenarios.parquet`` and ``study.json`` together.

    All four are staged and moved into ``out`` only when every one is written
    (:func:`ehstune.fileio.atomic_files`): a failed write leaves the previous files intact.
    """
    text = json.dumps(meta, indent=2, allow_nan=False)
    with atomic_files(out) as stage:
        trials.to_parquet(stage.path(TRIALS_FILE), index=False)
        trials.to_csv(stage.path(TRIALS_CSV), index=False)
        scenarios.to_frame().to_parquet(stage.path(SCENARIOS_FILE))
        stage.write_text(STUDY_FILE, text)
    return [out / n for n in (TRIALS_FILE, TRIALS_CSV, SCENARIOS_FILE, STUDY_FILE)]
