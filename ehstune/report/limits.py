"""The physical limit of ``limit.json`` placed against a report's recommended points."""

from __future__ import annotations

import math

from ..analysis.limit import valve_included, valve_text
from ..sim.metrics import METRIC_NAMES
from .data import ReportData

__all__ = ["limit_comparison", "limit_value", "limit_valve", "valve_included", "valve_text"]

#: Deployment factors of a scenario record (present when the set has any, SPEC §10).
_EFFECT_KEYS = ("valve_bandwidth", "valve_damping", "load_torque", "load_time", "delay_samples")


def _same_scenario(a: dict[str, object], b: dict[str, object]) -> bool:
    keys: tuple[str, ...] = ("leakage_scale", "friction", "delta_f_before", "delta_f_after")
    keys += tuple(k for k in _EFFECT_KEYS if k in a and k in b)
    if not all(
        isinstance(a.get(k), int | float) and isinstance(b.get(k), int | float) for k in keys
    ):
        return False
    sa, sb = a.get("switch_time"), b.get("switch_time")
    return all(math.isclose(float(a[k]), float(b[k]), abs_tol=1e-12) for k in keys) and (  # type: ignore[arg-type]
        (sa is None and sb is None)
        or (isinstance(sa, int | float) and isinstance(sb, int | float) and math.isclose(sa, sb))
    )


def limit_valve(d: ReportData) -> str:
    """:func:`valve_text` of the report's ``limit.json`` against its study's valve."""
    return valve_text(d.limit, d.study.plant.valve_order)


def limit_value(d: ReportData) -> float:
    """The limit's RMS error [deg] from ``limit.json`` (NaN when absent or not finite)."""
    x = (d.limit or {}).get("rms_error_deg")
    return float(x) if isinstance(x, int | float) and not isinstance(x, bool) else math.nan


def limit_comparison(d: ReportData, ungoverned: bool = False) -> tuple[str, dict[str, float]]:
    """Where the physical limit applies and each recommended point's RMS error [deg] there
    (``ungoverned``: of the points behind a reference governor, with it switched off).

    The scenario of ``limit.json`` is found by ``scenario_index`` (an index into the study's
    set), else by its ``scenario`` record (a scenario of the set, or the paper's case traced for
    the report), else ``scenario`` as an index or "paper". Empty when the limit's window ends
    before the run does (different windows are not comparable) or no match is found.
    """
    lim = d.limit or {}
    if d.resim is None or not lim:
        return "", {}
    window = lim.get("window")
    if isinstance(window, list) and len(window) == 2:
        if float(window[1]) < d.study.simulation.duration - 1e-6:
            return "", {}
    rs = d.resim
    j = METRIC_NAMES.index("rms_error_deg")
    case = next((k for k in rs.cases if k.key == "paper_case"), None)
    idx = lim.get("scenario_index")
    rec = lim.get("scenario")
    if not isinstance(idx, int) and isinstance(rec, dict):
        same = [i for i in range(len(d.scenarios)) if _same_scenario(rec, d.scenarios.record(i))]
        idx = same[0] if same else None
        if idx is None and case is not None and _same_scenario(rec, case.scenario):
            idx = "paper"
    if idx is None and isinstance(rec, int | str):
        idx = rec
    if isinstance(idx, int) and not isinstance(idx, bool) and 0 <= idx < len(d.scenarios):
        per = rs.ungoverned if ungoverned else rs.metrics
        return f"scenario {idx}", {c: float(m[idx, j]) for c, m in per.items()}
    if idx in ("paper", "paper_case") and case is not None:
        one = case.ungoverned if ungoverned else case.metrics
        return "the paper's case", {c: m["rms_error_deg"] for c, m in one.items()}
    return "", {}
