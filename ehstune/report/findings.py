"""docs/findings.md: the measured findings, read from committed results directories.

``python -m ehstune.report.findings results/quickstart results/paper > docs/findings.md``
prints the page; ``make examples`` runs it after the reports and ``tests/test_findings.py``
checks that the committed page equals this output on the committed results. Every number
comes from a file of a results directory (``study.json``, ``trials.parquet``, ``fronts.csv``,
``dominance.csv``, ``limit.json``, ``worst_<controller>.json``, ``sensitivity_<controller>.csv``,
``report.md``); a file that is missing gives "not computed", never a made-up number.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from ..sim.metrics import METRICS
from ..study import Study
from ..tune import resultsfiles, resultstables
from ..tune.results import EVALUATED_STATES, load_results
from .fmt import fmt, pct, times
from .limits import valve_text

#: Metric name → unit ("1": none), for the column headers.
_UNITS = {name: unit for name, (unit, _) in METRICS.items() if unit != "1"}
_HEADER = """\
# Findings

This page is generated: `python -m ehstune.report.findings {args} > docs/findings.md`
(the last step of `make examples`). Each number is read from the committed results
directories named below, and `tests/test_findings.py` fails when the page and those files
disagree. How the numbers are computed: [the report](report.md), [analysis](analysis.md),
[tuning](tuning.md). Numbers have three significant digits; RMS and maximum errors are in
degrees, chattering in V², saturation is a share of samples.
"""


def _optional(read: Any, *args: str | Path) -> tuple[Any, str]:
    """(content, "") of an optional file read by ``read`` (None when absent), or
    (None, "unreadable: FILE: why") when it is damaged."""
    try:
        return read(*args), ""
    except resultsfiles.UnreadableFile as err:
        return None, f"unreadable: {err}"


def _num(x: Any, unit: str = "") -> str:
    """fmt() for stored values that may be None (JSON null) or strings."""
    if x is None:
        return "—"
    return fmt(float(x), unit)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def _metric_columns(frame: pd.DataFrame, objectives: Sequence[str]) -> list[str]:
    """The study's objectives first, then the other metrics the frame holds (METRICS order)."""
    cols = [m for m in objectives if m in frame.columns]
    return cols + [m for m in METRICS if m in frame.columns and m not in cols]


def _label(m: str) -> str:
    unit = _UNITS.get(m)
    return f"{m} [{'°' if unit == 'deg' else unit}]" if unit else m


def _study_lines(st: Study, n: int, controllers: list[str]) -> list[str]:
    """The study's settings (``n``: its number of scenarios)."""
    desc = st.study.description or ""
    return [
        f"Study `{st.study.name}`"
        + (f" ({desc})" if desc else "")
        + ": controllers "
        + ", ".join(f"`{c}`" for c in controllers)
        + f"; {n} scenario{'' if n == 1 else 's'} of {fmt(st.simulation.duration)} s at Ts = "
        f"{fmt(st.simulation.sample_time)} s; objectives "
        + ", ".join(f"`{o}`" for o in st.objectives.names)
        + f" aggregated as `{st.objectives.aggregate}`; stability constraint "
        f"`{st.stability.constraint}`; seed {st.study.seed}.",
        "",
    ]


def _decision_lines(directory: Path) -> list[str]:
    """The first paragraph of the committed report's decision section, quoted."""
    path = directory / "report.md"
    if not path.is_file():
        return ["No `report.md`: the decision is not computed.", ""]
    text = path.read_text(encoding="utf-8").split("\n## Decision\n", 1)
    if len(text) < 2:
        return ["`report.md` has no decision section.", ""]
    para = text[1].strip().split("\n\n", 1)[0].strip()
    return ["The decision section of `report.md` opens with:", "", f"> {para}", ""]


def _trial_lines(
    trials: pd.DataFrame,
    controllers: list[str],
    fronts: pd.DataFrame | None,
    objectives: Sequence[str],
) -> list[str]:
    rows = []
    for c in controllers:
        t = trials[(trials["controller"] == c) & (trials["trial"] >= 0)]
        done = t[t["state"].isin(EVALUATED_STATES)]
        n_front = "—" if fronts is None else str(int((fronts["controller"] == c).sum()))
        rows.append(
            [
                f"`{c}`",
                str(len(t)),
                str(len(done)),
                str(int(done["feasible"].sum())),
                str(int(done["diverged"].sum())),
                n_front,
            ]
        )
    out = ["### Trials (`trials.parquet`, `fronts.csv`)", ""]
    out += _table(
        ["controller", "trials", "evaluated", "feasible", "diverged", "front points"], rows
    )
    paper = trials[trials["is_paper"]]
    if len(paper):
        cols = _metric_columns(paper, objectives)
        prow = []
        for _, r in paper.iterrows():
            where = "baseline" if int(r["trial"]) < 0 else f"trial {int(r['trial'])}"
            prow.append(
                [
                    f"`{r['controller']}`",
                    where,
                    "yes" if r["feasible"] else "no",
                    "yes" if r["diverged"] else "no",
                    *(fmt(float(r[m])) for m in cols),
                ]
            )
        out += ["", "The paper's gains:", ""]
        out += _table(["controller", "row", "feasible", "diverged", *map(_label, cols)], prow)
    return [*out, ""]


