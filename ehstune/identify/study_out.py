"""What ``identify`` writes: identification.json and identified.toml (SPEC §12).

identified.toml is the input study with
- ``[plant]`` β, kt, B set to their estimates, and the valve's ``spool_limit`` and
  ``valve_rate_limit`` when they were estimated (they are the plant's, not scenario factors:
  no uncertainty range; their intervals are in identification.json and the description);
- ``[uncertainty]`` from the 95 % intervals widened by :data:`UNCERTAINTY_WIDENING`: a
  parameter estimated as x with interval x ± h gets the box x ± W·h (W = 2), as a range for
  ``friction``, ``leakage_scale``, ``valve_bandwidth``, ``valve_damping`` (clipped to their
  admissible values) and as the ``relative`` half-width W·h/x (at most 0.9) for β, kt, B.
  A parameter that was not estimated keeps the input study's range (or none). The widening
  covers what the intervals do not: the log conditions (temperature, supply) drifting
  between the rig runs and the tuned use, and the model's own simplifications;
- the fixed scenarios and the paper case left out (they describe the paper's actuator,
  not this one); δ_f, the scenario count, the search and everything else as in the input;
- ``[study] name`` ``<name>-identified`` and a ``description`` saying which parameters came
  from which logs, with their intervals (the study report shows it).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ..inputfiles import parse_toml
from ..sim.scenarios import EFFECT_FACTORS
from ..study import Study, parse_study
from .identification import Identification
from .intervals import Z95
from .model import PARAMETERS
from .tomlwrite import dumps

#: Factor W on the 95 % half-width for the identified study's uncertainty box.
UNCERTAINTY_WIDENING = 2.0
#: File names in the output directory.
JSON_FILE = "identification.json"
TOML_FILE = "identified.toml"
#: Suffix of the identified study's name.
NAME_SUFFIX = "-identified"
_RANGE_LIMITS = {"friction": (0.0, 1e4), "leakage_scale": (0.0, 100.0)}


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def parameter_table(d: Identification) -> dict[str, dict[str, Any]]:
    """name → estimate, ci95 (None when held), unit, estimated, note (SI units)."""
    iv = d.intervals
    ci = {n: iv.ci95[i] for i, n in enumerate(iv.names)}
    out: dict[str, dict[str, Any]] = {}
    for n, v in d.values.items():
        est = n in ci
        e: dict[str, Any] = {
            "estimate": _num(v),  # None: a valve limit held at "none"
            "ci95": [float(ci[n][0]), float(ci[n][1])] if est else None,
            "unit": PARAMETERS[n],
            "estimated": est,
            "start": _num(d.start[n]),
        }
        if not est:
            e["note"] = d.held[n]
        elif n in d.weak:
            e["note"] = "poorly excited (wide interval)"
        out[n] = e
    return out


def identification_record(d: Identification) -> dict[str, Any]:
    """The identification.json object (SPEC §12 keys first, then the details)."""
    iv = d.intervals
    fp = d.fit_percent()
    return {
        "parameters": parameter_table(d),
        "fit_percent": {k: _num(v) for k, v in fp.items()},
        "logs": [g.describe() for g in d.logs],
        "validation": [
            {**v.log.describe(), "fit_percent": {k: _num(x) for k, x in v.fit_percent.items()}}
            for v in d.validation
        ],
        "fit_on": "estimation logs (no --validate given)"
        if d.validated_on_estimation_logs
        else "validation logs",
        "correlation": {"names": list(iv.names), "matrix": np.round(iv.correlation, 6).tolist()},
        "information_eigenvalues": [float(x) for x in iv.info_eigenvalues],
        "residual_std": iv.residual_std,
        "noise_weights": d.sigma,
        "warnings": list(d.warnings),
        "uncertainty_widening": UNCERTAINTY_WIDENING,
        "method": {
            "estimator": "segment-wise output error, Levenberg-Marquardt, finite-difference "
            "Jacobian (minmod of forward and backward) over the compiled RK4 plant "
            "(ehstune.identify)",
            "segment_s": d.options.segment_s,
            "interval": "Gauss-Newton sandwich covariance, per-channel residual variance, "
            f"z = {Z95:.4f}",
            "iterations_status": d.fit.status,
            "evaluations": d.fit.nfev,
        },
        "elapsed_s": d.elapsed_s,
    }


def identified_name(name: str) -> str:
    return name[: 58 - len(NAME_SUFFIX)] + NAME_SUFFIX


def _description(d: Identification) -> str:
    iv = d.intervals
    parts = [
        f"{n} = {iv.estimate[i]:.5g} [{lo:.5g}, {hi:.5g}]"
        for i, (n, (lo, hi)) in enumerate(zip(iv.names, iv.ci95, strict=True))
    ]
    logs = ", ".join(Path(g.source).name for g in d.logs)
    held = f"; held at the study's values: {', '.join(d.held)}" if d.held else ""
    return (
        f"Identified from rig logs {logs} (ehstune identify; 95 % intervals, box widened "
        f"{UNCERTAINTY_WIDENING:g}x): {'; '.join(parts)}{held}. {d.study.study.description}"
    ).strip()


def identified_dict(d: Identification) -> dict[str, Any]:
    """The identified study as plain data (see the module docstring)."""
    st: Study = d.study
    out: dict[str, Any] = st.model_dump(mode="json", by_alias=True)
    iv = d.intervals
    half = {n: UNCERTAINTY_WIDENING * Z95 * s for n, s in zip(iv.names, iv.std, strict=True)}
    est = dict(zip(iv.names, iv.estimate, strict=True))
    out["study"]["name"] = identified_name(st.name)
    out["study"]["description"] = _description(d)
    for n in ("beta", "kt", "B", "spool_limit", "valve_rate_limit"):
        if n in est:
            out["plant"][n] = float(est[n])
    unc = out["uncertainty"]
    unc["fixed"] = []
    unc["paper_case"] = False
    rel = dict(unc.get("relative") or {})
    for n in ("beta", "kt", "B"):
        if n in est and est[n] > 0:
            rel[n] = float(min(half[n] / est[n], 0.9))
    unc["relative"] = rel
    for n in ("friction", "leakage_scale"):
        if n in est:
            lo_min, hi_max = _RANGE_LIMITS[n]
            unc[n] = [float(max(est[n] - half[n], lo_min)), float(min(est[n] + half[n], hi_max))]
    for n in ("valve_bandwidth", "valve_damping"):
        if n in est:
            _, lo_min, hi_max = EFFECT_FACTORS[n]
            lo = max(est[n] - half[n], 0.05 * est[n], lo_min)
            unc[n] = [float(lo), float(min(est[n] + half[n], hi_max))]
    if unc["scenarios"] == 0 and not unc.get("corners"):
        unc["scenarios"] = 8  # the fixed scenarios are gone: sample the identified box
    return out


def identified_toml(d: Identification) -> tuple[str, Study]:
    """The identified.toml text and the study it loads as (validated here)."""
    header = (
        "Study identified from rig logs by `ehstune identify` (SPEC §12): [plant] beta, kt, B\n"
        f"are estimates; [uncertainty] is the 95 % intervals widened {UNCERTAINTY_WIDENING:g}x."
    )
    text = dumps(identified_dict(d), header)
    return text, parse_study(parse_toml(text, TOML_FILE), TOML_FILE)
