"""The decision section that opens a report: what to deploy, why, and how far to trust it.

The decision is the validated one (:mod:`ehstune.decide`, from ``decision.json``): headline,
gains, replicate agreement, margins, and the candidates with their tuning-set and validated
numbers side by side. The recommended point of each front under the ``[report]`` rule follows
as a description of the fronts; it decides only when no validated decision is available.
"""

from __future__ import annotations

import html
import math
from typing import TYPE_CHECKING

import numpy as np

from ..controllers import REGISTRY, get
from ..decide.reasons import or_list
from ..sim.governor import SEARCHABLE as GOV_SEARCHABLE
from ..sim.metrics import METRICS
from .blocks import Block, _h, _p, _table
from .data import ReportData
from .decision import Candidate
from .evidence import Decision
from .fmt import fmt, pct
from .robustness import WorstCase
from .style import label

if TYPE_CHECKING:
    from ..decide.choose import CandidateVerdict
    from ..decide.choose import Decision as DeployDecision

SIMULATION_ONLY = "no stability check: simulation only"


def _unit(m: str) -> str:
    return METRICS[m][0] if m in METRICS and METRICS[m][0] != "1" else ""


def _export(d: ReportData, c: Candidate) -> str:
    return (
        f"<code>ehstune export {html.escape(str(d.path))} --controller {c.controller} "
        f"--pick trial:{c.trial} --out export/{c.controller}</code>"
    )


def _headline(d: ReportData, dec: Decision) -> str:
    ch = dec.choice
    a = ch.chosen
    if a is None:
        return "<b>No deployable point.</b> " + (
            "No controller has a recommended point (no feasible trial)."
            if not dec.candidates
            else "Every recommended point fails the deployability limits below, and no "
            "front point below the saturation limit passes them either."
        )
    what = f"<b>{{}} {label(a.controller)}, trial {a.trial}</b>"
    if a.role == "alternative":
        rec = next(c for c in dec.candidates if c.controller == a.controller)
        what += (
            f" (not its recommended trial {rec.trial}, which is not deployable: "
            f"{html.escape('; '.join(rec.problems(dec.thresholds)))}; trial {a.trial} is the "
            f"deployable front point with the lowest {d.objectives[0]})"
        )
    else:
        what += f" (its recommended point, rule <code>{d.decision}</code>)"
    if len(ch.deployable) == 1:
        alone = (
            "the only controller with a recommended point"
            if len(dec.candidates) == 1
            else "the only deployable candidate"
        )
        return what.format("Deploy") + f": {alone}."
    if ch.clear:
        others = ", ".join(label(c.controller) for c in ch.deployable if c is not a)
        return what.format("Deploy") + f": clearly better than {others} (below)."
    return (
        "<b>No controller is clearly better</b> (reasons below). By the rule lowest "
        f"{d.objectives[0]} among the deployable points: {what.format('deploy')}."
    )


def _rejected(dec: Decision) -> list[str]:
    """Controllers left out as not deployable, with the numbers that show it."""
    out = []
    for c in dec.candidates:
        if c.controller not in dec.alternatives or dec.alternatives[c.controller] is not None:
            continue
        out.append(
            f"{c.name} (recommended) is not deployable: {'; '.join(c.problems(dec.thresholds))}; "
            f"no front point of {label(c.controller)} below the saturation limit passes the "
            "limits either."
        )
    return out


def _gains_table(a: Candidate) -> Block:
    units = get(a.controller).units if a.controller in REGISTRY else {}
    rows = [(n, f"{v:.6g}", html.escape(str(units.get(n, "?")))) for n, v in a.gains.items()]
    return _table(("gain", "value", "unit"), rows)


def _governor_table(dec: Decision, c: str) -> list[Block]:
    """The governor's parameters of ``c``'s chosen trial, when a governor runs (else nothing)."""
    gov = dec.governors.get(c)
    if gov is None or not gov.on:
        return []
    rows = [(n, f"{float(getattr(gov, n)):.6g}") for n in GOV_SEARCHABLE]
    return [
        _p(
            f'Reference governor (<code>[governor] kind = "{gov.kind}"</code>) in front of '
            "the law, with this trial's parameters (tuned ones from <code>[search.governor]</code>"
            "); the exported gains file carries them:"
        ),
        _table(("governor parameter", "value"), rows),
    ]