def _recommended_lines(
    fronts: pd.DataFrame | None,
    limit: dict[str, Any] | None,
    objectives: Sequence[str],
    bad: str = "",
) -> list[str]:
    out = ["### Recommended points (`fronts.csv`)", ""]
    if fronts is None:
        if bad:
            return [*out, f"`fronts.csv`: {bad}.", ""]
        return [*out, "No `fronts.csv`: the report has not been written.", ""]
    rec = fronts[fronts["recommended"]]
    cols = _metric_columns(rec, objectives)
    bound = None if limit is None else limit.get("rms_error_deg")
    rows = []
    for _, r in rec.iterrows():
        ratio = "—"
        if bound and "rms_error_deg" in r and math.isfinite(float(r["rms_error_deg"])):
            ratio = times(float(r["rms_error_deg"]) / float(bound))
        rows.append(
            [f"`{r['controller']}`", str(int(r["trial"])), *(fmt(float(r[m])) for m in cols), ratio]
        )
    header = ["controller", "trial", *map(_label, cols), "rms_error_deg / limit"]
    out += _table(header, rows)
    out += [
        "",
        "The last column is the aggregated RMS error over the set divided by the "
        "physical limit of the one scenario below.",
    ]
    return [*out, ""]


def _limit_lines(limit: dict[str, Any] | None, bad: str = "") -> list[str]:
    out = ["### Physical limit (`limit.json`)", ""]
    if bad:
        return [*out, bad + ".", ""]
    if limit is None:
        return [*out, "No `limit.json`: not computed.", ""]
    idx = limit.get("scenario_index")
    where = "the paper's case" if idx is None else f"scenario {idx} of the set"
    flow = limit.get("flow_demand") or {}
    text = (
        f"On {where} the lowest RMS error any command within ±u_max achieves is "
        f"{_num(limit.get('rms_error_deg'), 'deg')} (IPOPT `{limit.get('status')}`, "
        f"{limit.get('iterations')} iterations, {_num(limit.get('solve_s'))} s); replaying "
        f"that command on the exact plant gives {_num(limit.get('replay_rms_error_deg'), 'deg')}"
    )
    # the plant model of the limit (files written before it was recorded: the ideal valve)
    text += f" ({valve_text(limit)})." if "plant_model" in limit else "."
    if flow:
        text += (
            f" At peak speed the displacement flow demand is {_num(flow.get('demand_m3_s'))} m³/s "
            f"against a valve capacity of {_num(flow.get('capacity_m3_s'))} m³/s "
            f"(ratio {_num(flow.get('ratio'))})."
        )
    out.append(text)
    phases = limit.get("rms_error_deg_by_phase") or {}
    if phases:
        out += [
            "",
            "By phase: " + "; ".join(f"{k}: {_num(v, 'deg')}" for k, v in phases.items()) + ".",
        ]
    grid = limit.get("grid_check")
    if grid:
        out += [
            "",
            f"On the refined grid ({_num(grid.get('control_interval_s'))} s intervals) "
            f"the limit is {_num(grid.get('rms_error_deg'), 'deg')} (absolute change "
            f"{_num(grid.get('absolute_change_deg'), 'deg')}).",
        ]
    return [*out, ""]


