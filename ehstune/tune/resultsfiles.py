"""One validated reader per file of a results directory (schemas: ``docs/results-format.md``).

Every reader goes through :mod:`ehstune.inputfiles` (a regular file, a size cap, UTF-8, no
deep nesting, finite numbers) or, for parquet, a size cap and pyarrow, and then checks the
file's schema. Two kinds of file:

- required (``study.json``, ``trials.parquet``, ``scenarios.parquet``):
  :func:`read_study_meta`, :func:`read_trials`, :func:`read_scenarios` raise a one-line
  :class:`ResultsError` naming the file (the CLI exits with status 2);
- optional (``limit.json``, ``sensitivity_<controller>.csv``, ``worst_<controller>.json``):
  :func:`read_limit`, :func:`read_sensitivity`, :func:`read_worst` return ``None`` when the
  file is absent and raise :class:`UnreadableFile` (``file``, ``why``) when it is damaged, so
  a report can say "unreadable: FILE: why" in that file's section and go on.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Annotated, Any

import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..errors import ConfigError, EhstuneError, one_line
from ..inputfiles import MAX_RESULTS_JSON_BYTES, read_json, read_text
from ..sim.scenarios import ScenarioSet
from ..study import Study

STUDY_FILE = "study.json"
SCENARIOS_FILE = "scenarios.parquet"
TRIALS_FILE = "trials.parquet"
TRIALS_CSV = "trials.csv"
#: ``trial`` and ``state`` of the paper baseline row of the trials table (not an optuna trial).
BASELINE_TRIAL = -1
BASELINE_STATE = "BASELINE"
#: ``state`` of the evaluated trials: COMPLETE, and PRUNED for a diverged one (or invalid
#: gains), stored without objective values (:func:`ehstune.tune.records.told_state`).
EVALUATED_STATES = ("COMPLETE", "PRUNED")
#: Largest ``trials.parquet`` / ``scenarios.parquet`` that the readers accept [bytes].
MAX_PARQUET_BYTES = 1 << 30
#: Largest ``sensitivity_<controller>.csv`` [bytes].
MAX_RESULTS_CSV_BYTES = 16 << 20


class ResultsError(EhstuneError):
    """A results directory is missing or incomplete, or one of its required files is damaged."""


class UnreadableFile(ResultsError):
    """An optional file of a results directory exists but is damaged: ``file`` (its name),
    ``why`` (one line). ``str()`` is ``"FILE: why"``."""

    def __init__(self, path: Path, why: str) -> None:
        self.file = path.name
        self.why = one_line(why)
        super().__init__(f"{self.file}: {self.why}")


def _pydantic_why(err: ValidationError) -> str:
    e = err.errors(include_url=False)[0]
    key = ".".join(str(p) for p in e["loc"])
    got = repr(e.get("input"))
    got = got if len(got) <= 40 else got[:37] + "..."
    return f"{key + ': ' if key else ''}{e['msg']} (got {got})"


# ---- required files ---------------------------------------------------------------------


def read_study_meta(path: Path) -> dict[str, Any]:
    """``study.json``: an object with a ``config`` object and well-typed known keys."""
    try:
        meta = read_json(path, STUDY_FILE, MAX_RESULTS_JSON_BYTES)
    except ConfigError as err:
        raise ResultsError(str(err)) from None
    if not isinstance(meta, dict):
        raise ResultsError(f"{path}: must be a JSON object")
    if not isinstance(meta.get("config"), dict):
        raise ResultsError(f"{path}: config: required object is missing")
    seed = meta.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise ResultsError(f"{path}: seed: must be an integer in [0, 2^32) (got {seed!r})")
    kinds: tuple[tuple[str, type | tuple[type, ...]], ...] = (
        ("name", str),
        ("scenario_digest", str),
        ("n_scenarios", int),
        ("bounds", dict),
        ("storage", str),
        ("controllers", list),
        ("replicates", int),
        ("replicate_seeds", dict),
        ("objective_scenarios", dict),
        ("versions", dict),
        ("git_commit", str),
    )
    for key, kind in kinds:
        v = meta.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, kind)):
            name = kind.__name__ if isinstance(kind, type) else "value"
            raise ResultsError(one_line(f"{path}: {key}: expected {name} (got {v!r:.40})"))
    n = meta.get("n_scenarios")
    if n is not None and n < 0:
        raise ResultsError(f"{path}: n_scenarios: must be >= 0 (got {n})")
    if not all(isinstance(c, str) for c in meta.get("controllers") or []):
        raise ResultsError(f"{path}: controllers: expected a list of names")
    created = meta.get("created_utc")
    if created is not None:
        from datetime import datetime

        try:
            datetime.fromisoformat(created)
        except (TypeError, ValueError):
            raise ResultsError(
                one_line(f"{path}: created_utc: must be an ISO 8601 time (got {created!r:.40})")
            ) from None
    if meta.get("bounds") is not None:
        from ..analysis.bounds import PerturbationBounds

        try:
            PerturbationBounds.from_dict(meta["bounds"])
        except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as err:
            raise ResultsError(
                one_line(f"{path}: bounds: malformed ({err.__class__.__name__}: {err})")
            ) from None
    return meta


def read_parquet(path: Path, what: str | None = None) -> pd.DataFrame:
    """A parquet file (a regular file of at most :data:`MAX_PARQUET_BYTES`), or one-line
    :class:`ResultsError`."""
    import os
    import stat

    try:
        st = os.stat(path)
    except OSError as err:
        raise ResultsError(f"{path}: cannot read {what or path.name} ({err.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise ResultsError(f"{path}: cannot read {what or path.name}: not a regular file")
    if st.st_size > MAX_PARQUET_BYTES:
        raise ResultsError(f"{path}: {st.st_size} bytes, above the limit of {MAX_PARQUET_BYTES}")
    try:
        return pd.read_parquet(path)
    except Exception as err:  # pyarrow raises many types for a damaged file; all mean "corrupt"
        msg = " ".join(str(err).split())[:160]
        raise ResultsError(
            one_line(f"{path}: not a readable parquet file ({err.__class__.__name__}: {msg})")
        ) from None


def read_scenarios(path: Path, seed: int) -> ScenarioSet:
    """``scenarios.parquet``: :meth:`ScenarioSet.from_frame` (columns, dtypes, ranges)."""
    try:
        return ScenarioSet.from_frame(read_parquet(path), seed, str(path))
    except ConfigError as err:
        raise ResultsError(str(err)) from None


def read_trials(path: Path, study: Study) -> pd.DataFrame:
    """``trials.parquet``: required columns with their dtypes, the values the readers rely on
    and, with a reference governor on, its ``governor_<name>`` columns (valid parameters).
    A file written before replicates (no ``replicate`` column) is read as replicate 0."""
    df = read_parquet(path)
    if "replicate" not in df.columns:
        df.insert(min(2, len(df.columns)), "replicate", pd.Series(0, index=df.index, dtype="int64"))
    _check_trials(df, path, study)
    return df


def _check_trials(df: pd.DataFrame, src: Path, study: Study) -> None:
    from pandas.api import types as pt

    from ..controllers import REGISTRY, all_gain_columns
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
    need(("trial", "replicate"), pt.is_integer_dtype, "integer")
    need(("feasible", "diverged", "is_paper"), pt.is_bool_dtype, "boolean")
    # a controller this installation does not know (a plug-in registered elsewhere) is read as
    # stored; its gain columns are not required
    known = [c for c in dict.fromkeys(df["controller"]) if c in REGISTRY]
    need(("duration_s", *all_gain_columns(known), *METRIC_NAMES), floats, "numeric")
    prefixed = tuple(c for c in df.columns if str(c).startswith(("margin_", "governor_")))
    need(prefixed, floats, "numeric")
    bad = (df["trial"] < 0) & ~((df["trial"] == BASELINE_TRIAL) & (df["state"] == BASELINE_STATE))
    if bad.any():
        raise ResultsError(f"{src}: trial: trial numbers must be >= 0 (-1: the paper baseline)")
    if "first_scenarios" in df.columns:
        need(("first_scenarios",), pt.is_integer_dtype, "integer")
    if (df["replicate"] < 0).any():
        raise ResultsError(f"{src}: replicate: replicate numbers must be >= 0")
    if df.duplicated(["controller", "replicate", "trial"]).any():
        raise ResultsError(f"{src}: trial: a (controller, replicate, trial) triple repeats")
    # a completed evaluation has a value for every objective (+inf when it diverged)
    done = df["state"].isin(["COMPLETE", BASELINE_STATE]).to_numpy()
    for m in study.objectives.names:
        x = df[m].to_numpy(float)
        if (done & (x != x)).any():
            t = int(df["trial"].to_numpy()[done & (x != x)][0])
            raise ResultsError(f"{src}: {m}: NaN for completed trial {t} (expected a value)")
    _check_governor_columns(df, src, study)


def _check_governor_columns(df: pd.DataFrame, src: Path, study: Study) -> None:
    """Each row's ``governor_<name>`` values (NaN: the study's) make a valid governor."""
    from ..sim.governor import SEARCHABLE

    cols = [f"governor_{k}" for k in SEARCHABLE if f"governor_{k}" in df.columns]
    if not cols or not study.governor.on:
        return
    for combo in df[cols].drop_duplicates().itertuples(index=False):
        vals = {c.removeprefix("governor_"): float(v) for c, v in zip(cols, combo, strict=True)}
        vals = {k: v for k, v in vals.items() if not math.isnan(v)}
        try:
            study.governor.with_params(vals)
        except ValidationError as err:
            e = err.errors(include_url=False)[0]
            name = ".".join(str(p) for p in e["loc"])
            raise ResultsError(
                one_line(f"{src}: governor_{name}: {e['msg']} (got {e.get('input')!r:.40})")
            ) from None


# ---- optional files ---------------------------------------------------------------------

Num = Annotated[float, Field(allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Pos = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]


class _Record(BaseModel):
    """Strict JSON types (no "1.0" for a number, no 1 for a bool); unknown keys are kept."""

    model_config = ConfigDict(strict=True, extra="allow", frozen=True)


class ScenarioRecord(_Record):
    """``ScenarioSet.record``: the fields of one scenario."""

    __pydantic_extra__: dict[str, float | int | str | None]  # deployment factors, noise keys
    leakage_scale: NonNeg
    friction: NonNeg
    delta_f_before: Num
    delta_f_after: Num
    switch_time: NonNeg | None = None
    relative: dict[str, Num] = Field(default_factory=dict)
    source: str = ""


class PlantModel(_Record):
    valve_order: int = Field(0, ge=0, le=2)
    valve_included: bool = False
    valve_bandwidth_hz: Pos = 150.0
    valve_damping: Pos = 0.7
    spool_limit_V: Pos | None = None
    valve_rate_limit_V_s: Pos | None = None
    load_included: bool = False
    load_torque_Nm: Num = 0.0
    load_time_s: NonNeg = 0.0


class FlowDemand(_Record):
    demand_m3_s: NonNeg | None = None
    capacity_m3_s: NonNeg | None = None
    ratio: NonNeg | None = None


class GridCheck(_Record):
    control_interval_s: Pos | None = None
    rms_error_deg: NonNeg | None = None
    status: str = ""
    solve_s: NonNeg | None = None
    absolute_change_deg: NonNeg | None = None
    relative_change: Num | None = None


class LimitRecord(_Record):
    """``limit.json`` (``LimitResult.to_record``)."""

    study: str = ""
    rms_error_deg: NonNeg | None
    status: str = "?"
    success: bool | None = None
    iterations: int | None = Field(None, ge=0)
    solve_s: NonNeg | None = None
    build_s: NonNeg | None = None
    horizon: list[NonNeg] | None = Field(None, min_length=2, max_length=2)
    window: list[NonNeg] | None = Field(None, min_length=2, max_length=2)
    grid: dict[str, str | float | int | bool | None] = Field(default_factory=dict)
    scenario: ScenarioRecord | str | int | None = None
    scenario_index: int | None = Field(None, ge=0)
    plant_model: PlantModel | None = None
    flow_demand: FlowDemand | None = None
    replay_rms_error_deg: NonNeg | None = None
    metric: str = ""
    measurement_effects_excluded: list[str] = Field(default_factory=list)
    rms_error_deg_by_phase: dict[str, NonNeg | None] = Field(default_factory=dict)
    grid_check: GridCheck | None = None


class WorstRecord(_Record):
    """``worst_<controller>.json`` (``WorstResult.to_record``)."""

    trial: int | None = Field(None, ge=-1)
    controller: str
    objective: str
    gains: dict[str, Num]
    scenario: ScenarioRecord
    value: Num | None
    diverged: bool
    source: str
    search_value: Num | None = None
    study_max: Num | None
    study_argmax: int | None = Field(None, ge=0)
    n_evaluations: int | None = Field(None, ge=0)
    generations: int | None = Field(None, ge=0)
    elapsed_s: NonNeg | None = None
    history: list[Num | None] = Field(default_factory=list)
    governor: dict[str, Num] | None = None


def _read_record(path: Path, model: type[_Record]) -> dict[str, Any] | None:
    if not path.exists() and not path.is_symlink():
        return None
    try:
        data = read_json(path, path.name, MAX_RESULTS_JSON_BYTES)
    except ConfigError as err:
        why = f"{err.key}: {err.message}" if err.key else err.message
        raise UnreadableFile(path, why) from None
    if not isinstance(data, dict):
        raise UnreadableFile(path, f"must be a JSON object (got {type(data).__name__})")
    try:
        model.model_validate(data)
    except ValidationError as err:
        raise UnreadableFile(path, _pydantic_why(err)) from None
    return data


def read_limit(results_dir: str | Path) -> dict[str, Any] | None:
    """``limit.json`` of ``results_dir`` (its JSON object, validated against
    :class:`LimitRecord`); ``None`` when there is none, :class:`UnreadableFile` when damaged."""
    from ..analysis.limit import LIMIT_FILE

    return _read_record(Path(results_dir) / LIMIT_FILE, LimitRecord)


def read_worst(results_dir: str | Path, controller: str) -> dict[str, Any] | None:
    """``worst_<controller>.json`` (validated against :class:`WorstRecord`, and its
    ``controller`` must be the file's); ``None`` when absent, :class:`UnreadableFile` when
    damaged."""
    from ..analysis.worst import worst_file

    path = Path(results_dir) / worst_file(controller)
    rec = _read_record(path, WorstRecord)
    if rec is not None and rec["controller"] != controller:
        raise UnreadableFile(path, f"controller: {rec['controller']!r:.40}, not {controller!r}")
    return rec


def sensitivity_controllers(results_dir: str | Path) -> list[str]:
    """Controllers with a ``sensitivity_<controller>.csv`` entry in ``results_dir`` (sorted;
    names that are not identifiers are skipped)."""
    out = []
    for p in sorted(Path(results_dir).glob("sensitivity_*.csv")):
        name = p.name.removeprefix("sensitivity_").removesuffix(".csv")
        if name.isascii() and name.isidentifier():
            out.append(name)
    return out


#: Columns a sensitivity table must have (``S1_conf`` and ``ST_conf`` are read as NaN without).
REQUIRED_SENSITIVITY = ("objective", "factor", "S1", "ST")


def _cell(text: str, col: str, line: int, path: Path) -> float:
    """A numeric cell: a finite number, or empty / ``nan`` for NaN."""
    if text.strip() in ("", "nan", "NaN"):
        return math.nan
    try:
        x = float(text)
    except ValueError:
        raise UnreadableFile(path, f"line {line}: {col}: not a number ({text[:40]!r})") from None
    if not math.isfinite(x):
        raise UnreadableFile(path, f"line {line}: {col}: not a finite number ({text[:40]!r})")
    return x


def csv_rows(path: Path, empty: str) -> list[list[str]] | None:
    """The rows of the CSV file at ``path`` (read under :data:`MAX_RESULTS_CSV_BYTES`), header
    first; None when absent, :class:`UnreadableFile` when unreadable, not CSV or empty
    (``empty`` says what was expected)."""
    if not path.exists() and not path.is_symlink():
        return None
    try:
        text = read_text(path, path.name, MAX_RESULTS_CSV_BYTES)
    except ConfigError as err:
        raise UnreadableFile(path, err.message) from None
    try:
        rows = list(csv.reader(io.StringIO(text, newline="")))
    except csv.Error as err:
        raise UnreadableFile(path, f"not a CSV table ({err})") from None
    if not rows:
        raise UnreadableFile(path, empty)
    return rows


def read_sensitivity(results_dir: str | Path, controller: str) -> pd.DataFrame | None:
    """``sensitivity_<controller>.csv``: the columns of ``analysis.sensitivity.COLUMNS`` (the
    ``_conf`` ones may be absent: NaN), one row per (objective, factor) pair, numbers finite
    or NaN; ``None`` when absent, :class:`UnreadableFile` when damaged."""
    from ..analysis.sensitivity import COLUMNS as SENSITIVITY_COLUMNS
    from ..analysis.sensitivity import sensitivity_file

    path = Path(results_dir) / sensitivity_file(controller)
    rows = csv_rows(path, "empty (expected a header and one row per pair)")
    if rows is None:
        return None
    header = rows[0]
    missing = [c for c in REQUIRED_SENSITIVITY if c not in header]
    if missing or len(set(header)) != len(header) or not set(header) <= set(SENSITIVITY_COLUMNS):
        raise UnreadableFile(
            path, f"header must be {','.join(SENSITIVITY_COLUMNS)} (the _conf columns optional)"
        )
    body = rows[1:]
    if not body:
        raise UnreadableFile(path, "no rows")
    table: dict[str, list[Any]] = {c: [] for c in SENSITIVITY_COLUMNS}
    for i, row in enumerate(body, start=2):
        if len(row) != len(header):
            raise UnreadableFile(path, f"line {i}: {len(row)} fields, expected {len(header)}")
        cells = dict(zip(header, row, strict=True))
        for col in SENSITIVITY_COLUMNS:
            cell = cells.get(col, "")
            if col in ("objective", "factor"):
                if not cell:
                    raise UnreadableFile(path, f"line {i}: {col}: empty")
                table[col].append(cell)
            else:
                table[col].append(_cell(cell, col, i, path))
    return pd.DataFrame(table)