def _worst_cell(w: WorstCase | None) -> str:
    if w is None:
        return "not searched"
    if w.status in ("ok", "computed"):
        return fmt(w.value, _unit(w.objective))
    return f"{w.status}: {html.escape(w.note)}"


def _set_worst(c: Candidate) -> float:
    v = c.per_scenario
    return math.nan if v.size == 0 else float(np.max(np.where(np.isnan(v), np.inf, v)))


def _candidates_table(d: ReportData, dec: Decision) -> Block:
    thr = dec.thresholds
    shown = list(dec.candidates) + [a for a in dec.alternatives.values() if a is not None]
    obj = d.objectives[0]
    sat = () if "saturation" in d.objectives else ("saturated samples",)
    rows = []
    for c in shown:
        probs = c.problems(thr)
        rows.append(
            (
                label(c.controller),
                str(c.trial),
                c.role,
                *(fmt(float(c.objectives[m]), _unit(m)) for m in d.objectives),
                *((pct(c.saturation),) if sat else ()),
                fmt(c.rail_reversal_hz) + (f" ({c.measured_on})" if c.measured_on else ""),
                fmt(c.sign_change_hz),
                fmt(_set_worst(c), _unit(obj)),
                _worst_cell(dec.worst.get(c.controller)) if c in dec.choice.deployable else "—",
                "yes" if not probs else "<b>not deployable</b>: " + html.escape("; ".join(probs)),
            )
        )
    head = ("controller", "trial", "point", *d.objectives, *sat)
    head += ("rail-to-rail reversals/s", "sign changes of u/s", f"worst {obj} (set)")
    return _table((*head, f"worst {obj} (box search)", "deployable"), rows)


def _robustness(d: ReportData, dec: Decision, a: Candidate) -> list[Block]:
    obj = d.objectives[0]
    c = a.controller
    rows = [
        (
            f"worst {obj} over the study's {len(d.scenarios)} scenarios",
            fmt(dec.set_worst.get(c, math.nan), _unit(obj)),
        )
    ]
    w = dec.worst.get(c)
    cell = _worst_cell(w)
    if w is not None and w.status in ("ok", "computed"):
        cell += f" ({html.escape(w.source)}; {html.escape(w.note or 'worst_' + c + '.json')})"
    elif w is None or w.status != "failed":
        cell += f"; run <code>ehstune worst {html.escape(str(d.path))} --controller {c}"
        cell += f"{'' if a.role == 'recommended' else f' --trial {a.trial}'}</code>"
    rows.append((f"worst {obj} in the uncertainty box (differential evolution)", cell))
    t = dec.target
    if t is not None:
        rows.append(
            (
                f"share of the box with rms_error_deg ≤ {t.target_deg:g}°",
                f"{pct(t.share)} of {t.n} scrambled-Sobol scenarios over "
                f"{', '.join(t.factors)} (constant δ_f; 95 % Wilson interval "
                f"{pct(t.low)}–{pct(t.high)}; {t.diverged} diverged)",
            )
        )
    else:
        rows.append(("share of the box meeting a tracking target", "no [report] target_rms_deg"))
    return [_p(f"How robust {label(c)} trial {a.trial} is:"), _table(("measure", "value"), rows)]


def _certificates(d: ReportData, dec: Decision) -> Block:
    mode = d.study.stability.constraint
    items = []
    for c, k in dec.certificates.items():
        if not k.basis:
            items.append(f"{label(c)}: {SIMULATION_ONLY}.")
            continue
        what = "enforced checks" if k.enforced else f"certificate (constraint = '{mode}')"
        items.append(
            f"{label(c)}: {k.diverged} of the {k.passing} completed trials that pass their "
            f"{what} {' + '.join(k.basis)} diverged in simulation."
        )
    sim = d.study.simulation
    items.append(
        "The certificates are continuous-time Lyapunov arguments: they ignore the sampling at "
        f"Ts = {sim.sample_time:g} s and the ±{d.study.plant.u_max:g} V clip of the valve, so a "
        "passed check is not a tracking guarantee; only the simulations above are."
    )
    return Block("ul", items=tuple(items))


