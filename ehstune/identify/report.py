"""The identification report, identification.html and identification.md, drawn from
:class:`~ehstune.identify.report_data.IdentReportData`.

The blocks and the page style are the study report's (:mod:`ehstune.report.blocks`,
:mod:`ehstune.report.render`): the same HTML/Markdown twins, figures as PNG files beside
the Markdown and embedded in the HTML. Long traces are drawn as min/max envelopes.
"""

from __future__ import annotations

import html
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import pandas as pd

from ..fileio import Staging
from ..report.blocks import Block
from ..report.envelope import trace_view
from ..report.fmt import fmt
from ..report.plotting import draw_channel
from ..report.render import html_page, markdown_page
from .report_data import REPORT_UNITS, IdentReportData

HTML_FILE = "identification.html"
MD_FILE = "identification.md"
DPI = 110


def draw_log(name: str, frame: pd.DataFrame, path: Path) -> Path:
    """Measured against simulated (top of each pair) and residual (bottom) per channel."""
    chans = [c for c in REPORT_UNITS if f"{c}_meas" in frame.columns]
    fig, axes = plt.subplots(2 * len(chans), 1, figsize=(8.5, 2.0 * 2 * len(chans)), sharex=True)
    axes = list(axes) if len(chans) * 2 > 1 else [axes]
    for j, ch in enumerate(chans):
        unit = REPORT_UNITS[ch][0]
        view = trace_view(frame, [f"{ch}_meas", f"{ch}_sim", f"{ch}_res"])
        ax, ar = axes[2 * j], axes[2 * j + 1]
        draw_channel(ax, view, f"{ch}_meas", label="measured", color="#777777", lw=1.0)
        draw_channel(ax, view, f"{ch}_sim", label="simulated", color="#1f5fbf", lw=0.8)
        ax.set_ylabel(f"{ch} [{unit}]")
        ax.legend(loc="upper right", fontsize=7)
        draw_channel(ar, view, f"{ch}_res", color="#b03030", lw=0.6)
        ar.set_ylabel(f"residual [{unit}]")
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"{name}: measured vs simulated (re-started every segment)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def blocks(d: IdentReportData, figs: dict[str, Path]) -> list[Block]:
    """The report as blocks, in reading order."""
    out: list[Block] = []
    if d.warnings:
        out.append(Block("note", items=tuple(html.escape(w) for w in d.warnings)))
    out.append(Block("h2", "Parameters"))
    rows = []
    for _, r in d.parameters.iterrows():
        half = 0.5 * (r.ci95_high - r.ci95_low) / abs(r.estimate) if r.estimate else float("nan")
        ci = (
            f"[{r.ci95_low:.5g}, {r.ci95_high:.5g}] (±{100 * half:.2g} %)"
            if r.estimated
            else "held"
        )
        rows.append(
            (
                f"<code>{r['name']}</code>",
                "none" if pd.isna(r.estimate) else f"{r.estimate:.5g}",
                ci,
                fmt(r.start),
                html.escape(r.unit),
                html.escape(r.note),
            )
        )
    out.append(
        Block(
            "table",
            header=("parameter", "estimate", "95 % interval", "study value", "unit", "note"),
            rows=tuple(rows),
        )
    )
    out.append(
        Block(
            "p",
            "The identified study's uncertainty box is each 95 % interval widened "
            f"{d.widening:g}x about its estimate.",
        )
    )
    if len(d.correlation):
        out.append(Block("h2", "Correlations of the estimates"))
        names = list(d.correlation.columns)
        out.append(
            Block(
                "table",
                header=("", *names),
                rows=tuple(
                    (
                        f"<code>{n}</code>",
                        *(f"{c:+.2f}" for c in row),
                    )
                    for n, row in zip(names, d.correlation.to_numpy(), strict=True)
                ),
            )
        )
    out.append(Block("h2", "Fit per channel"))
    out.append(
        Block(
            "p",
            f"100·(1 − ‖y − ŷ‖/‖y − mean y‖) on {html.escape(d.fit_on)}; ŷ is the identified model "
            "driven by the logged u, re-started every segment.",
        )
    )
    out.append(
        Block(
            "table",
            header=("log", "channel", "fit [%]"),
            rows=tuple(
                (html.escape(str(lg)), str(ch), fmt(float(f)))
                for lg, ch, f in zip(
                    d.fits["log"], d.fits["channel"], d.fits["fit_percent"], strict=True
                )
            ),
        )
    )
    for key, _ in figs.items():
        out.append(
            Block(
                "img",
                text=f"traces and residuals of {html.escape(key.removesuffix('.png'))}",
                key=key,
            )
        )
    out.append(Block("p", f"identify took {d.elapsed_s:.1f} s."))
    return out


def to_html(d: IdentReportData, bl: list[Block], figs: dict[str, Path]) -> str:
    title = f"ehstune identification: {html.escape(d.name)}"
    return html_page(title, bl, figs, file_names=False)


def to_markdown(d: IdentReportData, bl: list[Block], figs: dict[str, Path]) -> str:
    return markdown_page(f"ehstune identification: {d.name}", bl, figs)


def write_report(d: IdentReportData, stage: Staging) -> list[Path]:
    """Draw the figures and write both report files into the staging ``stage``."""
    figs: dict[str, Path] = {}
    for i, (name, frame) in enumerate(d.traces):
        key = f"identification_log{i}.png"
        figs[key] = draw_log(name, frame, stage.path(key))
    bl = blocks(d, figs)
    return [
        stage.write_text(HTML_FILE, to_html(d, bl, figs)),
        stage.write_text(MD_FILE, to_markdown(d, bl, figs)),
        *figs.values(),
    ]
