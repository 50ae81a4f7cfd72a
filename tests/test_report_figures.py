"""The report's figures as matplotlib objects: sizes, axes extents, legends and fonts; the
units typeset alike in text and figures; no paired test over fewer than 6 scenarios."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure
from matplotlib.legend import Legend
from matplotlib.text import Text
from test_report import make_results

from ehstune.report.data import load_report_data
from ehstune.report.decision import _paired_text
from ehstune.report.envelope import response_view
from ehstune.report.figures import DPI, _label, case_figure, fronts_figure
from ehstune.report.fmt import axis_label, fmt, metric_unit, unit_text
from ehstune.report.resim import TraceCase
from ehstune.report.resim_blocks import paired_blocks
from ehstune.report.statistics import MIN_PAIRED_SCENARIOS, compare, paired_unavailable
from ehstune.report.style import FONT_PT
from ehstune.report.verdict import write_verdict
from ehstune.sim.metrics import METRICS
from ehstune.tune.pareto import paired_test

CONTROLLERS = ("stabc", "bsmc", "stabc_aw", "pidf")


def _case(n: int = 4, samples: int = 3000) -> TraceCase:
    t = np.arange(samples) * 1e-4
    theta_d = np.radians(17.0) * np.sin(10.0 * t)
    frame = pd.DataFrame(
        {"t": t, "theta": theta_d + 1e-3, "theta_d": theta_d, "e": 1e-3 + 0 * t,
         "tau_L": 100.0 * np.sin(10.0 * t), "u": 9.0 * np.sin(30 * t),
         "u_cmd": 12.0 * np.sin(30 * t)}
    )  # fmt: skip
    view = response_view(frame)
    m = {"rms_error_deg": 0.237, "max_error_deg": 1.31, "chattering": 0.122, "saturation": 0.076}
    rec = {"leakage_scale": 1.0, "friction": 50.0, "delta_f_before": 0.3,
           "delta_f_after": -0.3, "switch_time": 0.5}  # fmt: skip
    names = CONTROLLERS[:n]
    return TraceCase("worst_x", "worst scenario of STABC-AW (scenario 0)", rec,
                     dict.fromkeys(names, view), dict.fromkeys(names, m))  # fmt: skip


def _texts(fig: Figure) -> list[Text]:
    out: list[Text] = [t for t in fig.texts if t.get_text()]
    if fig._suptitle is not None:  # type: ignore[attr-defined]
        out.append(fig._suptitle)  # type: ignore[attr-defined]
    for ax in fig.axes:
        if not ax.get_visible():
            continue
        out += [ax.title, ax._left_title, ax._right_title, ax.xaxis.label, ax.yaxis.label]  # type: ignore[attr-defined]
    for leg in fig.legends:
        out += leg.get_texts()
    return [t for t in out if t.get_text() and t.get_visible()]


def _check_layout(fig: Figure, min_axes_share: float) -> None:
    """Every text inside the figure, every axes at least ``min_axes_share`` of its width,
    fonts at least FONT_PT, the legend under every axes."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()  # type: ignore[attr-defined]
    box = fig.bbox
    for t in _texts(fig):
        e = t.get_window_extent(r)
        assert e.x0 >= box.x0 - 1 and e.x1 <= box.x1 + 1, t.get_text()
        assert e.y0 >= box.y0 - 1 and e.y1 <= box.y1 + 1, t.get_text()
    axes = [ax for ax in fig.axes if ax.get_visible()]
    width = sum(
        ax.get_position().width for ax in axes if ax.get_position().y0 == axes[0].get_position().y0
    )
    assert width >= min_axes_share
    for ax in axes:
        for lab in ax.get_xticklabels() + ax.get_yticklabels():
            assert lab.get_fontsize() >= FONT_PT["tick"]
        assert ax.yaxis.label.get_fontsize() >= 9
    assert len(fig.legends) == 1
    leg: Legend = fig.legends[0]
    assert min(t.get_fontsize() for t in leg.get_texts()) >= 9  # ≥ 9 pt at the saved DPI
    bottom = min(ax.get_tightbbox(r).y0 for ax in axes)
    assert leg.get_window_extent(r).y1 <= bottom + 1  # below every axes and its labels
    # the text of one line is at least 9 pt = 11 px high at the saved DPI
    assert FONT_PT["legend"] * DPI / 72 >= 11