#: Candidates listed in the validated decision's table (all of them are in decision.json).
MAX_CANDIDATE_ROWS = 12
#: Margin names of :func:`ehstune.decide.margins.margins` → (what, unit).
MARGINS = {
    "delay_samples": ("extra loop delay", "samples"),
    "flow_gain_scale": ("valve flow-gain scale", "×"),
    "valve_bandwidth_hz": ("lowest valve bandwidth", "Hz"),
    "valve_damping": ("lowest valve damping", ""),
    "supply_drop_share": ("supply-pressure drop", "share"),
}


def _point(c: str | None, trial: int | None, rep: int | None, reps: int, comma: str = "") -> str:
    r = f", replicate {rep}" if reps > 1 else ""
    return f"{label(c or '?')}{comma} trial {trial}{r}"


def _v(x: float | None, m: str) -> str:
    return fmt(math.nan if x is None else float(x), _unit(m))


def _validated_headline(v: DeployDecision) -> str:
    if v.controller is None:
        why = v.reason.removeprefix("no deployable candidate: ").removeprefix("no candidate: ")
        return "<b>No deployable point.</b> " + html.escape(why[:1].upper() + why[1:]) + "."
    what = f"<b>Deploy {_point(v.controller, v.trial, v.replicate, v.replicates.count, ',')}</b>"
    m = v.minimise
    val = f"validated {v.statistic} {m} {_v(v.validated.get(m), m)}"
    once = (
        " <b>On this run only</b>: one replicate, so the seed spread is not measured."
        if v.replicates.count <= 1
        else ""
    )
    if v.verdict == "clear":
        return f"{what}: the lowest {val} among the deployable, non-dominated candidates.{once}"
    eq = ", ".join(_point(c, t, r, v.replicates.count) for c, t, r in v.equivalent)
    by = f"lowest validated {v.decided_by}" if v.decided_by != "order" else "controller order"
    bands = ["the tie band"]
    if float(v.requirements.get("resolution") or 0) > 0:
        bands.append("the resolution")
    if v.replicates.count > 1:
        bands.append("the replicate spread")
    return (
        f"{what} ({val}): <b>equivalent</b> to {html.escape(eq)} (inside {or_list(bands)}); chosen "
        f"among them by the {by}.{once}"
    )


def _replicates(v: DeployDecision) -> str:
    r = v.replicates
    m = v.minimise
    if r.count <= 1:
        return (
            "One replicate (a single sampler seed): how much the choice depends on the seed is "
            "not measured; tune with <code>--replicates R</code> to measure it."
        )
    wins = ", ".join(
        f"{k}: {label(w) if w else 'nothing'}" for k, w in zip(r.replicates, r.winners, strict=True)
    )
    every = "wins every replicate" if r.wins_every else "<b>does not win every replicate</b>"
    spread = (
        f"; its best validated {m} over the replicates spans {_v(r.spread[0], m)} – "
        f"{_v(r.spread[1], m)}"
        if r.spread is not None
        else ""
    )
    return (
        f"{r.count} replicates (independent sampler seeds); each replicate's own decision "
        f"deploys {wins}: {label(v.controller or '?')} {every}{spread}."
    )


def _margins_table(v: DeployDecision) -> list[Block]:
    if v.controller is None:
        return []
    if not v.margins:
        return [
            _p(
                "Margins: not computed (<code>--no-worst</code> or <code>--no-margins</code>, "
                "or no worst scenario)."
            )
        ]
    rows = []
    for k, val in v.margins.items():
        what, unit = MARGINS.get(k, (k, ""))
        if val is None:
            cell = "— (no valve dynamics, or the point fails on the scenario already)"
        elif unit == "share":
            cell = pct(float(val))
        else:
            cell = f"{float(val):.3g}{' ' + unit if unit else ''}"
        rows.append((html.escape(what), cell))
    return [
        _p(
            "Simulated margins on the worst validation scenario of "
            f"{html.escape(v.minimise)}: the largest change (bisection) before a requirement "
            "fails:"
        ),
        _table(("perturbation", "tolerated"), rows),
    ]


