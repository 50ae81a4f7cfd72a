"""The ``[requirements]`` and ``[validation]`` sections: what a deployable point must meet, and
the scenarios (never seen by the tuner) on which that is checked.

A requirement is an upper limit on a *validated* number: the ``statistic`` (default the worst
case, ``max``) of a metric over the validation scenarios. Without ``[requirements.limits]`` the
limits are the ``[report]`` deployability limits (``saturation`` ≤ ``max_saturation``,
``rail_reversal_hz`` ≤ ``max_rail_reversal_hz``), so a study file written before these sections
keeps its meaning. :func:`effective_requirements` fills every default from the rest of the study.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from .sim.metrics import METRIC_NAMES, parse_aggregate

_FROZEN = ConfigDict(frozen=True, extra="forbid", strict=True)

#: Rail-to-rail reversals of the applied command per second (|Δu| ≥ 1.8·u_max between two
#: samples), measured at full rate: a requirement besides the metrics of SPEC §4 and §11.
RAIL_REVERSAL = "rail_reversal_hz"
#: Names a limit may bound: every metric and the rail-reversal rate.
LIMIT_NAMES: tuple[str, ...] = (*METRIC_NAMES, RAIL_REVERSAL)
#: Units of the limits that are not metrics.
LIMIT_UNITS = {RAIL_REVERSAL: "1/s"}


class Requirements(BaseModel):
    """The ``[requirements]`` section (every key optional; see :func:`effective_requirements`).

    ``limits``: name (a metric or ``rail_reversal_hz``) → upper limit, in the metric's unit
    (degrees for ``*_deg``). ``minimise``: the metric the decision minimises (default the
    study's first objective). ``statistic``: ``max``, ``mean`` or ``cvar:α`` over the
    validation scenarios, for the limits and the minimised metric. ``tie_tolerance``:
    relative band inside which two candidates are equivalent (default ``[report]``'s).
    ``resolution``: absolute band, in the minimised metric's unit, inside which two candidates
    are equivalent whatever their relative difference (default: one encoder count, in degrees,
    when the metric is an angle and the study has an encoder, ``[sensors]
    encoder_resolution``; else 0). ``untrackable``: ``exclude`` leaves validation scenarios
    whose valve cannot pass the flow the reference needs (flow ratio above 1,
    :mod:`ehstune.analysis.flowbudget`) out of the statistic (they are counted and reported);
    ``include`` keeps them.
    """

    model_config = _FROZEN

    limits: dict[str, float] | None = None
    minimise: str | None = None
    statistic: str = "max"
    tie_tolerance: float | None = Field(None, ge=0.0, lt=1.0, allow_inf_nan=False)
    resolution: float | None = Field(None, ge=0.0, allow_inf_nan=False)
    untrackable: Literal["exclude", "include"] = "exclude"

    @model_validator(mode="after")
    def _check(self) -> Requirements:
        for name, v in (self.limits or {}).items():
            if name not in LIMIT_NAMES:
                raise ValueError(f"limits: unknown name {name!r} (one of {', '.join(LIMIT_NAMES)})")
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"limits.{name} must be a finite number >= 0 (got {v!r})")
        if self.minimise is not None and self.minimise not in METRIC_NAMES:
            raise ValueError(
                f"minimise must be one of {', '.join(METRIC_NAMES)} (got {self.minimise!r})"
            )
        parse_aggregate(self.statistic)  # ValueError names the accepted forms
        return self


class ValidationConfig(BaseModel):
    """The ``[validation]`` section: the scenario set a decision is validated on.

    ``scenarios`` box draws (QMC, like the tuning set's, default 256) from ``seed`` (default
    derived from ``[study].seed``, never the tuning set's stream), plus the box corners when
    ``corners``; the ``top`` candidates of each controller (by the validated minimised metric)
    also get a worst-case search per limited metric (scipy's differential evolution,
    ``worst_popsize`` per free factor, ``worst_maxiter`` generations).
    """

    model_config = _FROZEN

    scenarios: int = Field(256, ge=8, le=65536)
    seed: int | None = Field(None, ge=0, le=2**32 - 1)
    corners: bool = True
    top: int = Field(8, ge=1, le=256)
    worst_popsize: int = Field(6, ge=1, le=100)
    worst_maxiter: int = Field(12, ge=1, le=1000)


def effective_requirements(
    req: Requirements,
    objectives: list[str],
    max_saturation: float,
    max_rail_reversal_hz: float,
    tie_tolerance: float,
    encoder_resolution: float = 0.0,
) -> Requirements:
    """``req`` with every default filled: the limits from ``[report]`` when none are given,
    ``minimise`` the first objective, ``tie_tolerance`` ``[report]``'s, ``resolution`` one
    count of the encoder (``encoder_resolution`` [rad], 0: exact) in degrees when ``minimise``
    is an angle (``*_deg``), else 0."""
    minimise = req.minimise or objectives[0]
    resolution = req.resolution
    if resolution is None:
        resolution = math.degrees(encoder_resolution) if minimise.endswith("_deg") else 0.0
    limits = (
        dict(req.limits)
        if req.limits is not None
        else {"saturation": max_saturation, RAIL_REVERSAL: max_rail_reversal_hz}
    )
    return req.model_copy(
        update={
            "limits": limits,
            "minimise": minimise,
            "tie_tolerance": tie_tolerance if req.tie_tolerance is None else req.tie_tolerance,
            "resolution": float(resolution),
        }
    )
