"""Figures of a report, drawn from a computed :class:`~ehstune.report.data.ReportData`.

Only drawing happens here. Each ``draw_*`` function writes one PNG and returns its path.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from ..tune import pareto
from ..tune.results import EVALUATED_STATES
from .data import ReportData
from .fmt import axis_label, fmt
from .layout import Margins, grid, legend_below, title_top
from .limits import limit_comparison, limit_value, valve_included
from .plotting import draw_channel, fonts
from .resim import TraceCase
from .style import FONT_PT, colour, label

DPI = 90
#: Sizes of the paper-gains stars by controller position: each visible where they coincide.
STAR_SIZES = (380, 170, 80, 36)


def _label(metric: str) -> str:
    return axis_label(metric)


def _save(fig: plt.Figure, path: Path) -> Path:
    """Write ``fig`` as PNG at :data:`DPI` (one draw: its layout is fixed) and close it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fonts(fig)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _finite(df: pd.DataFrame, cols: list[str]) -> pd.DataFrame:
    if df.empty:
        return df
    return df[np.isfinite(df[cols].to_numpy(float)).all(axis=1)]


def log_axes(data: ReportData) -> dict[str, bool]:
    """Objective → draw on a log axis: all finite values > 0 spanning more than 50×."""
    out = {}
    for m in data.objectives:
        vals = np.concatenate(
            [r.trials[m].to_numpy(float) for r in data.controllers.values() if len(r.trials)]
            or [np.zeros(0)]
        )
        vals = vals[np.isfinite(vals)]
        out[m] = bool(len(vals) and vals.min() > 0 and vals.max() / vals.min() > 50.0)
    return out


def _panel(ax: plt.Axes, data: ReportData, x: str, y: str, logs: dict[str, bool]) -> None:
    for pos, (c, r) in enumerate(data.controllers.items()):
        col, name = colour(c), label(c)
        t = r.trials[r.trials["state"].isin(EVALUATED_STATES)] if len(r.trials) else r.trials
        if t.empty:
            continue
        feas = t["feasible"].astype(bool)
        bad = _finite(t[~feas], [x, y])
        n_div = int(t["diverged"].astype(bool).sum())
        ax.scatter(
            bad[x],
            bad[y],
            s=12,
            facecolors="none",
            edgecolors=col,
            alpha=0.22,
            lw=0.6,
            label=f"{name} infeasible ({len(bad)} drawn, {n_div} diverged not drawn)",
        )
        ok = _finite(t[feas], [x, y])
        ax.scatter(
            ok[x], ok[y], s=7, color=col, alpha=0.3, lw=0, label=f"{name} feasible ({len(ok)})"
        )
        fr = _finite(r.front, [x, y])
        if len(fr) and x != "trial":
            two = fr.iloc[pareto.non_dominated(fr[[x, y]].to_numpy(float))].sort_values(x)
            ax.step(two[x], two[y], where="post", color=col, lw=1.3, alpha=0.9)
        if len(fr):
            ax.scatter(
                fr[x],
                fr[y],
                s=22,
                color=col,
                edgecolors="white",
                lw=0.5,
                zorder=3,
                label=f"{name} Pareto front ({len(fr)})",
            )
        if r.recommended is not None:
            ax.scatter(
                [r.recommended[x]],
                [r.recommended[y]],
                s=140,
                marker="D",
                color=col,
                edgecolors="black",
                lw=1.4,
                zorder=5,
                label=f"{name} recommended",
            )
        p = r.paper
        if p is not None and math.isfinite(float(p[x])) and math.isfinite(float(p[y])):
            ax.scatter(
                [p[x]],
                [p[y]],
                s=STAR_SIZES[min(pos, len(STAR_SIZES) - 1)],
                marker="*",
                color=col,
                edgecolors="black",
                lw=0.8,
                zorder=6 + pos,
                label=f"{name} paper gains" + ("" if bool(p["feasible"]) else " (infeasible)"),
            )
    ax.set_xscale("log" if logs.get(x) else "linear")
    ax.set_yscale("log" if logs.get(y) else "linear")
    lim = limit_value(data)
    if math.isfinite(lim) and lim > 0 and "rms_error_deg" in (x, y):
        vert = x == "rms_error_deg"
        (ax.axvline if vert else ax.axhline)(
            lim,
            color="0.3",
            ls="--",
            lw=1.0,
            label=f"physical limit {lim:.3g}° on {limit_comparison(data)[0] or 'its scenario'}"
            f"{', valve included' if valve_included(data.limit) else ''} (shaded: out of reach)",
        )
        lo, hi = ax.get_xlim() if vert else ax.get_ylim()
        (ax.axvspan if vert else ax.axhspan)(min(lo, lim), lim, color="0.5", alpha=0.12, lw=0)
        (ax.set_xlim if vert else ax.set_ylim)(min(lo, lim), hi)
    ax.set_xlabel(_label(x))
    ax.set_ylabel(_label(y))
    ax.grid(True, alpha=0.3, which="both", lw=0.4)


