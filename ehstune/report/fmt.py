"""Number formatting shared by the verdict, the blocks and the appendix of a report."""

from __future__ import annotations

import math

#: Metric units (``ehstune.sim.metrics.METRICS``) as the report's text and figures show them.
UNIT_TEXT: dict[str, str] = {"deg": "°", "V^2": "V²", "1": "", "rad/s^2": "rad/s²"}


def fmt(x: float, unit: str = "") -> str:
    """Three significant digits; "—" for NaN, "∞" for +inf; unit appended when given, typeset
    as in the figures (:func:`unit_text`: "V^2" → "V²", "deg" → "°")."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    if math.isinf(x):
        return "∞" if x > 0 else "−∞"
    s = f"{x:.3g}"
    u = unit_text(unit)
    if u == "°":
        return f"{s}°"
    return f"{s} {u}" if u else s


def times(k: float) -> str:
    """A factor ≥ 1 as "7.3×" (two significant digits) or "140×" (integer from 10 on)."""
    return f"{k:.0f}×" if k >= 10 else f"{k:.2g}×"


def pct(share: float) -> str:
    """A share in [0, 1] as "42 %" ("—" for NaN)."""
    return "—" if math.isnan(share) else f"{100.0 * share:.0f} %"


def fmt_p(p: float) -> str:
    """A p-value: "p < 0.001", "p = 0.031" or "p undefined" (NaN)."""
    if math.isnan(p):
        return "p undefined"
    return "p < 0.001" if p < 0.001 else f"p = {p:.2g}"


def unit_text(unit: str) -> str:
    """A unit as text and figures of a report show it: "V^2" → "V²", "deg" → "°", "1" → ""."""
    return UNIT_TEXT.get(unit, unit)


def metric_unit(metric: str) -> str:
    """The typeset unit of metric ``metric`` ("" for a ratio or an unknown name)."""
    from ..sim.metrics import METRICS

    return unit_text(METRICS[metric][0]) if metric in METRICS else ""


def axis_label(name: str, unit: str | None = None) -> str:
    """An axis label: ``name [unit]``, the unit typeset by :func:`unit_text` (default: the
    metric's own, :func:`metric_unit`); just ``name`` without a unit."""
    u = metric_unit(name) if unit is None else unit_text(unit)
    return f"{name} [{u}]" if u else name
