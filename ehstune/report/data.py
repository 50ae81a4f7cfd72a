"""The data behind a study report: each controller's trials, front and recommended point.

:func:`load_report_data` reads a results directory (see :mod:`ehstune.tune.results`) and returns
a frozen :class:`ReportData`. It reads only what the tuning step stored, plus the re-simulations
of the recommended points it runs itself (per-scenario metrics for the paired comparison and
traces for the time-domain figures, in :mod:`ehstune.report.resim`). The report's modules import
one way: data → statistics (the numbers that compare controllers) → verdict → build (the
assembled :class:`~ehstune.report.build.Report`) → blocks, appendix, figures → render.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import pandas as pd
from pydantic import ValidationError

from ..controllers import REGISTRY, Gains, all_gain_columns, get
from ..sim.scenarios import ScenarioSet
from ..study import Study
from ..tune import pareto, resultsfiles
from ..tune.results import BASELINE_STATE, EVALUATED_STATES, Results, load_results
from . import resim as report_resim
from .resim import Resimulation
from .style import label, report_order
from .transfer import TransferGap, transfer_gap

#: How many least-infeasible trials are shown when a controller has no feasible one.
N_LEAST_INFEASIBLE = 5


@dataclass(frozen=True)
class ControllerReport:
    """One controller's trials, front and recommended point.

    ``counts`` has keys trials, complete, feasible, diverged, running, failed, target.
    ``binding`` lists (constraint, number of completed infeasible trials that violate it),
    most frequent first; "diverged" counts divergence.
    """

    controller: str
    counts: dict[str, int]
    trials: pd.DataFrame
    front: pd.DataFrame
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
    """Everything a report reads or simulates; frames in the units of the metric names.

    ``controllers`` holds every controller of the study or of the stored trials, in the
    report's order (:func:`~ehstune.report.style.report_order`).
    """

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
    resim: Resimulation | None
    stability: list[StabilityRow]
    bounds: dict[str, Any]
    limit: dict[str, Any] | None
    sensitivity: dict[str, pd.DataFrame]
    notes: list[str]
    transfer: TransferGap | None = None  # the study has deployment effects (SPEC §10)
    #: damaged optional files (``limit.json``, ``sensitivity_<controller>.csv``): name → why
    unreadable: dict[str, str] = field(default_factory=dict)

    def unreadable_text(self, name: str) -> str | None:
        """ "unreadable: FILE: why" for the damaged optional file ``name``, else None."""
        why = self.unreadable.get(name)
        return None if why is None else f"unreadable: {name}: {why}"


def gain_columns(row: pd.Series) -> list[str]:
    """The gain columns of a stored trial row that hold a value (derived gains included)."""
    return [n for n in all_gain_columns() if n in row.index and pd.notna(row[n])]


def _gains_of(row: pd.Series, controller: str, options: Mapping[str, str]) -> Gains | None:
    """The gains of a stored row, or None when this installation has no such controller."""
    if controller not in REGISTRY:
        return None
    spec = get(controller)
    vals = {n: float(row[n]) for n in spec.gain_names if n in row and pd.notna(row[n])}
    try:
        return spec.make_gains(vals, options)
    except (ValidationError, ValueError):
        return None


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


def _controller_report(res: Results, c: str, objectives: list[str]) -> ControllerReport:
    rows = res.controller_trials(c)
    t = rows[rows["state"] != BASELINE_STATE] if len(rows) else rows  # the optuna trials
    # The paper baseline row; results of older versions flag a COMPLETE trial instead.
    paper = rows[rows["is_paper"].astype(bool) & rows["state"].isin([BASELINE_STATE, "COMPLETE"])]
    paper = paper.sort_values("state", key=lambda s: s != BASELINE_STATE, kind="stable")
    done = t[t["state"].isin(EVALUATED_STATES)] if len(t) else t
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
        recommended=rec,
        rule=rule,
        paper=paper.iloc[0] if len(paper) else None,
        least_infeasible=least,
        binding=sorted(tally.items(), key=lambda kv: (-kv[1], kv[0])),
    )


def _enforced(controller: str, mode: str) -> tuple[str, ...] | None:
    if controller not in REGISTRY:
        return None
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
        for kind, row in (("recommended", rep.recommended), ("paper gains", rep.paper)):
            if row is not None:
                m = {
                    k.removeprefix("margin_"): float(row[k])
                    for k in row.index
                    if k.startswith("margin_") and pd.notna(row[k])
                }
                rows.append(StabilityRow(c, kind, m, "stored", enforced))
            elif kind == "paper gains" and c in REGISTRY and get(c).paper is not None:
                rows.append(replace(_computed_paper_margins(res, c), enforced=enforced))
    return rows


def _computed_paper_margins(res: Results, c: str) -> StabilityRow:
    """Margins of the paper's gains (:mod:`ehstune.analysis.stability`) if tuning stored none."""
    try:
        from ..analysis.stability import PerturbationBounds, check_all

        bounds = PerturbationBounds.from_dict(res.meta["bounds"])
        checks = check_all(c, get(c).paper_gains(res.study.options(c)), bounds)
        return StabilityRow(
            c, "paper gains", {k: float(v.margin) for k, v in checks.items()}, "computed"
        )
    except (ImportError, KeyError, TypeError, ValueError, AttributeError):
        return StabilityRow(c, "paper gains", {}, "unavailable")