def draw_fronts(data: ReportData, path: Path) -> Path:
    """:func:`fronts_figure` of ``data`` written to ``path``."""
    return _save(fronts_figure(data), path)


def fronts_figure(data: ReportData) -> plt.Figure:
    """Every 2-D projection of the objectives with every controller's trials and fronts."""
    logs = log_axes(data)
    objs = data.objectives
    # one objective: draw it against the trial number
    pairs = list(itertools.combinations(objs, 2)) or [("trial", objs[0])]
    n = len(pairs)
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    fig, axes = grid(rows, cols, (3.6, 3.3), Margins(top=0.45, bottom=0.55, hspace=0.7))
    for ax, (x, y) in zip(axes.flat, pairs, strict=False):
        _panel(ax, data, x, y, logs)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    if not labels:
        axes.flat[0].text(0.5, 0.5, "no completed trial yet", ha="center", va="center",
                          transform=axes.flat[0].transAxes)  # fmt: skip
    legend_below(fig, handles, labels, ncol=3)
    title_top(
        fig,
        f"{data.name}: trials and feasible Pareto fronts ({data.aggregate} over "
        f"{len(data.scenarios)} scenario{'' if len(data.scenarios) == 1 else 's'})",
    )
    fonts(fig)
    return fig


def draw_parallel(data: ReportData, path: Path) -> Path:
    """Parallel coordinates of all fronts on the common normalisation (log where drawn log)."""
    logs = log_axes(data)
    objs = data.objectives
    fronts = {c: _finite(r.front, objs) for c, r in data.controllers.items()}

    def tf(df: pd.DataFrame) -> np.ndarray:
        a = df[objs].to_numpy(float)
        return np.column_stack(
            [np.log10(a[:, k]) if logs[m] else a[:, k] for k, m in enumerate(objs)]
        )

    got = [tf(f) for f in fronts.values() if len(f)]
    fig, axes = grid(1, 1, (0.0, 3.4), Margins(top=0.4, bottom=0.55, right=0.75), width=8.5)
    ax = axes[0, 0]
    if got:
        norm = pareto.Normalisation.of(*got)
        xs = np.arange(len(objs))
        for c, f in fronts.items():
            if len(f) == 0:
                continue
            name = label(c)
            z = norm.apply(tf(f))
            for k, zz in enumerate(z):
                ax.plot(
                    xs,
                    zz,
                    color=colour(c),
                    alpha=0.35,
                    lw=0.8,
                    label=f"{name} front ({len(f)})" if k == 0 else None,
                )
            rec = data.controllers[c].recommended
            if rec is not None:
                zr = norm.apply(tf(pd.DataFrame([rec])))[0]
                ax.plot(
                    xs,
                    zr,
                    color=colour(c),
                    lw=3.0,
                    marker="D",
                    mec="black",
                    label=f"{name} recommended",
                )
        for k, m in enumerate(objs):
            lo, hi = norm.ideal[k], norm.nadir[k]
            show = (lambda v: 10**v) if logs[m] else (lambda v: v)
            ax.annotate(
                f"{show(lo):.3g}",
                (k, 0),
                xytext=(4, -2),
                textcoords="offset points",
                fontsize=FONT_PT["tick"],
                va="top",
            )
            ax.annotate(
                f"{show(hi):.3g}",
                (k, 1),
                xytext=(4, 2),
                textcoords="offset points",
                fontsize=FONT_PT["tick"],
                va="bottom",
            )
            ax.axvline(k, color="0.5", lw=0.6)
        ax.set_xticks(xs, [_label(m) + (" (log)" if logs[m] else "") for m in objs])
        handles, labels = ax.get_legend_handles_labels()
        legend_below(fig, handles, labels, ncol=4)
    else:
        ax.text(0.5, 0.5, "no feasible front", ha="center", va="center", transform=ax.transAxes)
    ax.set_ylim(-0.08, 1.08)
    ax.set_ylabel("normalised (0 = best, 1 = worst)")
    ax.set_title("Pareto fronts in parallel coordinates", fontsize=FONT_PT["suptitle"])
    return _save(fig, path)


