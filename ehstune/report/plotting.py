"""Figures drawn from computed data: the paper's Figs. 3–5 for one closed-loop trace."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd


def response_figure(trace: pd.DataFrame, title: str = "") -> plt.Figure:
    """θ with θd, tracking error, torque τL and control signal over time (Figs. 3–5).

    ``trace`` has the columns of ``kernel.TRACE_CHANNELS`` in SI units; angles are shown in
    degrees.
    """
    t = trace["t"].to_numpy()
    fig, ax = plt.subplots(4, 1, figsize=(8.0, 8.5), sharex=True, constrained_layout=True)
    ax[0].plot(t, np.degrees(trace["theta_d"]), "k--", lw=1.0, label="θd")
    ax[0].plot(t, np.degrees(trace["theta"]), "C0", lw=0.8, label="θ")
    ax[0].set_ylabel("angle [deg]")
    ax[0].legend(loc="upper right", fontsize=8)
    ax[1].plot(t, np.degrees(trace["e"]), "C3", lw=0.7)
    ax[1].set_ylabel("error [deg]")
    ax[2].plot(t, trace["tau_L"], "C2", lw=0.5)
    ax[2].set_ylabel("torque τL [N·m]")
    ax[3].plot(t, trace["u"], "C1", lw=0.5, label="u (applied)")
    ax[3].set_ylabel("command [V]")
    ax[3].set_xlabel("time [s]")
    peak = float(np.nanmax(np.abs(trace["u_cmd"]))) if len(trace) else 0.0
    ax[3].set_title(f"peak |u_cmd| = {peak:.3g} V before clipping", fontsize=8, loc="right")
    for a in ax:
        a.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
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


def plot_response(trace: pd.DataFrame, out: str | Path, title: str = "", dpi: int = 90) -> Path:
    """Draw :func:`response_figure` into the PNG file ``out``; returns its path."""
    from ..errors import EhstuneError

    fig = response_figure(trace, title)
    path = check_figure_path(out)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=dpi)
    except OSError as err:
        raise EhstuneError(f"cannot write figure {path}: {err.strerror or err}") from None
    finally:
        plt.close(fig)
    return path
