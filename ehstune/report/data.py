"""The data behind a study report: fronts, indicators, recommended points, re-simulations.

:func:`build_report_data` reads a results directory (see :mod:`ehstune.tune.results`) and returns a
frozen :class:`ReportData`. It reads only what the tuning step stored, plus the re-simulations
of the recommended points it runs itself (per-scenario metrics for the paired comparison and
traces for the time-domain figures, in :mod:`ehstune.report.resim`). Drawing is in
:mod:`ehstune.report.figures`, the content blocks in :mod:`ehstune.report.blocks` and
:mod:`ehstune.report.appendix`, HTML and Markdown in :mod:`ehstune.report.render`, the verdict
sentences in :mod:`ehstune.report.verdict`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import pandas as pd

from ..controllers import GAIN_NAMES, Controller, Gains, make_gains, paper_gains
from ..sim.metrics import METRIC_NAMES
from ..sim.scenarios import ScenarioSet
from ..study import Study
from ..tune import pareto
from ..tune.results import BASELINE_STATE, Results, load_results
from . import resim as report_resim
from .resim import Resimulation

#: How many least-infeasible trials are shown when a controller has no feasible one.
N_LEAST_INFEASIBLE = 5


@dataclass(frozen=True)
class ControllerReport:
    """One controller's trials, front and recommended point.

    ``counts`` has keys trials, complete, feasible, diverged, running, failed, target.
    ``binding`` lists (constraint, number of completed infeasible trials that violate it),
    most frequent first; "diverged" counts divergence.
    """

    controller: Controller
    counts: dict[str, int]
    trials: pd.DataFrame
    front: pd.DataFrame
    hypervolume: float
    recommended: pd.Series | None
    rule: str
    paper: pd.Series | None
    least_infeasible: pd.DataFrame
    binding: list[tuple[str, int]]


@dataclass(frozen=True)
class StabilityRow:
    """Stability margins (check → margin, positive when it holds) of one gain set."""

    controller: str
    label: str  # "recommended" | "paper gains"
    margins: dict[str, float]
    source: str  # "stored" (trials.parquet) | "computed" | "unavailable"
    enforced: tuple[str, ...] | None = None  # checks the [stability] mode enforces; None unknown


@dataclass(frozen=True)
class ReportData:
    """Everything a report shows; arrays and frames in the units of the metric names."""

    name: str
    description: str
    path: Path
    study: Study
    meta: dict[str, Any]
    objectives: list[str]
    aggregate: str
    decision: str
    study_controllers: list[str]
    controllers: dict[str, ControllerReport]
    scenarios: ScenarioSet
    normalisation: pareto.Normalisation | None
    dominance: dict[tuple[str, str], float]  # (by, of) → share of front ``of`` dominated
    chatter_ratio: float  # BSMC / STABC chattering at equal RMS error (NaN if undefined)
    resim: Resimulation | None
    paired: list[pareto.PairedTest]  # x = stabc, y = bsmc
    stability: list[StabilityRow]
    bounds: dict[str, Any]
    limit: dict[str, Any] | None
    sensitivity: dict[str, pd.DataFrame]
    notes: list[str]
    verdict: list[str] = field(default_factory=list)

    def pair(self) -> tuple[str, str] | None:
        """("stabc", "bsmc") when both have a recommended point, else None."""
        c = self.controllers
        if all(k in c and c[k].recommended is not None for k in ("stabc", "bsmc")):
            return "stabc", "bsmc"
        return None


def _gains_of(row: pd.Series, controller: Controller, cross_term: str) -> Gains:
    vals = {n: float(row[n]) for n in GAIN_NAMES[controller] if n in row and pd.notna(row[n])}
    return make_gains(controller, vals, cross_term)


def _reason_parts(reason: str) -> list[str]:
    """Constraint names in a stored ``reason``: "lmi constraint violated (+0.3)" → "lmi"."""
    out = []
    for part in str(reason).split(";"):
        p = part.strip()
        if not p:
            continue
        if p.startswith("diverged"):
            out.append("diverged")
        elif " constraint violated" in p:
            out.append(p.split(" constraint violated")[0])
        else:
            out.append(p.split("(")[0].strip())
    return out


def _violation(df: pd.DataFrame) -> pd.Series:
    """Total shortfall Σ max(0, −margin) over the margin columns (NaN margins ignored)."""
    cols = [c for c in df.columns if c.startswith("margin_")]
    if not cols:
        return pd.Series(0.0, index=df.index)
    return (-df[cols].astype(float)).clip(lower=0.0).fillna(0.0).sum(axis=1)


def _controller_report(res: Results, c: Controller, objectives: list[str]) -> ControllerReport:
    rows = res.controller_trials(c)
    t = rows[rows["state"] != BASELINE_STATE] if len(rows) else rows  # the optuna trials
    # The paper baseline row; results of older versions flag a COMPLETE trial instead.
    paper = rows[rows["is_paper"].astype(bool) & rows["state"].isin([BASELINE_STATE, "COMPLETE"])]
    paper = paper.sort_values("state", key=lambda s: s != BASELINE_STATE, kind="stable")
    done = t[t["state"] == "COMPLETE"] if len(t) else t
    counts = {
        "trials": len(t),
        "complete": len(done),
        "feasible": int(done["feasible"].astype(bool).sum()) if len(done) else 0,
        "diverged": int(done["diverged"].astype(bool).sum()) if len(done) else 0,
        "running": int((t["state"] == "RUNNING").sum()) if len(t) else 0,
        "failed": int((t["state"] == "FAIL").sum()) if len(t) else 0,
        "target": res.study.study.trials,
    }
    fr = pareto.front(t, objectives) if len(t) else t
    rec, rule = None, "no feasible trial"
    if len(fr):
        i, rule = pareto.choose(fr[objectives].to_numpy(dtype=float), res.study.report)
        rec = fr.iloc[i]
    infeas = done[~done["feasible"].astype(bool)] if len(done) else done
    tally: dict[str, int] = {}
    for r in infeas["reason"] if len(infeas) else []:
        for name in set(_reason_parts(r)):
            tally[name] = tally.get(name, 0) + 1
    least = infeas.iloc[0:0]
    if counts["feasible"] == 0 and len(infeas):
        viol = (
            infeas["constraint_max"].astype(float)
            if "constraint_max" in infeas
            else _violation(infeas)
        )
        key = pd.DataFrame({"div": infeas["diverged"].astype(bool), "viol": viol})
        key["obj"] = infeas[objectives[0]].astype(float)
        least = infeas.loc[key.sort_values(["div", "viol", "obj"]).index[:N_LEAST_INFEASIBLE]]
    return ControllerReport(
        controller=c,
        counts=counts,
        trials=t,
        front=fr,
        hypervolume=math.nan,
        recommended=rec,
        rule=rule,
        paper=paper.iloc[0] if len(paper) else None,
        least_infeasible=least,
        binding=sorted(tally.items(), key=lambda kv: (-kv[1], kv[0])),
    )


def _enforced(controller: Controller, mode: str) -> tuple[str, ...] | None:
    try:
        from ..analysis.stability import constraint_names
    except ImportError:
        return None
    return tuple(constraint_names(controller, mode))


def _stability_rows(res: Results, reps: dict[str, ControllerReport]) -> list[StabilityRow]:
    rows = []
    for rep in reps.values():
        c = rep.controller
        enforced = _enforced(c, res.study.stability.constraint)
        for label, row in (("recommended", rep.recommended), ("paper gains", rep.paper)):
            if row is not None:
                m = {
                    k.removeprefix("margin_"): float(row[k])
                    for k in row.index
                    if k.startswith("margin_") and pd.notna(row[k])
                }
                rows.append(StabilityRow(c, label, m, "stored", enforced))
            elif label == "paper gains":
                rows.append(replace(_computed_paper_margins(res, c), enforced=enforced))
    return rows


def _computed_paper_margins(res: Results, c: Controller) -> StabilityRow:
    """Margins of the paper's gains (:mod:`ehstune.analysis.stability`) if tuning stored none."""
    try:
        from ..analysis.stability import PerturbationBounds, check_all

        bounds = PerturbationBounds.from_dict(res.meta["bounds"])
        checks = check_all(c, paper_gains(c, res.study.cross_term()), bounds)
        return StabilityRow(
            c, "paper gains", {k: float(v.margin) for k, v in checks.items()}, "computed"
        )
    except (ImportError, KeyError, TypeError, ValueError, AttributeError):
        return StabilityRow(c, "paper gains", {}, "unavailable")