def draw_case(case: TraceCase, path: Path, u_max: float) -> Path:
    """:func:`case_figure` of ``case`` written to ``path``."""
    return _save(case_figure(case, u_max), path)


def case_figure(case: TraceCase, u_max: float) -> plt.Figure:
    """The paper's Figs. 3–5 for one scenario: θ with θd (and each controller's θr when a
    governor ran), error, torque, each command [V] against ``u_max`` [V]; the legend below
    the panels."""
    ctrls = list(case.traces)
    n = 3 + len(ctrls)
    fig, axes = grid(n, 1, (0.0, 1.45), Margins(top=0.7, bottom=0.5, hspace=0.42), True, 8.5)
    ax = list(axes[:, 0])
    first = case.traces[ctrls[0]]
    deg = 180.0 / math.pi
    draw_channel(ax[0], first, "theta_d", deg, "θd", color="k", ls="--", lw=1.0)
    for k, c in enumerate(ctrls):
        z = len(ctrls) - k  # the first controller on top, the rest beneath it
        tr, m = case.traces[c], case.metrics[c]
        lab = (
            f"{label(c)}: RMS {fmt(m['rms_error_deg'], 'deg')}, max "
            f"{fmt(m['max_error_deg'], 'deg')}, chattering {fmt(m['chattering'], 'V^2')}"
        )
        if "theta_r" in tr.channels:  # the governed reference this controller's law tracked
            draw_channel(
                ax[0], tr, "theta_r", deg, f"θr {label(c)}", color=colour(c), ls=":", lw=0.9
            )
        draw_channel(ax[0], tr, "theta", deg, lab, color=colour(c), lw=0.8, zorder=z)
        draw_channel(ax[1], tr, "e", deg, color=colour(c), lw=0.6, alpha=0.85, zorder=z)
        draw_channel(ax[2], tr, "tau_L", color=colour(c), lw=0.5, alpha=0.7, zorder=z)
    ax[0].set_ylabel(axis_label("θ, θd", "deg"))
    ax[1].set_ylabel(axis_label("error e", "deg"))
    ax[2].set_ylabel(axis_label("torque τL", "N·m"))
    bands = {(len(t), t.n_samples) for t in case.traces.values() if not t.full_rate}
    # the binning every trace shares goes under the time axis, once (a panel title that held
    # it would not fit the width)
    shared = (
        f"min/max of {len(first)} bins of {first.n_samples} samples"
        if len(bands) == 1 and not any(t.full_rate for t in case.traces.values())
        else None
    )
    for k, c in enumerate(ctrls):
        tr, a = case.traces[c], ax[3 + k]
        draw_channel(a, tr, "u", color=colour(c), lw=0.4)
        a.axhline(u_max, color="0.4", lw=0.6, ls=":")
        a.axhline(-u_max, color="0.4", lw=0.6, ls=":")
        a.set_ylabel(axis_label(f"u {label(c)}", "V"))
        peak = tr.peak_abs("u_cmd") if len(tr) else math.nan
        sat = case.metrics[c]["saturation"]
        band = "" if tr.full_rate else f"min/max of {len(tr)} bins of {tr.n_samples} samples"
        how = f"; {band}" if band and band != shared else ""
        a.set_title(
            f"{label(c)}: peak |u_cmd| {fmt(peak, 'V')} before clipping, saturated "
            f"{100 * sat:.1f} % of samples{how}",
            fontsize=FONT_PT["title"],
            loc="left",
        )
    ax[-1].set_xlabel(
        axis_label("time", "s") + (f"; every trace drawn as {shared}" if shared else "")
    )
    for a in ax:
        a.grid(True, alpha=0.3, lw=0.4)
    handles, labels = ax[0].get_legend_handles_labels()
    legend_below(fig, handles, labels, ncol=2)
    title_top(fig, f"{case.label}\n{_scenario_title(case.scenario)}")
    fonts(fig)
    return fig


