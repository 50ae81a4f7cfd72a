"""The gains of one trial of a results directory: by default the recommended one.

The recommended trial is :func:`ehstune.tune.pareto.recommend` applied to one controller's trials,
with the study's objectives and ``[report]`` decision rule. The report does the same.
"""

from __future__ import annotations

import math
from typing import Any

import pandas as pd
from pydantic import ValidationError

from ..controllers import REGISTRY, Gains, get
from ..errors import ConfigError
from ..sim.governor import SEARCHABLE as GOV_SEARCHABLE
from ..sim.governor import Governor
from ..study import Study
from .pareto import recommend
from .results import Results


def trial_gains(
    res: Results, controller: str, trial: int | None = None, replicate: int = 0
) -> tuple[int, Gains]:
    """(trial number, gains) of ``controller``'s trial ``trial``, or of its recommended trial,
    in replicate ``replicate`` (``[study] replicates``; 0: the study's own run).

    Raises :class:`ConfigError` for an unknown controller or trial, and
    ``pareto.NoFeasibleTrial`` when there is nothing to recommend.
    """
    if controller not in REGISTRY or controller not in res.study.study.controllers:
        raise ConfigError(
            "controller", f"{controller!r} is not a controller of study {res.study.name}"
        )
    c = controller
    spec = get(c)
    rows = res.controller_trials(c, replicate)
    if rows.empty and replicate:
        raise ConfigError("replicate", f"{controller} has no replicate {replicate}")
    if trial is None:
        trial = recommend(rows, list(res.study.objectives.names), res.study.report)
    hit = rows[rows["trial"] == trial]
    if hit.empty:
        raise ConfigError("trial", f"{controller} has no trial {trial}")
    row = hit.iloc[0]
    vals = {n: float(row[n]) for n in spec.gain_names if n in row.index and _present(row[n])}
    try:
        return int(trial), spec.make_gains(vals, res.study.options(c))
    except ValidationError:
        raise ConfigError("trial", f"{controller} trial {trial} has no valid gains") from None


def trial_governor(study: Study, row: Any) -> Governor:
    """The governor a stored trial ran with: the study's ``[governor]``, with the trial's
    parameters from its ``governor_<name>`` columns (see :mod:`ehstune.tune.frame`); the
    study's own when it is off or nothing was searched. ``row``: a trials row (Series/dict)."""
    if not study.governor.on:
        return study.governor
    vals = {k: float(row[f"governor_{k}"]) for k in GOV_SEARCHABLE if f"governor_{k}" in row}
    vals = {k: v for k, v in vals.items() if math.isfinite(v)}
    return study.governor.with_params(vals) if vals else study.governor


def trial_row_governor(res: Results, controller: str, trial: int, replicate: int = 0) -> Governor:
    """The governor of ``controller``'s stored trial ``trial`` (the study's when none)."""
    if not res.study.governor.on:
        return res.study.governor
    rows = res.controller_trials(controller, replicate)
    hit = rows[rows["trial"] == trial]
    return trial_governor(res.study, hit.iloc[0]) if not hit.empty else res.study.governor


def _present(v: object) -> bool:
    return bool(pd.notna(v)) and math.isfinite(float(v))  # type: ignore[arg-type]
