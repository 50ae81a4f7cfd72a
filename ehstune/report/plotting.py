"""Figures drawn from computed data: the paper's Figs. 3–5 for one closed-loop trace.

Long traces are drawn as min/max envelopes (:mod:`ehstune.report.envelope`), never decimated.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from .envelope import Envelope, response_view
from .style import FONT_PT


def fonts(fig: plt.Figure) -> None:
    """At least the report's font sizes (:data:`~ehstune.report.style.FONT_PT`) for the axis
    labels and axes titles of ``fig``. Tick labels keep matplotlib's default (10 pt, above
    ``FONT_PT["tick"]``): ``tick_params`` would rebuild every tick before the draw."""
    for ax in fig.axes:
        for lab in (ax.xaxis.label, ax.yaxis.label):
            lab.set_fontsize(max(FONT_PT["label"], lab.get_fontsize()))
        for t in (ax.title, ax._left_title, ax._right_title):  # type: ignore[attr-defined]
            t.set_fontsize(max(FONT_PT["title"], t.get_fontsize()))


def draw_channel(
    ax: Any, view: Envelope, name: str, scale: float = 1.0, label: str | None = None, **style: Any
) -> None:
    """Channel ``name`` of ``view`` times ``scale`` into ``ax``: a line through every sample at
    full rate, else the min–max band of each bin with its mean as a line (never a decimation)."""
    lo, hi, mean = (a * scale for a in view.column(name))
    if view.full_rate:
        ax.plot(view.t, mean, label=label, **style)
        return
    band = {k: v for k, v in style.items() if k in ("color", "zorder")}
    ax.fill_between(view.t, lo, hi, alpha=0.35 * style.get("alpha", 1.0), lw=0, **band)
    ax.plot(view.t, mean, label=label, **{**style, "lw": 0.5 * style.get("lw", 1.0)})


def response_figure(view: Envelope, title: str = "") -> plt.Figure:
    """θ with θd (and θr when a governor ran), tracking error, torque τL and control signal
    over time (Figs. 3–5).

    ``view`` is :func:`response_view` of a trace (SI units); angles are shown in degrees. A
    long trace is drawn as min/max bands per bin with the bin means as lines.
    """
    from .fmt import axis_label
    from .layout import Margins, grid, legend_below, title_top

    deg = 180.0 / np.pi
    fig, axes = grid(4, 1, (0.0, 1.7), Margins(top=0.55 if title else 0.3), True, 8.0)
    ax = list(axes[:, 0])
    draw_channel(ax[0], view, "theta_d", deg, "θd", color="k", ls="--", lw=1.0)
    if "theta_r" in view.channels:  # the governed reference the law tracked
        draw_channel(ax[0], view, "theta_r", deg, "θr (governor)", color="C4", ls=":", lw=1.0)
    draw_channel(ax[0], view, "theta", deg, "θ", color="C0", lw=0.8)
    ax[0].set_ylabel(axis_label("angle", "deg"))
    draw_channel(ax[1], view, "e", deg, color="C3", lw=0.7)
    ax[1].set_ylabel(axis_label("error", "deg"))
    draw_channel(ax[2], view, "tau_L", color="C2", lw=0.5)
    ax[2].set_ylabel(axis_label("torque τL", "N·m"))
    draw_channel(ax[3], view, "u", 1.0, "u (applied)", color="C1", lw=0.5)
    ax[3].set_ylabel(axis_label("command", "V"))
    ax[3].set_xlabel(axis_label("time", "s"))
    peak = view.peak_abs("u_cmd") if len(view) else 0.0
    how = "every sample" if view.full_rate else f"min/max of {len(view)} bins"
    ax[3].set_title(
        f"peak |u_cmd| = {peak:.3g} V before clipping; {view.n_samples} samples, {how}",
        fontsize=FONT_PT["title"],
        loc="left",
    )
    for a in ax:
        a.grid(True, alpha=0.3)
    handles, labels = [], []
    for a in ax:
        h, lab = a.get_legend_handles_labels()
        handles += h
        labels += lab
    legend_below(fig, handles, labels, ncol=4)
    if title:
        title_top(fig, title)
    fonts(fig)
    return fig


def check_figure_path(out: str | Path) -> Path:
    """Raise ConfigError unless ``out`` has an image suffix matplotlib writes (png, pdf, svg…)."""
    from ..errors import ConfigError

    path = Path(out)
    kinds = plt.figure().canvas.get_supported_filetypes()
    plt.close("all")
    if path.suffix.lstrip(".").lower() not in kinds:
        msg = f"unsupported figure type {path.suffix!r} (use .png, .pdf or .svg)"
        raise ConfigError("out", msg)
    return path


def plot_response(
    trace: pd.DataFrame,
    out: str | Path,
    title: str = "",
    dpi: int = 90,
    area: float | None = None,
) -> Path:
    """Draw :func:`response_figure` of ``trace`` (see :func:`response_view`) into the image
    file ``out``; returns its path. The file is written atomically under the output-path
    policy of :func:`ehstune.fileio.check_output` (never through a symlink, never into a
    symlinked folder, never over a file of a results or export directory)."""
    from ..errors import EhstuneError
    from ..fileio import atomic_path, check_output, ensure_dir

    path = check_output(check_figure_path(out), what="a figure")
    fig = response_figure(response_view(trace, area), title)
    try:
        ensure_dir(path.parent)
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=dpi, format=path.suffix.lstrip(".").lower())
    except OSError as err:
        raise EhstuneError(f"cannot write figure {path}: {err.strerror or err}") from None
    finally:
        plt.close(fig)
    return path