@pytest.mark.parametrize("n", [1, 4])
def test_response_figure_fills_its_width_with_legible_legend_and_titles(n: int) -> None:
    fig = case_figure(_case(n), 10.0)
    assert "min/max" not in fig.axes[-1].get_xlabel()  # every sample drawn
    assert fig.get_size_inches()[0] * DPI == pytest.approx(765)
    for ax in fig.axes:  # every panel spans the figure's width but its margins
        assert ax.get_position().width * 8.5 >= 7.0
    _check_layout(fig, 0.8)
    titles = [ax._left_title.get_text() for ax in fig.axes[3:]]  # type: ignore[attr-defined]
    assert titles[0].startswith("STABC: peak |u_cmd| 12 V before clipping, saturated 7.6 %")
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "STABC: RMS 0.237°, max 1.31°, chattering 0.122 V²" in texts
    plt.close(fig)


def test_long_response_names_its_bins_once_and_keeps_every_title_inside() -> None:
    fig = case_figure(_case(4, 100_000), 10.0)  # 10 s: drawn as 2 000 min/max bins
    _check_layout(fig, 0.8)
    assert (
        fig.axes[-1].get_xlabel()
        == "time [s]; every trace drawn as min/max of 2000 bins of 100000 samples"
    )
    assert all("bins" not in ax._left_title.get_text() for ax in fig.axes)  # type: ignore[attr-defined]
    plt.close(fig)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_results(tmp_path_factory.mktemp("figs") / "tiny")


@pytest.mark.slow
def test_fronts_figure_legend_below_and_readable(tiny: Path) -> None:
    d = load_report_data(tiny, resimulate=False)
    fig = fronts_figure(d)
    _check_layout(fig, 0.7)
    assert [ax.get_xlabel() for ax in fig.axes][:2] == ["rms_error_deg [°]", "rms_error_deg [°]"]
    assert fig.axes[0].get_ylabel() == "chattering [V²]"
    plt.close(fig)


def test_units_are_typeset_alike_in_text_and_figures() -> None:
    for m, (unit, _) in METRICS.items():
        u = metric_unit(m)
        assert "^" not in u and u != "deg"
        assert _label(m) == axis_label(m) == (f"{m} [{u}]" if u else m)
        text = fmt(1.5, unit)
        assert text == ("1.5°" if u == "°" else f"1.5 {u}" if u else "1.5")
    assert unit_text("V^2") == "V²" and unit_text("deg") == "°" and unit_text("1") == ""
    assert axis_label("error e", "deg") == "error e [°]"


def test_paired_test_rule() -> None:
    assert MIN_PAIRED_SCENARIOS == 6
    assert paired_unavailable(6) == "" and paired_unavailable(16) == ""
    assert paired_unavailable(1) == "paired test needs ≥ 6 scenarios; this set has 1"
    assert paired_unavailable(8, 5) == (
        "paired test needs ≥ 6 scenarios; this set has 8 (5 finite for both points)"
    )
    one = paired_test("rms_error_deg", np.array([0.1]), np.array([0.2]))
    assert _paired_text(one, ("stabc", "bsmc")) == paired_unavailable(1)
    six = paired_test("rms_error_deg", np.arange(6.0), np.arange(6.0) + 1.0)
    assert "Wilcoxon p = 0.031" in _paired_text(six, ("stabc", "bsmc"))


@pytest.mark.slow
def test_no_paired_test_over_fewer_than_six_scenarios(tiny: Path) -> None:
    d = load_report_data(tiny)
    assert len(d.scenarios) == 7 and d.resim is not None
    s = compare(d)
    assert s.paired and s.paired_note == ""
    few = d.scenarios.subset([0, 1, 2])
    rs = dataclasses.replace(d.resim, metrics={c: m[:3] for c, m in d.resim.metrics.items()})
    d3 = dataclasses.replace(d, scenarios=few, resim=rs)
    s3 = compare(d3)
    assert s3.paired == {} and s3.paired_note == paired_unavailable(3)
    rep = type("R", (), {"data": d3, "stats": s3})()
    text = " ".join(b.text for b in paired_blocks(rep))  # type: ignore[arg-type]
    assert "Not shown: paired test needs ≥ 6 scenarios; this set has 3." in text
    assert "Wilcoxon" not in text
    verdict = " ".join(write_verdict(d3, s3))
    assert (
        "paired test needs ≥ 6 scenarios; this set has 3" in verdict and "Wilcoxon" not in verdict
    )


def test_simulate_response_figure_has_the_same_layout() -> None:
    from ehstune.report.plotting import response_figure

    fig = response_figure(next(iter(_case(1).traces.values())), "STABC on scenario 0")
    assert fig.get_size_inches()[0] == pytest.approx(8.0)
    _check_layout(fig, 0.8)
    assert [ax.get_ylabel() for ax in fig.axes] == [
        "angle [°]", "error [°]", "torque τL [N·m]", "command [V]"
    ]  # fmt: skip
    plt.close(fig)