def _read_extras(path: Path) -> tuple[dict[str, Any] | None, dict[str, pd.DataFrame]]:
    limit = None
    if (path / "limit.json").is_file():
        limit = json.loads((path / "limit.json").read_text(encoding="utf-8"))
    sens = {}
    for f in sorted(path.glob("sensitivity_*.csv")):
        df = pd.read_csv(f)
        if {"objective", "factor", "S1", "ST"} <= set(df.columns):
            sens[f.stem.removeprefix("sensitivity_")] = df
    return limit, sens


def build_report_data(path: str | Path, resimulate: bool = True) -> ReportData:
    """Load the results directory ``path`` and compute everything the report shows."""
    from .verdict import write_verdict

    res = load_results(path)
    st = res.study
    objectives = list(st.objectives.names)
    present = sorted(set(res.trials["controller"])) if len(res.trials) else []
    order: list[Controller] = [
        c for c in ("stabc", "bsmc") if c in set(st.study.controllers) | set(present)
    ]
    reps: dict[str, ControllerReport] = {c: _controller_report(res, c, objectives) for c in order}
    fronts = [r.front[objectives].to_numpy(float) for r in reps.values() if len(r.front)]
    norm = pareto.Normalisation.of(*fronts) if fronts else None
    if norm is not None:
        reps = {
            c: replace(r, hypervolume=pareto.hypervolume(r.front[objectives].to_numpy(float), norm))
            for c, r in reps.items()
        }
    dom: dict[tuple[str, str], float] = {}
    ratio = math.nan
    if {"stabc", "bsmc"} <= set(reps):
        fa, fb = (reps[k].front[objectives].to_numpy(float) for k in ("stabc", "bsmc"))
        dom = {
            ("stabc", "bsmc"): pareto.dominated_share(fa, fb),
            ("bsmc", "stabc"): pareto.dominated_share(fb, fa),
        }
        if {"rms_error_deg", "chattering"} <= set(objectives):
            cols = ["rms_error_deg", "chattering"]
            ratio = pareto.ratio_at_equal_x(
                reps["stabc"].front[cols].to_numpy(float), reps["bsmc"].front[cols].to_numpy(float)
            )
    notes = _notes(list(st.study.controllers), reps, res)
    recs: dict[str, Gains] = {
        r.controller: _gains_of(r.recommended, r.controller, st.cross_term())
        for r in reps.values()
        if r.recommended is not None
    }
    worst_metric = "rms_error_deg" if "rms_error_deg" in objectives else objectives[0]
    rows = {c: r.recommended for c, r in reps.items() if r.recommended is not None}
    resim = report_resim.resimulate(res, recs, rows, worst_metric) if recs and resimulate else None
    paired = []
    if resim is not None and {"stabc", "bsmc"} <= set(resim.metrics):
        paired = [
            pareto.paired_test(m, resim.metrics["stabc"][:, k], resim.metrics["bsmc"][:, k])
            for k, m in enumerate(METRIC_NAMES)
        ]
    limit, sens = _read_extras(res.path)
    data = ReportData(
        name=st.name,
        description=st.study.description,
        path=res.path,
        study=st,
        meta=res.meta,
        objectives=objectives,
        aggregate=st.objectives.aggregate,
        decision=st.report.decision,
        study_controllers=list(st.study.controllers),
        controllers=reps,
        scenarios=res.scenarios,
        normalisation=norm,
        dominance=dom,
        chatter_ratio=ratio,
        resim=resim,
        paired=paired,
        stability=_stability_rows(res, reps),
        bounds=dict(res.meta.get("bounds") or {}),
        limit=limit,
        sensitivity=sens,
        notes=notes,
    )
    return replace(data, verdict=write_verdict(data))


def _notes(
    study_controllers: list[str], reps: dict[str, ControllerReport], res: Results
) -> list[str]:
    """What is missing: controllers without trials, incomplete or running studies."""
    notes = []
    for c in ("stabc", "bsmc"):
        if c not in study_controllers:
            notes.append(f"{c.upper()} is not part of this study; no comparison with it.")
        elif c not in reps or reps[c].counts["trials"] == 0:
            notes.append(f"{c.upper()} has no stored trials yet.")
    for c, r in reps.items():
        k = r.counts
        if k["complete"] < k["target"] or k["running"]:
            notes.append(
                f"{c.upper()}: {k['complete']} of {k['target']} trials complete"
                + (f", {k['running']} running" if k["running"] else "")
                + " — the study is still running or was stopped; this report is provisional."
            )
    if "created_utc" in res.meta:
        notes.append(f"Results written {res.meta['created_utc']}.")
    return notes
