"""How a controller is shown in a report: its label and colour, and the order of controllers.

Every label and colour in ``ehstune.report`` comes from :func:`controller_style`, and every
ordering of controllers from :func:`report_order`. Until the controller registry provides them,
the names of today's controllers have fixed entries and any other name gets its upper-cased
name and a colour from a fixed palette, chosen by a stable hash of the name.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable, Mapping
from types import MappingProxyType

#: Label and colour of the controllers that have them; also the report's order of controllers.
KNOWN_STYLES: Mapping[str, tuple[str, str]] = MappingProxyType({
    "stabc": ("STABC", "#1f5fbf"),
    "bsmc": ("BSMC", "#c8322b"),
})  # fmt: skip

#: Colours for any other controller (matplotlib's tab10 without its blue and red).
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
    if name in KNOWN_STYLES:
        return KNOWN_STYLES[name]
    return name.upper(), PALETTE[zlib.crc32(name.encode("utf-8")) % len(PALETTE)]


def label(name: str) -> str:
    """The label of controller ``name`` (see :func:`controller_style`)."""
    return controller_style(name)[0]


def colour(name: str) -> str:
    """The colour of controller ``name`` (see :func:`controller_style`)."""
    return controller_style(name)[1]


def report_order(names: Iterable[str]) -> list[str]:
    """``names`` without repeats: the styled controllers first (in their order), then the rest."""
    unique = list(dict.fromkeys(names))
    known = [n for n in KNOWN_STYLES if n in unique]
    return known + [n for n in unique if n not in KNOWN_STYLES]
