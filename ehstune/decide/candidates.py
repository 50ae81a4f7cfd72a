"""The candidates of a decision: every feasible front point of every controller and replicate,
plus a few near-front points, read from the stored trials.

Per (controller, replicate): the feasible trials (:func:`ehstune.tune.pareto.feasible_trials`:
COMPLETE, feasible, not diverged, finite objectives; never the paper baseline) are sorted into
non-dominated layers on the study's objectives (stored aggregates over the tuning set). Every
point of the first layer (the front) is a candidate, and so are the first
:data:`NEAR_FRONT_MAX` points of the second layer, by increasing first objective then trial
number: a point just behind the front on the tuning set can be ahead of it on the validation
set (the optimiser's optimism is not the same for every point).

A trials table without a ``replicate`` column (results written before replicates) is one
replicate, number 0.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pandas as pd

from ..controllers import all_gain_columns
from ..sim.metrics import METRIC_NAMES
from ..tune.pareto import feasible_trials, non_dominated

#: Second-layer ("near-front") points kept per controller and replicate.
NEAR_FRONT_MAX = 4
#: Key columns of a candidate, in the order of the deterministic tie-break after the
#: controller's registry order.
KEY = ("controller", "replicate", "trial")


def replicate_column(trials: pd.DataFrame) -> pd.Series:
    """The ``replicate`` of each row of a trials table (0 when the column is absent), int64."""
    if "replicate" in trials.columns:
        return trials["replicate"].fillna(0).astype(np.int64)
    return pd.Series(np.zeros(len(trials), dtype=np.int64), index=trials.index)


def _layers(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first layer, second layer) row indices of ``F`` (n, m), both sorted."""
    first = non_dominated(F)
    rest = np.setdiff1d(np.arange(len(F)), first)
    if rest.size == 0:
        return first, rest
    return first, np.sort(rest[non_dominated(F[rest])])


def candidate_frame(
    trials: pd.DataFrame, objectives: list[str], near_front: int = NEAR_FRONT_MAX
) -> pd.DataFrame:
    """The candidates of a trials table (see the module docstring).

    Columns: ``controller``, ``trial``, ``replicate``, ``layer`` (1 front, 2 near-front), the
    gain columns present in ``trials`` (NaN where a controller has no such gain), the
    ``governor_*`` columns when present, and ``tuning_<m>`` for every metric ``m`` stored
    (the aggregates over the tuning set). One row per candidate, sorted by controller,
    replicate, layer and trial; empty (with these columns) when nothing is feasible.
    """
    t = trials.assign(replicate=replicate_column(trials))
    gains = [g for g in all_gain_columns() if g in t.columns]
    gov = [c for c in t.columns if str(c).startswith("governor_")]
    metrics = [m for m in METRIC_NAMES if m in t.columns]
    cols = ["controller", "trial", "replicate", "layer", *gains, *gov]
    parts = []
    for (_, _), grp in t.groupby(["controller", "replicate"], sort=True):
        feas = feasible_trials(grp, objectives)
        if feas.empty:
            continue
        feas = feas.sort_values("trial", kind="stable")
        first, second = _layers(feas[objectives].to_numpy(dtype=float))
        near = feas.iloc[second].sort_values([objectives[0], "trial"], kind="stable")
        near = near.iloc[: max(near_front, 0)]
        parts += [feas.iloc[first].assign(layer=1), near.assign(layer=2)]
    if not parts:
        return pd.DataFrame({c: pd.Series(dtype=float) for c in [*cols, *_tuning(metrics)]})
    df = pd.concat(parts, ignore_index=True)
    out = df[cols].copy()
    for m in metrics:
        out[f"tuning_{m}"] = df[m].astype(float).to_numpy()
    out["trial"] = out["trial"].astype(np.int64)
    out["layer"] = out["layer"].astype(np.int64)
    return out.sort_values(
        ["controller", "replicate", "layer", "trial"], kind="stable"
    ).reset_index(drop=True)


def _tuning(metrics: list[str]) -> list[str]:
    return [f"tuning_{m}" for m in metrics]


def candidates_digest(cands: pd.DataFrame) -> str:
    """SHA-256 (hex) of the candidates' keys, gains and tuning numbers: a decision made from
    other candidates (a study tuned further since) has another digest."""
    cols = sorted(c for c in cands.columns if c != "layer")
    rows = cands[cols].sort_values(list(KEY), kind="stable")
    payload = json.dumps(
        [cols, [[_plain(v) for v in r] for r in rows.itertuples(index=False)]], allow_nan=True
    )
    return hashlib.sha256(payload.encode("utf-8")).hexdigest()


def _plain(v: object) -> object:
    if isinstance(v, (np.integer, int)) and not isinstance(v, bool):
        return int(v)
    if isinstance(v, (np.floating, float)):
        return repr(float(v))
    return str(v)