def _scenario_title(rec: dict[str, object]) -> str:
    sw = rec["switch_time"]
    df = f"δ_f {rec['delta_f_before']:+.2f}" + (
        "" if sw is None else f" → {rec['delta_f_after']:+.2f} at {sw:g} s"
    )
    return f"κ_L {rec['leakage_scale']:.2f}, F_c {rec['friction']:.1f} rad/s², {df}"


def draw_sensitivity(controller: str, df: pd.DataFrame, path: Path) -> Path:
    """Sobol indices (S1 hatched, ST solid) per factor, one panel per objective."""
    objs = list(dict.fromkeys(df["objective"]))
    fig, axes = grid(1, len(objs), (2.9, 2.6), Margins(left=1.2, wspace=1.25, top=0.55))
    for ax, o in zip(axes[0], objs, strict=True):
        sub = df[df["objective"] == o]
        y = np.arange(len(sub))
        ax.barh(y + 0.2, sub["ST"], height=0.4, color=colour(controller), label="ST")
        ax.barh(
            y - 0.2,
            sub["S1"],
            height=0.4,
            color="white",
            edgecolor=colour(controller),
            hatch="///",
            label="S1",
        )
        ax.set_yticks(y, list(sub["factor"]))
        ax.set_title(o, fontsize=FONT_PT["title"])
        vals = sub[["S1", "ST"]].to_numpy(float)  # all NaN for a constant objective
        ax.set_xlim(left=min(0.0, float(np.nanmin(vals))) if np.isfinite(vals).any() else 0.0)
        ax.grid(True, axis="x", alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    legend_below(fig, handles, labels, ncol=2)
    title_top(fig, f"{label(controller)}: Sobol sensitivity of the objectives")
    return _save(fig, path)


def draw_all(data: ReportData, out: Path) -> dict[str, Path]:
    """Every figure of the report into ``out``; key → path (keys used by the renderers)."""
    u_max = data.study.plant.u_max
    figs = {"fronts": draw_fronts(data, out / "fronts.png")}
    if any(len(r.front) for r in data.controllers.values()):
        figs["parallel"] = draw_parallel(data, out / "fronts_parallel.png")
    if data.resim is not None:
        for case in data.resim.cases:
            figs[case.key] = draw_case(case, out / f"response_{case.key}.png", u_max)

    for c, df in data.sensitivity.items():
        figs[f"sensitivity_{c}"] = draw_sensitivity(c, df, out / f"sensitivity_{c}.png")
    return figs