def _shown(v: DeployDecision) -> list[CandidateVerdict]:
    m = v.minimise
    chosen = (v.controller, v.trial, v.replicate)
    eq = set(v.equivalent)

    def key(c: CandidateVerdict) -> tuple[int, int, int, float]:
        val = c.validated.get(m, math.inf)
        return (
            c.key != chosen,
            c.key not in eq,
            (not c.deployable) * 2 + (c.dominated_by is not None),
            val if math.isfinite(val) else math.inf,
        )

    return sorted(v.candidates, key=key)[:MAX_CANDIDATE_ROWS]


def _status(c: CandidateVerdict, v: DeployDecision) -> str:
    n = v.replicates.count
    if c.key == (v.controller, v.trial, v.replicate):
        return "<b>deployed</b>"
    if c.violations:
        return "not deployable: " + html.escape("; ".join(x.text() for x in c.violations))
    if c.dominated_by is not None:
        return "dominated by " + html.escape(_point(*c.dominated_by, n))
    return "equivalent" if c.key in set(v.equivalent) else "deployable"


def _validated_table(d: ReportData, v: DeployDecision) -> Block:
    metrics = list(dict.fromkeys([*d.objectives, *(v.requirements.get("limits") or {})]))
    reps = v.replicates.count > 1
    rows = []
    for c in _shown(v):
        cells = [label(c.controller), str(c.trial), *((str(c.replicate),) if reps else ())]
        cells.append("front" if c.layer == 1 else "near front")
        for m in metrics:
            tun = c.tuning.get(m)
            cells.append(f"{_v(tun, m) if tun is not None else '—'} / {_v(c.validated.get(m), m)}")
        cells.append(_status(c, v))
        rows.append(tuple(cells))
    head = ["controller", "trial", *(["replicate"] if reps else []), "point"]
    head += [f"{m} (tuning / validated)" for m in metrics]
    return _table((*head, "decision"), rows)


def validated_blocks(d: ReportData, dec: Decision) -> list[Block]:
    """The validated decision's part of the section (``dec.validated`` must be set)."""
    v = dec.validated
    assert v is not None
    out = [_h("Decision"), _p(_validated_headline(v))]
    if v.controller is not None and v.gains:
        units = get(v.controller).units if v.controller in REGISTRY else {}
        rows = [(n, f"{x:.6g}", html.escape(str(units.get(n, "?")))) for n, x in v.gains.items()]
        out.append(_table(("gain", "value", "unit"), rows))
        if v.governor:
            gov = [(n, f"{float(x):.6g}") for n, x in v.governor.items()]
            out += [_p("Reference governor parameters of this trial:"),
                    _table(("governor parameter", "value"), gov)]  # fmt: skip
        out.append(
            _p(
                f"Export it with <code>ehstune export {html.escape(str(d.path))} --out "
                f"export/{v.controller}</code> (the decided point is the default)."
            )
        )
        if d.transfer is not None and v.controller in d.transfer.rows:
            out.append(
                _p(
                    "Transfer gap (section below): "
                    + html.escape(d.transfer.statement(v.controller))
                )
            )
    if v.controller is not None:
        out.append(_p("Why: " + html.escape(v.reason) + "."))
    lim = v.requirements.get("limits") or {}
    val = v.validation
    limits = ", ".join(f"{k} ≤ {x:g}" for k, x in lim.items())
    r = float(v.requirements.get("resolution") or 0)
    res = f", {fmt(r, _unit(v.minimise))} (the resolution)" if r > 0 else ""
    searched = (
        f"plus worst-case searches for the top {val.get('top', '?')} per controller"
        if val.get("searched", True)
        else "without worst-case searches: <code>--no-worst</code>"
    )
    out.append(
        _p(
            "Rule (<code>[requirements]</code>, docs/decision.md): every front point of every "
            "controller (and a few near-front points) is re-simulated on a validation set the "
            f"tuner never saw ({val.get('scenarios', '?')} box draws, {val.get('corners', 0)} "
            f"corners, seed {val.get('seed', '?')}, {searched}); a point is deployable when "
            "every limit "
            "holds on its validated "
            f"{html.escape(v.statistic)} ({html.escape(limits)}); "
            "a point dominated on validated numbers by another deployable point is never "
            f"deployed; the lowest validated {html.escape(v.minimise)} wins; points within "
            f"{pct(float(v.requirements.get('tie_tolerance') or 0))}{res} or the replicate "
            "spread of it are equivalent, and then the next objective without a limit decides."
        )
    )
    if val.get("untrackable"):
        out.append(
            _p(
                f"{val['untrackable']} validation scenarios are untrackable (flow ratio above "
                f"1: no admissible command tracks them) and are "
                f"{'left out of' if v.requirements.get('untrackable') == 'exclude' else 'kept in'}"
                " the validated numbers."
            )
        )
    out.append(_p(_replicates(v)))
    out += _margins_table(v)
    t = dec.target
    if t is not None and v.controller is not None:
        out.append(
            _p(
                f"Share of the box with rms_error_deg ≤ {t.target_deg:g}° for the deployed point: "
                f"{pct(t.share)} of {t.n} scrambled-Sobol scenarios over {', '.join(t.factors)} "
                f"(constant δ_f; 95 % Wilson interval {pct(t.low)}–{pct(t.high)}; "
                f"{t.diverged} diverged)."
            )
        )
    n_ok = sum(c.deployable for c in v.candidates)
    out.append(
        _p(
            f"Candidates ({len(v.candidates)}, {n_ok} deployable; the first "
            f"{min(MAX_CANDIDATE_ROWS, len(v.candidates))} below, all in decision.json), "
            "tuning-set aggregate / validated statistic side by side (the difference is the "
            "optimiser's optimism):"
        )
    )
    out.append(_validated_table(d, v))
    return out


