"""The gains of one trial of a results directory: by default the recommended one.

The recommended trial is :func:`ehstune.tune.pareto.recommend` applied to one controller's trials,
with the study's objectives and ``[report]`` decision rule. The report does the same.
"""

from __future__ import annotations

import math

import pandas as pd
from pydantic import ValidationError

from ..controllers import REGISTRY, Gains, get
from ..errors import ConfigError
from .pareto import recommend
from .results import Results


def trial_gains(res: Results, controller: str, trial: int | None = None) -> tuple[int, Gains]:
    """(trial number, gains) of ``controller``'s trial ``trial``, or of its recommended trial.

    Raises :class:`ConfigError` for an unknown controller or trial, and
    ``pareto.NoFeasibleTrial`` when there is nothing to recommend.
    """
    if controller not in REGISTRY or controller not in res.study.study.controllers:
        raise ConfigError(
            "controller", f"{controller!r} is not a controller of study {res.study.name}"
        )
    c = controller
    spec = get(c)
    rows = res.controller_trials(c)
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


def _present(v: object) -> bool:
    return bool(pd.notna(v)) and math.isfinite(float(v))  # type: ignore[arg-type]
