"""All trials of a study as one table: the rows of ``trials.parquet`` (see :mod:`.results`).

Optuna trials keep their number and state. The paper baseline of a controller
(:mod:`.baseline`) is one more row with ``trial = -1`` (:data:`BASELINE_TRIAL`),
``state = "BASELINE"`` and ``is_paper = True``; optuna trials have ``is_paper = False``.
A diverged trial is PRUNED (:func:`.records.told_state`) with its metrics (+inf) and reason
from its info record. A FAIL row's ``reason`` says why ehstune failed it (stale, interrupted)
when it did. With a reference governor on, the last columns are its parameters
(``governor_<name>``, the trial's).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import optuna
import pandas as pd
from optuna.trial import FrozenTrial, TrialState

from ..sim.governor import SEARCHABLE as GOV_SEARCHABLE
from ..sim.metrics import METRIC_NAMES
from .baseline import baseline_record
from .records import EVALUATED, trial_info, unjson
from .results import BASELINE_STATE, BASELINE_TRIAL, TRIAL_BASE_COLUMNS, gain_columns
from .stale import FAIL_REASON

#: Prefix of the governor parameter columns.
GOV_PREFIX = "governor_"


def _row(c: str, info: dict[str, Any], complete: bool) -> dict[str, Any]:
    """The columns an info record decides (metrics only for complete evaluations)."""
    row: dict[str, Any] = {
        "controller": c,
        "feasible": bool(info.get("feasible", False)) and complete,
        "diverged": bool(info.get("diverged", False)),
        "reason": str(info.get("reason", "")),
        "duration_s": float(info.get("duration_s", math.nan)),
    }
    metrics = info.get("metrics") or {}
    for m in METRIC_NAMES:
        row[m] = unjson(metrics.get(m)) if complete else math.nan
    for k, v in (info.get("margins") or {}).items():
        row[f"margin_{k}"] = unjson(v)
    if "scenarios" in info:  # [adaptive]: the size of the set the trial was first told on
        row["first_scenarios"] = int(info.get("first_scenarios", info["scenarios"]))
    gov = info.get("governor") or {}
    for k in GOV_SEARCHABLE if gov else ():
        row[f"{GOV_PREFIX}{k}"] = float(gov[k])
    return row


def _trial_row(c: str, t: FrozenTrial, gain_cols: tuple[str, ...]) -> dict[str, Any]:
    info = trial_info(t)
    row = _row(c, info, t.state in EVALUATED)
    row.update(trial=t.number, state=t.state.name, is_paper=False)
    if t.state == TrialState.FAIL and not row["reason"]:
        row["reason"] = str(t.system_attrs.get(FAIL_REASON, ""))
    gains = info.get("gains") or {}
    for g in gain_cols:
        row[g] = float(gains[g]) if g in gains else float(t.params.get(g, math.nan))
    cons = t.constraints
    row["constraint_max"] = float(max(cons.values())) if cons else math.nan
    return row


def _baseline_row(c: str, rec: dict[str, Any], gain_cols: tuple[str, ...]) -> dict[str, Any]:
    row = _row(c, rec, True)
    row.update(trial=BASELINE_TRIAL, state=BASELINE_STATE, is_paper=True)
    gains = rec.get("gains") or {}
    for g in gain_cols:
        row[g] = float(gains.get(g, math.nan))
    cons = [unjson(v) for v in (rec.get("constraints") or {}).values()]
    row["constraint_max"] = max(cons) if cons else math.nan
    return row


def trials_frame(
    studies: dict[str, optuna.Study],
    trials: Mapping[str, Sequence[FrozenTrial]] | None = None,
    replicate: int = 0,
    baselines: Mapping[str, dict[str, Any] | None] | None = None,
) -> pd.DataFrame:
    """All trials of every controller, each baseline first, as one table; ``trials``: each
    controller's trials as the storage holds them (e.g. :meth:`.Mirror.trials`), else they
    are read from ``studies``; ``replicate``: the value of the ``replicate`` column (the
    replicate ``studies`` are of); ``baselines``: each controller's baseline record instead of
    the stored one (:mod:`.adaptive`: re-evaluated on the final set). With ``[adaptive]`` on,
    ``first_scenarios`` (last column) is the size of the set each trial was first evaluated
    on (the baseline's: the study's own set, 0 for a trial never evaluated)."""
    gain_cols = gain_columns(list(studies))
    rows = []
    for c, s in studies.items():
        rec = baseline_record(s) if baselines is None else baselines.get(c)
        if rec is not None:
            rows.append(_baseline_row(c, rec, gain_cols) | {"replicate": replicate})
        ts = trials[c] if trials is not None else s.get_trials(deepcopy=False)
        rows += [_trial_row(c, t, gain_cols) | {"replicate": replicate} for t in ts]
    cols = [*TRIAL_BASE_COLUMNS, *gain_cols, *METRIC_NAMES]
    df = pd.DataFrame(rows)
    if df.empty:
        return pd.DataFrame(columns=cols)
    margin_cols = sorted(c for c in df.columns if c.startswith("margin_"))
    gov_cols = [f"{GOV_PREFIX}{k}" for k in GOV_SEARCHABLE if f"{GOV_PREFIX}{k}" in df.columns]
    first = ["first_scenarios"] if "first_scenarios" in df.columns else []
    return df[[*cols, *margin_cols, "constraint_max", *gov_cols, *first]]
