"""How a report shows things: controllers (label, colour, order), units and figure fonts.

Every label and colour in ``ehstune.report`` comes from :func:`controller_style`, and every
ordering of controllers from :func:`report_order`. A registered controller has its spec's label
and colour (``ehstune.controllers``); a controller that only appears in stored trials (a
plug-in this installation does not have) gets its upper-cased name and a colour from a fixed
palette, chosen by a stable hash of the name.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable

from ..controllers import REGISTRY, report_rank
from ..controllers import controller_style as _registered_style

#: Font sizes of the report's figures [pt] (at the saved DPI, 9 pt is 11 px at 90 dpi).
FONT_PT: dict[str, float] = {"legend": 9, "tick": 9, "label": 10, "title": 9.5, "suptitle": 11}
#: Metric units (``ehstune.sim.metrics.METRICS``) as the report typesets them.
UNIT_TEXT: dict[str, str] = {"deg": "°", "V^2": "V²", "1": "", "rad/s^2": "rad/s²"}

#: Colours for controllers this installation does not know (matplotlib's tab10).
PALETTE: tuple[str, ...] = (
    "#2ca02c",
    "#ff7f0e",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
)


def controller_style(name: str) -> tuple[str, str]:
    """(label, colour) of controller ``name``; the same name always gets the same pair."""
    if name in REGISTRY:
        return _registered_style(name)
    return name.upper(), PALETTE[zlib.crc32(name.encode("utf-8")) % len(PALETTE)]


def label(name: str) -> str:
    """The label of controller ``name`` (see :func:`controller_style`)."""
    return controller_style(name)[0]


def colour(name: str) -> str:
    """The colour of controller ``name`` (see :func:`controller_style`)."""
    return controller_style(name)[1]


def report_order(names: Iterable[str]) -> list[str]:
    """``names`` without repeats: registered controllers first (in their report order), then
    the rest in the order given."""
    unique = list(dict.fromkeys(names))
    known = sorted((n for n in unique if n in REGISTRY), key=report_rank)
    return known + [n for n in unique if n not in REGISTRY]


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
