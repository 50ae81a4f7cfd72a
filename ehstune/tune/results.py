"""The results directory of a tuning study (``results/<name>/``): names, writing, loading.

Every file of the directory, its writer and its schema are documented in one place,
``docs/results-format.md``; the file names are the constants below. Written by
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
from ..errors import ConfigError, EhstuneError
from ..fileio import atomic_files
from ..inputfiles import MAX_RESULTS_JSON_BYTES, read_json
from ..sim.scenarios import ScenarioSet
from ..study import Study, parse_study

TRIAL_BASE_COLUMNS: tuple[str, ...] = (
    "controller",  # a registered controller name
    "trial",  # optuna trial number within the controller's study; -1 for the paper baseline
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


STUDY_FILE = "study.json"
SCENARIOS_FILE = "scenarios.parquet"
TRIALS_FILE = "trials.parquet"
TRIALS_CSV = "trials.csv"
#: Subdirectory holding the results of the study's ideal twin (a results directory itself).
IDEAL_DIR = "ideal"
#: ``trial`` and ``state`` of the paper baseline row (not an optuna trial).
BASELINE_TRIAL = -1
BASELINE_STATE = "BASELINE"
#: ``state`` of the evaluated trials: COMPLETE, and PRUNED for a diverged one (or invalid
#: gains), stored without objective values (:func:`ehstune.tune.records.told_state`).
EVALUATED_STATES = ("COMPLETE", "PRUNED")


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


#: Largest ``trials.parquet`` / ``scenarios.parquet`` that :func:`load_results` reads [bytes].
MAX_PARQUET_BYTES = 1 << 30


def _read_parquet(path: Path) -> pd.DataFrame:
    """A parquet file of a results directory, or one-line :class:`ResultsError`."""
    try:
        size = path.stat().st_size
        if size > MAX_PARQUET_BYTES:
            raise ResultsError(f"{path}: {size} bytes, above the limit of {MAX_PARQUET_BYTES}")
        return pd.read_parquet(path)
    except ResultsError:
        raise
    except Exception as err:  # pyarrow raises many types for a damaged file; all mean "corrupt"
        msg = " ".join(str(err).split())[:160]
        raise ResultsError(
            f"{path}: not a readable parquet file ({err.__class__.__name__}: {msg})"
        ) from None


def _check_trials(df: pd.DataFrame, src: Path) -> None:
    """Required columns with their dtypes and the values the readers rely on."""
    from pandas.api import types as pt

    from ..controllers import REGISTRY
    from ..sim.metrics import METRIC_NAMES

    def need(cols: tuple[str, ...], ok: Any, kind: str) -> None:
        for c in cols:
            if c not in df.columns:
                raise ResultsError(f"{src}: {c}: required column is missing")
            if not ok(df[c]):
                raise ResultsError(f"{src}: {c}: expected {kind} values (dtype {df[c].dtype})")

    def strings(s: pd.Series) -> bool:
        return bool(s.map(lambda v: isinstance(v, str)).all())

    def floats(s: pd.Series) -> bool:
        return bool(pt.is_numeric_dtype(s) and not pt.is_bool_dtype(s))

    need(("controller", "state", "reason"), strings, "string")
    need(("trial",), pt.is_integer_dtype, "integer")
    need(("feasible", "diverged", "is_paper"), pt.is_bool_dtype, "boolean")
    # a controller this installation does not know (a plug-in registered elsewhere) is read as
    # stored; its gain columns are not required
    known = [c for c in dict.fromkeys(df["controller"]) if c in REGISTRY]
    need(("duration_s", *gain_columns(known), *METRIC_NAMES), floats, "numeric")
    need(tuple(c for c in df.columns if c.startswith("margin_")), floats, "numeric")
    bad = (df["trial"] < 0) & ~((df["trial"] == BASELINE_TRIAL) & (df["state"] == BASELINE_STATE))
    if bad.any():
        raise ResultsError(f"{src}: trial: trial numbers must be >= 0 (-1: the paper baseline)")
    if df.duplicated(["controller", "trial"]).any():
        raise ResultsError(f"{src}: trial: a (controller, trial) pair repeats")


def _check_meta(meta: Any, src: Path) -> dict[str, Any]:
    """``study.json``: an object with a ``config`` object and well-typed known keys."""
    if not isinstance(meta, dict):
        raise ResultsError(f"{src}: must be a JSON object")
    if not isinstance(meta.get("config"), dict):
        raise ResultsError(f"{src}: config: required object is missing")
    seed = meta.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise ResultsError(f"{src}: seed: must be an integer in [0, 2^32) (got {seed!r})")
    for key, kind in (("scenario_digest", str), ("n_scenarios", int), ("bounds", dict)):
        v = meta.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, kind)):
            raise ResultsError(f"{src}: {key}: expected {kind.__name__} (got {v!r:.40})")
    created = meta.get("created_utc")
    if created is not None:
        from datetime import datetime

        try:
            datetime.fromisoformat(created)
        except (TypeError, ValueError):
            raise ResultsError(
                f"{src}: created_utc: must be an ISO 8601 time (got {created!r:.40})"
            ) from None
    if meta.get("bounds") is not None:
        from ..analysis.bounds import PerturbationBounds

        try:
            PerturbationBounds.from_dict(meta["bounds"])
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise ResultsError(
                f"{src}: bounds: malformed ({err.__class__.__name__}: {err})"
            ) from None
    return meta


def load_results(path: str | Path) -> Results:
    """Load and validate ``study.json``, ``trials.parquet`` and ``scenarios.parquet``.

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
    try:
        meta = _check_meta(read_json(src, "study.json", MAX_RESULTS_JSON_BYTES), src)
        study = parse_study(meta["config"], str(src))
    except ConfigError as err:
        raise ResultsError(str(err)) from None
    trials = _read_parquet(p / TRIALS_FILE)
    _check_trials(trials, p / TRIALS_FILE)
    sp = p / SCENARIOS_FILE
    try:
        scen = ScenarioSet.from_frame(_read_parquet(sp), int(meta.get("seed", 0)), str(sp))
    except ConfigError as err:
        raise ResultsError(str(err)) from None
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
