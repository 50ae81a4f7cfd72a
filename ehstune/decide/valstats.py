"""The validated numbers of one candidate from its cached per-scenario rows
(:mod:`ehstune.decide.validationfile`); see :mod:`ehstune.decide.validation` for their meaning."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd

from ..analysis.flowbudget import flow_ratios
from ..requirements import RAIL_REVERSAL
from ..sim.metrics import METRIC_NAMES, aggregate
from ..study import Study
from .valset import scenario_from_record

#: Statistic columns of the validated frame, per metric (and the rail-reversal rate).
STAT_NAMES: tuple[str, ...] = (*METRIC_NAMES, RAIL_REVERSAL)
_J_SAT = METRIC_NAMES.index("saturation")


class Points:
    """The validation points of one candidate: the set's rows (in set order), then the points
    its searches found (by ``source``). ``metrics`` (N, M) with NaN as +inf; ``set_index`` the
    set row (−1: a searched point); ``untrackable`` (N,); ``rail`` (N,) NaN unless measured;
    ``row`` the cache row of each point; ``searches`` the ``search:<m>`` sources present."""

    def __init__(self, rows: pd.DataFrame, set_json: list[str], excluded: np.ndarray, st: Study):
        s = rows[rows["source"].eq("set")].sort_values("scenario")
        x = rows[rows["scenario"].eq(-1)].sort_values("source")
        both = pd.concat([s, x])
        self.row = [int(i) for i in both.index]
        m = both[list(METRIC_NAMES)].to_numpy(float).reshape(len(both), len(METRIC_NAMES))
        self.metrics = np.where(np.isnan(m), np.inf, m)
        self.diverged = both["diverged"].to_numpy(bool)
        self.set_index = np.concatenate([s["scenario"].to_numpy(np.int64), np.full(len(x), -1)])
        self.json = [set_json[int(i)] for i in s["scenario"]] + list(x["scenario_json"])
        bad_x = [
            bool(flow_ratios(st, scenario_from_record(json.loads(j)))[0] > 1.0)
            for j in x["scenario_json"]
        ]
        self.untrackable = np.concatenate(
            [excluded[s["scenario"].to_numpy(np.int64)], np.array(bad_x, dtype=bool)]
        )
        self.rail = both["rail_reversal_hz"].to_numpy(float)
        self.searches = set(rows.loc[rows["source"].ne("set"), "source"])

    def included(self, searched: bool, exclude: bool) -> np.ndarray:
        """(N,) the points the numbers are over: the set's, the searched ones when ``searched``,
        without the untrackable ones when ``exclude``."""
        inc = (self.set_index >= 0) | searched
        return inc & ~(self.untrackable & exclude)

    def worst_saturation(self, inc: np.ndarray) -> int | None:
        """The point (index) where the saturation is highest among ``inc`` (first on ties)."""
        idx = np.flatnonzero(inc)
        return int(idx[np.argmax(self.metrics[idx, _J_SAT])]) if idx.size else None


def empty_stats() -> dict[str, object]:
    """The statistic columns with placeholder values (the columns of an empty frame)."""
    d: dict[str, object] = {}
    for m in STAT_NAMES:
        d.update({f"val_{m}": 0.0, f"val_{m}_median": 0.0, f"worst_{m}": 0.0})
        d[f"worst_{m}_scenario"] = ""
    return {**d, "n_validation": 0, "n_untrackable": 0, "diverged": False, "searched": False}


def candidate_stats(p: Points, searched: bool, exclude: bool, statistic: str) -> dict[str, object]:
    """The statistic columns of one candidate (NaN and "" when no point is included)."""
    inc = p.included(searched, exclude)
    idx = np.flatnonzero(inc)
    d: dict[str, object] = {}
    for j, m in enumerate(METRIC_NAMES):
        v = p.metrics[idx, j]
        w = int(np.argmax(v)) if v.size else -1
        d[f"val_{m}"] = float(aggregate(v, statistic)) if v.size else math.nan
        d[f"val_{m}_median"] = float(np.median(v)) if v.size else math.nan
        d[f"worst_{m}"] = float(v[w]) if v.size else math.nan
        d[f"worst_{m}_scenario"] = p.json[int(idx[w])] if v.size else ""
    a = p.worst_saturation(inc)
    rail = float(p.rail[a]) if a is not None else math.nan
    for suffix in ("val_{}", "val_{}_median", "worst_{}"):
        d[suffix.format(RAIL_REVERSAL)] = rail
    d[f"worst_{RAIL_REVERSAL}_scenario"] = p.json[a] if a is not None else ""
    considered = (p.set_index >= 0) | searched
    d["n_validation"] = int(idx.size)
    d["n_untrackable"] = int(np.count_nonzero(p.untrackable & considered))
    d["diverged"] = bool(p.diverged[idx].any())
    d["searched"] = bool(searched)
    return d
