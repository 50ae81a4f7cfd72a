"""The decision section that opens a report: what to deploy, why, and how far to trust it."""

from __future__ import annotations

import html
import math

import numpy as np

from ..controllers import REGISTRY, get
from ..sim.governor import SEARCHABLE as GOV_SEARCHABLE
from ..sim.metrics import METRICS
from .blocks import Block, _h, _p, _table
from .data import ReportData
from .decision import Candidate
from .evidence import Decision
from .fmt import fmt, pct
from .robustness import WorstCase
from .style import label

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


def decision_blocks(d: ReportData, dec: Decision) -> list[Block]:
    """The decision section, first in the report."""
    ch = dec.choice
    thr = dec.thresholds
    out = [_h("Decision"), _p(_headline(d, dec))]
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
