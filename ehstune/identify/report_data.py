"""What the identification report shows, computed apart from drawing it.

:func:`report_data` turns an :class:`~ehstune.identify.identification.Identification` into
an :class:`IdentReportData`: the parameter table, the correlation matrix, the fit per log and
channel, and per validation log a trace table of measured and simulated θ, P1, P2 and their
residuals (degrees and bar, the report's units), from which the figures are drawn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from .identification import Identification
from .model import CHANNELS
from .study_out import UNCERTAINTY_WIDENING, parameter_table

#: Report channels: name → (unit, factor from SI).
REPORT_UNITS: dict[str, tuple[str, float]] = {
    "theta": ("deg", 180.0 / math.pi),
    "p1": ("bar", 1e-5),
    "p2": ("bar", 1e-5),
}


@dataclass(frozen=True)
class IdentReportData:
    """Tables of the identification report (pandas, display units named in the columns)."""

    name: str
    parameters: pd.DataFrame  # name, estimate, ci95_low, ci95_high, unit, estimated, note
    correlation: pd.DataFrame  # names × names
    fits: pd.DataFrame  # log, channel, fit_percent
    traces: tuple[tuple[str, pd.DataFrame], ...]  # (log name, t + <ch>_meas/_sim/_res)
    warnings: tuple[str, ...]
    fit_on: str
    elapsed_s: float
    widening: float


def _trace(d: Identification, i: int) -> pd.DataFrame:
    v = d.validation[i]
    cols: dict[str, np.ndarray] = {"t": v.log.t}
    for ch, (_, f) in REPORT_UNITS.items():
        y = v.log.channel(ch)
        if y is None:
            continue
        yhat = v.predicted[:, CHANNELS.index(ch)]
        cols[f"{ch}_meas"], cols[f"{ch}_sim"], cols[f"{ch}_res"] = y * f, yhat * f, (y - yhat) * f
    return pd.DataFrame(cols)


def report_data(d: Identification) -> IdentReportData:
    """The report's tables of ``d``."""
    rows = [
        {
            "name": n,
            "estimate": e["estimate"],
            "ci95_low": e["ci95"][0] if e["ci95"] else math.nan,
            "ci95_high": e["ci95"][1] if e["ci95"] else math.nan,
            "start": e["start"],
            "unit": e["unit"],
            "estimated": e["estimated"],
            "note": e.get("note", ""),
        }
        for n, e in parameter_table(d).items()
    ]
    iv = d.intervals
    corr = pd.DataFrame(iv.correlation, index=list(iv.names), columns=list(iv.names))
    fits = pd.DataFrame(
        [
            {"log": Path(v.log.source).name, "channel": ch, "fit_percent": f}
            for v in d.validation
            for ch, f in v.fit_percent.items()
        ]
    )
    traces = tuple((Path(v.log.source).name, _trace(d, i)) for i, v in enumerate(d.validation))
    fit_on = (
        "the estimation logs (no --validate logs given)"
        if d.validated_on_estimation_logs
        else "the validation logs"
    )
    return IdentReportData(
        name=d.study.name,
        parameters=pd.DataFrame(rows),
        correlation=corr,
        fits=fits,
        traces=traces,
        warnings=d.warnings,
        fit_on=fit_on,
        elapsed_s=d.elapsed_s,
        widening=UNCERTAINTY_WIDENING,
    )
