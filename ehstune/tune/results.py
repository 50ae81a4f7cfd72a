"""The results directory of a tuning study (``results/<name>/``): layout and loading.

Written by :mod:`ehstune.tune.runner`, read by the report, export and analysis steps.

- ``study.json``: ``name``, ``config`` (the resolved study, JSON), ``seed``,
  ``scenario_digest``, ``n_scenarios``, ``bounds`` (stability bounds with their origin),
  ``versions``, ``git_commit``, ``created_utc``, ``storage``, ``controllers``.
- ``scenarios.parquet``: :meth:`ScenarioSet.to_frame`.
- ``trials.parquet`` / ``trials.csv``: one row per trial of every controller, plus one row per
  controller with paper gains for the paper baseline (``trial`` = :data:`BASELINE_TRIAL`,
  ``state`` = :data:`BASELINE_STATE`, ``is_paper`` true; never on a front). Columns
  :data:`TRIAL_BASE_COLUMNS`, one column per gain name (``c``, ``k1``, ``eta1``, ``eta2``,
  ``eta3``, ``lambda``, ``eps``, ``k2``; NaN where a gain does not apply), one column per metric
  of ``METRIC_NAMES`` (aggregated over the scenario set; +inf when diverged), and one
  ``margin_<check>`` column per stability check (NaN where it does not apply).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from ..errors import EhstuneError
from ..fileio import atomic_path
from ..sim.scenarios import ScenarioSet
from ..study import Study, parse_study

TRIAL_BASE_COLUMNS: tuple[str, ...] = (
    "controller",  # a controller of the study
    "trial",  # optuna trial number within the controller's study; -1 for the paper baseline
    "state",  # optuna state name: COMPLETE, FAIL, RUNNING, ...; BASELINE for the paper baseline
    "feasible",  # all enforced constraints <= 0 and not diverged
    "diverged",  # any scenario diverged
    "reason",  # why infeasible ("" when feasible); for FAIL why ehstune failed it
    "is_paper",  # the paper baseline row
    "duration_s",  # wall time of the batch evaluation share of this trial
)
ALL_GAIN_COLUMNS: tuple[str, ...] = ("c", "k1", "eta1", "eta2", "eta3", "lambda", "eps", "k2")
#: ``trial`` and ``state`` of the paper baseline row (not an optuna trial).
BASELINE_TRIAL = -1
BASELINE_STATE = "BASELINE"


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
    for f in ("study.json", "trials.parquet", "scenarios.parquet"):
        if not (p / f).is_file():
            raise ResultsError(f"{p}: no {f} (run `ehstune tune` first)")
    try:
        meta = json.loads((p / "study.json").read_text(encoding="utf-8"))
        config = meta["config"]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as err:
        raise ResultsError(f"{p / 'study.json'}: unreadable ({err.__class__.__name__})") from None
    study = parse_study(config, str(p / "study.json"))
    trials = pd.read_parquet(p / "trials.parquet")
    scen = ScenarioSet.from_frame(
        pd.read_parquet(p / "scenarios.parquet"), int(meta.get("seed", 0))
    )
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
    """Write ``trials.parquet``/``.csv``, ``scenarios.parquet`` and ``study.json`` atomically.

    Every file is written to a temporary file first; only when all four are written are they
    moved into place, so a failed write (full disk) leaves the previous results intact and no
    temporary file behind. Raises :class:`ResultsError` (one line) when writing fails.
    """
    writers: dict[str, Callable[[Path], object]] = {
        "trials.parquet": lambda p: trials.to_parquet(p, index=False),
        "trials.csv": lambda p: trials.to_csv(p, index=False),
        "scenarios.parquet": lambda p: scenarios.to_frame().to_parquet(p),
        "study.json": lambda p: p.write_text(json.dumps(meta, indent=2, allow_nan=False)),
    }
    try:
        out.mkdir(parents=True, exist_ok=True)
        with ExitStack() as stack:
            for name, write in writers.items():
                write(stack.enter_context(atomic_path(out / name)))
    except OSError as err:
        raise ResultsError(f"cannot write the results to {out}: {err.strerror or err}") from None
    return [out / name for name in writers]
