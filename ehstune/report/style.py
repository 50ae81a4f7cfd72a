"""How a report shows things: controllers (label, colour, order) and figure fonts (units:
:func:`ehstune.report.fmt.unit_text`).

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
