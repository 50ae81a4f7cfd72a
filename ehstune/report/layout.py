"""Fixed figure layouts: axes placed in inches, a legend measured once and put below them.

matplotlib's constrained layout finds the margins by drawing the figure (every tick label
measured) and then draws it again to save it; for the report's figures that doubled the time
spent in matplotlib. Here the margins are given in inches, sized for the fonts of
:data:`~ehstune.report.style.FONT_PT`; only a figure legend is measured (one text layout of
its entries, no draw of the axes), and the figure grows at the bottom to hold it. The
figure is then drawn once, by ``savefig``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.legend import Legend

from .style import FONT_PT


@dataclass(frozen=True)
class Margins:
    """Space around and between the panels of a grid [in]: ``top`` holds the title,
    ``bottom`` the x tick labels and label, ``left`` the y tick labels and label, ``hspace``
    and ``wspace`` the gaps between panels (a panel title, the next panel's y labels)."""

    left: float = 0.95
    right: float = 0.2
    top: float = 0.75
    bottom: float = 0.6
    hspace: float = 0.45
    wspace: float = 0.95


def grid(
    rows: int,
    cols: int,
    panel: tuple[float, float],
    margins: Margins = Margins(),
    sharex: bool = False,
    width: float | None = None,
) -> tuple[plt.Figure, np.ndarray]:
    """A figure of ``rows`` × ``cols`` axes (array of that shape), each ``panel`` = (width,
    height) [in] unless ``width`` [in] fixes the figure's width (the panels then share what
    the margins leave). ``sharex``: every axes shares the x axis of the first, and only the
    bottom row shows x tick labels."""
    m = margins
    pw = panel[0] if width is None else (width - m.left - m.right - (cols - 1) * m.wspace) / cols
    ph = panel[1]
    fw = m.left + cols * pw + (cols - 1) * m.wspace + m.right
    fh = m.top + rows * ph + (rows - 1) * m.hspace + m.bottom
    fig = plt.figure(figsize=(fw, fh))
    axes = np.empty((rows, cols), dtype=object)
    for i in range(rows):
        for j in range(cols):
            x0 = m.left + j * (pw + m.wspace)
            y0 = fh - m.top - (i + 1) * ph - i * m.hspace
            share = axes[0, 0] if sharex and (i or j) else None
            ax = fig.add_axes((x0 / fw, y0 / fh, pw / fw, ph / fh), sharex=share)
            if sharex and i < rows - 1:
                ax.tick_params(labelbottom=False)
            axes[i, j] = ax
    return fig, axes


def _grow_bottom(fig: plt.Figure, extra: float) -> None:
    """Add ``extra`` inches at the bottom of ``fig``, every axes keeping its size and its
    distance to the top."""
    w, h = fig.get_size_inches()
    boxes = [(ax, ax.get_position()) for ax in fig.axes]
    fig.set_size_inches(w, h + extra)
    for ax, b in boxes:
        y0 = (b.y0 * h + extra) / (h + extra)
        ax.set_position((b.x0, y0, b.width, b.height * h / (h + extra)))
    title = fig._suptitle  # type: ignore[attr-defined]  # keeps its distance to the top
    if title is not None:
        x, y = title.get_position()
        title.set_position((x, 1.0 - (1.0 - y) * h / (h + extra)))


def legend_below(
    fig: plt.Figure,
    handles: Sequence[Any],
    labels: Sequence[str],
    ncol: int,
    fontsize: float = FONT_PT["legend"],
    gap: float = 0.1,
) -> Legend | None:
    """A figure legend under every axes, ``ncol`` columns at most (fewer if they would not
    fit the figure's width); the figure grows at the bottom by the legend's height plus
    ``gap`` [in]. None when there is nothing to show."""
    if not labels:
        return None
    renderer = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    w_in = fig.get_size_inches()[0]
    leg = None
    for n in range(max(1, min(ncol, len(labels))), 0, -1):
        if leg is not None:
            leg.remove()
        leg = fig.legend(
            handles, labels, loc="lower center", ncol=n, fontsize=fontsize, frameon=False,
            bbox_to_anchor=(0.5, 0.0), borderaxespad=0.2,
        )  # fmt: skip
        if leg.get_window_extent(renderer).width / fig.dpi <= w_in - 0.1:
            break
    assert leg is not None
    _grow_bottom(fig, leg.get_window_extent(renderer).height / fig.dpi + gap)
    return leg


def title_top(fig: plt.Figure, text: str, fontsize: float = FONT_PT["suptitle"]) -> None:
    """The figure's title, its top 0.08 in below the figure's top edge."""
    h = fig.get_size_inches()[1]
    fig.suptitle(text, fontsize=fontsize, y=1.0 - 0.08 / h, va="top")