def decision_blocks(d: ReportData, dec: Decision) -> list[Block]:
    """The decision section, first in the report."""
    if dec.validated is not None:
        out = validated_blocks(d, dec)
        out.append(
            _p(
                f"Recommended point of each front (rule <code>{d.decision}</code> on the "
                "tuning set's stored numbers, each front normalised over itself): a description "
                "of the fronts, not the decision."
            )
        )
        out.append(_candidates_table(d, dec))
        for c in sorted(dec.governors, key=list(d.controllers).index):
            gov = dec.governors[c]
            if gov is None or not gov.on:
                continue
            rows = [(n, f"{float(getattr(gov, n)):.6g}") for n in GOV_SEARCHABLE]
            out += [
                _p(f"Reference governor parameters of {label(c)}'s recommended point:"),
                _table(("governor parameter", "value"), rows),
            ]
        return [*out, _p("What the stability certificates cover:"), _certificates(d, dec)]
    ch = dec.choice
    thr = dec.thresholds
    out = [_h("Decision"), _p(_headline(d, dec))]
    if dec.validated_note:
        out.append(
            Block("note", items=(f"No validated decision: {html.escape(dec.validated_note)}; "
                                 "the rule below is the [report] rule on the tuning set.",))
        )  # fmt: skip
    a = ch.chosen
    if a is not None:
        out += [_gains_table(a), *_governor_table(dec, a.controller)]
        out.append(_p("Export it with " + _export(d, a) + "."))
        if d.transfer is not None and a.controller in d.transfer.rows:
            out.append(
                _p(
                    "Transfer gap (section below): "
                    + html.escape(d.transfer.statement(a.controller))
                )
            )
    why = [html.escape(r) for r in ch.reasons if a is not None]
    why += [html.escape(r) for r in _rejected(dec)]
    why += [f"Trade-off: {html.escape(t)}." for t in ch.tradeoffs]
    if why:
        out += [_p("Why:"), Block("ul", items=tuple(why))]
    out.append(
        _p(
            "Deployability limits (<code>[report]</code>): saturated on fewer than "
            f"{pct(thr.max_saturation)} of samples (the study's aggregate over its scenarios) "
            f"and at most {fmt(thr.max_rail_reversal_hz)} rail-to-rail reversals per second "
            "(|Δu| ≥ 1.8·u_max between two samples, full rate, on the scenario where the point "
            f"saturates most); objectives within {pct(thr.tie_tolerance)} count as equal."
        )
    )
    out.append(_candidates_table(d, dec))
    if a is not None:
        out += _robustness(d, dec, a)
    out += [_p("What the stability certificates cover:"), _certificates(d, dec)]
    return out
