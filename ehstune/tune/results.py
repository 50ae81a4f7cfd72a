"""The results directory of a tuning study (``results/<name>/``): names, writing, loading.

Every file of the directory, its writer and its schema are documented in one place,
``docs/results-format.md``; the file names are the constants below. Written by
:mod:`ehstune.tune.runner` (trials, scenarios, study.json), :mod:`ehstune.analysis`
(limit, sensitivity, worst) and :mod:`ehstune.report.render`; every write goes through
:mod:`ehstune.fileio` (atomic, never through a symlink).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from ..errors import EhstuneError
from ..fileio import atomic_files
from ..sim.scenarios import ScenarioSet
from ..study import Study, parse_study

TRIAL_BASE_COLUMNS: tuple[str, ...] = (
    "controller",  # "bsmc" | "stabc"
    "trial",  # optuna trial number within the controller's study
    "state",  # optuna state name: COMPLETE, FAIL, RUNNING, ...
    "feasible",  # all enforced constraints <= 0 and not diverged
    "diverged",  # any scenario diverged
    "reason",  # why infeasible ("" when feasible)
    "is_paper",  # the enqueued paper gains
    "duration_s",  # wall time of the batch evaluation share of this trial
)
ALL_GAIN_COLUMNS: tuple[str, ...] = ("c", "k1", "eta1", "eta2", "eta3", "lambda", "eps", "k2")

STUDY_FILE = "study.json"
SCENARIOS_FILE = "scenarios.parquet"
TRIALS_FILE = "trials.parquet"
TRIALS_CSV = "trials.csv"


def study_dir(name: str, root: str | Path = "results") -> Path:
    """``<root>/<name>``: where a study's results live."""
    return Path(root) / name


class ResultsError(EhstuneError):
    """A results directory is missing or incomplete."""


@dataclass(frozen=True)
class Results:
    """A loaded results directory."""

    path: Path
    study: Study
    meta: dict[str, Any]
    trials: pd.DataFrame
    scenarios: ScenarioSet

    def controller_trials(self, controller: str) -> pd.DataFrame:
        """Trials of one controller (all states)."""
        return self.trials[self.trials["controller"] == controller]


def load_results(path: str | Path) -> Results:
    """Load ``study.json``, ``trials.parquet`` and ``scenarios.parquet`` from ``path``."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ResultsError(f"{p}: not a results directory (it is a file)")
    for f in (STUDY_FILE, TRIALS_FILE, SCENARIOS_FILE):
        if not (p / f).is_file():
            raise ResultsError(f"{p}: no {f} (run `ehstune tune` first)")
    try:
        meta = json.loads((p / STUDY_FILE).read_text(encoding="utf-8"))
        config = meta["config"]
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError, RecursionError) as err:
        raise ResultsError(f"{p / STUDY_FILE}: unreadable ({err.__class__.__name__})") from None
    study = parse_study(config, str(p / STUDY_FILE))
    try:
        trials = pd.read_parquet(p / TRIALS_FILE)
    except (OSError, ValueError) as err:  # pyarrow's errors derive from these
        raise ResultsError(f"{p / TRIALS_FILE}: unreadable ({err.__class__.__name__})") from None
    try:
        scen = ScenarioSet.from_frame(pd.read_parquet(p / SCENARIOS_FILE), int(meta.get("seed", 0)))
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ResultsError(f"{p / SCENARIOS_FILE}: unreadable ({err.__class__.__name__})") from None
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
        "storage": storage,
        "controllers": list(study.study.controllers),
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