def _read_extras(
    path: Path,
) -> tuple[dict[str, Any] | None, dict[str, pd.DataFrame], dict[str, str]]:
    """``limit.json`` and the ``sensitivity_<controller>.csv`` tables, and for each damaged one
    file name → why (:class:`~ehstune.tune.resultsfiles.UnreadableFile`)."""
    unreadable: dict[str, str] = {}
    limit = None
    try:
        limit = resultsfiles.read_limit(path)
    except resultsfiles.UnreadableFile as err:
        unreadable[err.file] = err.why
    sens = {}
    for c in resultsfiles.sensitivity_controllers(path):
        try:
            df = resultsfiles.read_sensitivity(path, c)
        except resultsfiles.UnreadableFile as err:
            unreadable[err.file] = err.why
            continue
        if df is not None:
            sens[c] = df
    return limit, sens, unreadable


def load_report_data(path: str | Path, resimulate: bool = True) -> ReportData:
    """Load the results directory ``path``: fronts, recommended points, their re-simulation."""
    res = load_results(path)
    st = res.study
    objectives = list(st.objectives.names)
    present = sorted(set(res.trials["controller"])) if len(res.trials) else []
    order = report_order([*st.study.controllers, *present])
    reps = {c: _controller_report(res, c, objectives) for c in order}
    rows = {c: r.recommended for c, r in reps.items() if r.recommended is not None}
    recs: dict[str, Gains] = {}
    for c, row in rows.items() if resimulate else ():
        g = _gains_of(row, c, st.options(c))
        if g is not None:
            recs[c] = g
    notes = _notes(list(st.study.controllers), reps, res)
    if resimulate:
        skipped = [label(c) for c in rows if c not in recs]
        if skipped:
            notes.append(
                f"{', '.join(skipped)}: not re-simulated (no control law of that name in this "
                "installation); compared on the stored trials only."
            )
    worst_metric = "rms_error_deg" if "rms_error_deg" in objectives else objectives[0]
    resim = (
        report_resim.resimulate(res, recs, {c: rows[c] for c in recs}, worst_metric)
        if recs
        else None
    )
    gap = transfer_gap(res, list(recs)) if recs and st.has_effects else None
    limit, sens, unreadable = _read_extras(res.path)
    return ReportData(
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
        resim=resim,
        stability=_stability_rows(res, reps),
        bounds=dict(res.meta.get("bounds") or {}),
        limit=limit,
        sensitivity=sens,
        notes=notes,
        transfer=gap,
        unreadable=unreadable,
    )


def _notes(
    study_controllers: list[str], reps: dict[str, ControllerReport], res: Results
) -> list[str]:
    """What is missing: controllers without trials, incomplete or running studies."""
    notes = []
    # with a single controller, name the registered ones it could have been compared with
    absent = (
        [label(c) for c in report_order(REGISTRY.names()) if c not in reps] if len(reps) < 2 else []
    )
    if len(absent) == 1:
        notes.append(f"{absent[0]} is not part of this study; no comparison with it.")
    elif absent:
        notes.append(f"{', '.join(absent)} are not part of this study; no comparison with them.")
    for c in report_order(study_controllers):
        if reps[c].counts["trials"] == 0:
            notes.append(f"{label(c)} has no stored trials yet.")
    for c, r in reps.items():
        k = r.counts
        if k["complete"] < k["target"] or k["running"]:
            notes.append(
                f"{label(c)}: {k['complete']} of {k['target']} trials complete"
                + (f", {k['running']} running" if k["running"] else "")
                + " — the study is still running or was stopped; this report is provisional."
            )
    if "created_utc" in res.meta:
        notes.append(f"Results written {res.meta['created_utc']}.")
    return notes