def _worst_lines(directory: Path, controllers: list[str]) -> list[str]:
    out = ["### Worst case in the uncertainty box (`worst_<controller>.json`)", ""]
    rows = []
    for c in controllers:
        w, bad = _optional(resultsfiles.read_worst, directory, c)
        if bad:
            rows.append([f"`{c}`", "—", "—", bad, "—", "—", "—", "—"])
            continue
        if w is None:
            rows.append([f"`{c}`", "—", "—", "not computed", "—", "—", "—", "—"])
            continue
        s = w.get("scenario") or {}
        unit = _UNITS.get(str(w["objective"]), "")
        value, study = w.get("value"), w.get("study_max")
        ratio = times(value / study) if value is not None and study else "—"
        if w.get("diverged"):
            shown = "diverged"
        else:
            shown = _num(value, unit)
        df = f"{_num(s.get('delta_f_before'))} → {_num(s.get('delta_f_after'))}"
        if s.get("delta_f_before") == s.get("delta_f_after"):
            df = _num(s.get("delta_f_before"))
        scen = f"κ_L {_num(s.get('leakage_scale'))}, F_c {_num(s.get('friction'))}, δf {df}"
        rows.append(
            [
                f"`{c}`",
                "—" if w.get("trial") is None else str(w["trial"]),
                f"`{w['objective']}`",
                shown,
                _num(study, unit),
                ratio,
                str(w.get("source")),
                scen,
            ]
        )
    out += _table(
        [
            "controller",
            "trial",
            "objective",
            "worst found",
            "worst of the set",
            "ratio",
            "source",
            "scenario",
        ],
        rows,
    )
    return [*out, ""]


def _dominance_lines(directory: Path, controllers: list[str]) -> list[str]:
    out = ["### Fronts (`dominance.csv`)", ""]
    dom, bad = _optional(resultstables.read_dominance, directory)
    if dom is None:
        return [
            *out,
            f"`dominance.csv`: {bad}." if bad else "No `dominance.csv`: not computed.",
            "",
        ]
    others = [c for c in controllers if c in dom.columns]
    rows = []
    for rec in dom.to_dict("records"):
        c = str(rec["controller"])
        cells = [pct(float(rec[o])) if o != c else "—" for o in others]
        rows.append([f"`{c}`", fmt(float(rec["hypervolume"])), *cells])
    out += _table(
        ["front", "hypervolume", *(f"share of `{o}`'s front it dominates" for o in others)], rows
    )
    return [*out, ""]


def _sensitivity_lines(directory: Path, controllers: list[str]) -> list[str]:
    out = ["### Sensitivity (`sensitivity_<controller>.csv`)", ""]
    rows = []
    for c in controllers:
        tab, bad = _optional(resultsfiles.read_sensitivity, directory, c)
        if tab is None:
            rows.append([f"`{c}`", "—", bad or "not computed"])
            continue
        for obj, grp in tab.groupby("objective", sort=False):
            if not grp["ST"].notna().any():
                rows.append([f"`{c}`", f"`{obj}`", "NaN: no finite variance over the sample"])
                continue
            grp = grp.sort_values("ST", ascending=False, kind="stable")
            cells = [
                f"{r['factor']} {fmt(float(r['ST']))} ± {fmt(float(r['ST_conf']))}"
                for r in grp.to_dict("records")
            ]
            rows.append([f"`{c}`", f"`{obj}`", ", ".join(cells)])
    out += ["Total Sobol indices ST with their 95 % half-widths, largest first:", ""]
    out += _table(["controller", "objective", "ST per factor"], rows)
    return [*out, ""]


def study_findings(directory: str | Path) -> list[str]:
    """The section of one results directory, as Markdown lines."""
    d = Path(directory)
    res = load_results(d)  # study.json, trials.parquet, scenarios.parquet, validated
    meta = res.meta
    controllers = [str(c) for c in meta.get("controllers") or res.study.study.controllers]
    objectives = list(res.study.objectives.names)
    trials = res.trials
    fronts, fronts_bad = _optional(resultstables.read_fronts, d)
    limit, limit_bad = _optional(resultsfiles.read_limit, d)
    shown = d.as_posix()
    out = [f"## `{shown}`", ""]
    if not d.is_absolute() and (d / "report.md").is_file():
        out += [f"Report: [{shown}/report.md](../{shown}/report.md).", ""]
    out += _study_lines(res.study, len(res.scenarios), controllers)
    out += _decision_lines(d)
    out += _trial_lines(trials, controllers, fronts, objectives)
    out += _recommended_lines(fronts, limit, objectives, fronts_bad)
    out += _limit_lines(limit, limit_bad)
    out += _worst_lines(d, controllers)
    out += _dominance_lines(d, controllers)
    out += _sensitivity_lines(d, controllers)
    return out


def findings_markdown(results_dirs: Sequence[str | Path]) -> str:
    """docs/findings.md for these results directories, in this order."""
    args = " ".join(Path(p).as_posix() for p in results_dirs)
    lines = [_HEADER.format(args=args)]
    for d in results_dirs:
        lines += study_findings(d)
    return "\n".join(lines).rstrip("\n") + "\n"


def main(argv: Sequence[str]) -> int:
    """Print the page for the results directories given; exit status 2 without any."""
    if not argv:
        print("usage: python -m ehstune.report.findings RESULTS_DIR ...", file=sys.stderr)
        return 2
    sys.stdout.write(findings_markdown(list(argv)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
