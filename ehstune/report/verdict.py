"""The verdict of a report: short sentences, each built from the numbers it states.

Nothing here is a fixed claim: every comparative word ("lower", "better", "holds") is chosen
by comparing the numbers printed in the same sentence.
"""

from __future__ import annotations

import math

from ..sim.metrics import METRIC_NAMES, METRICS
from ..tune.pareto import PairedTest
from .data import ReportData
from .fmt import fmt, fmt_p, pct, times
from .limits import limit_comparison, limit_value, limit_valve
from .phases import TRACKING_TOL_DEG, claim_sentence, phase_report
from .statistics import MIN_PAIRED_SCENARIOS, Comparison, Pair, paired_unavailable
from .style import label as _name

__all__ = [
    "TRACKING_TOL_DEG", "fmt", "fmt_p", "paired_sentence", "pct", "times", "write_verdict",
]  # fmt: skip

#: Smallest number of paired scenarios for which a two-sided signed-rank p can fall below 0.05.
MIN_WILCOXON_N = MIN_PAIRED_SCENARIOS


def _join(names: list[str]) -> str:
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def _two_fronts(s: Comparison, a: str, b: str) -> str:
    """The sentence of the earlier two-controller report, for a (first) and b."""
    la, lb = _name(a), _name(b)
    a_of_b, b_of_a = s.share(a, b), s.share(b, a)
    ha, hb = float(s.hypervolume[a]), float(s.hypervolume[b])
    nums = (
        f"{la}'s front dominates {pct(a_of_b)} of {lb}'s and {lb}'s dominates {pct(b_of_a)} of "
        f"{la}'s; hypervolume {fmt(ha)} ({la}) vs {fmt(hb)} ({lb}), common normalisation"
    )
    if s.better_on_both(a, b):
        return f"{la}'s front is better on both indicators: {nums}."
    if s.better_on_both(b, a):
        return f"{lb}'s front is better on both indicators: {nums}."
    return f"Neither front is better on both indicators: {nums}."


def _many_fronts(s: Comparison, ok: list[str]) -> str:
    """One sentence over three or more feasible fronts."""
    hv = "; ".join(f"{_name(c)} {fmt(float(s.hypervolume[c]))}" for c in ok)
    top = [c for c in ok if all(s.better_on_both(c, j) for j in ok if j != c)]
    if top:
        return (
            f"{_name(top[0])}'s front is better on both indicators than each other front: it "
            "dominates a larger share of each other front than that front dominates of it, and "
            f"has the largest hypervolume ({hv}; common normalisation). Dominance matrix below."
        )
    first = max(ok, key=lambda c: float(s.hypervolume[c]))
    return (
        f"No front is better on both indicators than every other front; the largest "
        f"hypervolume is {_name(first)}'s ({hv}; common normalisation). Dominance matrix below."
    )


def _fronts(d: ReportData, s: Comparison) -> list[str]:
    reps = d.controllers
    ok = [c for c, r in reps.items() if r.counts["feasible"] > 0]
    binding = [
        f"{_name(c)}: the binding constraint is '{r.binding[0][0]}', violated in "
        f"{r.binding[0][1]} of {r.counts['complete']} completed trials."
        for c, r in reps.items()
        if r.counts["feasible"] == 0 and r.binding
    ]
    if not ok:
        who = "Neither controller has" if len(reps) <= 2 else "No controller has"
        return [f"{who} a feasible trial, so no gains can be recommended.", *binding]
    with_front = [c for c in ok if reps[c].recommended is not None]
    if len(with_front) <= 1:
        c = (with_front or ok)[0]
        others = [
            f"{_name(k)} has no feasible trial"
            if reps[k].counts["trials"] > 0
            else f"{_name(k)} has no trials in this study"
            for k in reps
            if k != c
        ]
        why = "; ".join(others) if others else "no other controller has trials in this study"
        return [
            f"Only {_name(c)} has feasible trials ({reps[c].counts['feasible']} of "
            f"{reps[c].counts['complete']}); {why}, so there is no comparison.",
            *binding,
        ]
    out = [_two_fronts(s, *with_front) if len(with_front) == 2 else _many_fronts(s, with_front)]
    left = [_name(c) for c in reps if c not in with_front]
    if left:
        out.append(f"{_join(left)}: no feasible trial, so not in the comparison.")
    return [*out, *binding]


def _ratio(s: Comparison) -> list[str]:
    out = []
    for (x, y), r in s.chatter_ratio.items():
        if math.isnan(r):
            continue
        lx, ly = _name(x), _name(y)
        if abs(math.log(r)) < math.log(1.05):
            out.append(
                f"At equal RMS error {'both fronts' if len(s.pairs) == 1 else f'{lx} and {ly}'} "
                f"reach about the same chattering energy (ratio {ly}/{lx} {r:.2f})."
            )
            continue
        lo, hi, k = (lx, ly, r) if r > 1 else (ly, lx, 1.0 / r)
        out.append(
            f"At equal RMS error {lo}'s chattering energy is {times(k)} lower than {hi}'s "
            "(geometric mean over the RMS range both fronts reach)."
        )
    return out


def paired_sentence(t: PairedTest, pair: Pair) -> str:
    """One sentence for the paired comparison of the recommended points of x and y."""
    lx, ly = (_name(c) for c in pair)
    unit = METRICS[t.metric][0]
    if t.n == 0:
        return f"{t.metric}: no scenario where both recommended points stayed finite."
    s = (
        f"{t.metric}: {lx} lower in {t.wins}, higher in {t.losses}, equal in {t.ties} of "
        f"{t.n} scenarios (median {lx} − {ly} {fmt(t.median_diff, unit)}"
    )
    if not math.isnan(t.median_ratio):
        s += f", median ratio {t.median_ratio:.3g}"
    if t.n < MIN_WILCOXON_N:
        s += f"; {paired_unavailable(t.n + t.n_excluded, t.n)}"
    else:
        s += f"; Wilcoxon {fmt_p(t.p_value)}"
    if t.n >= MIN_WILCOXON_N and not t.p_value < 0.05:
        s += "; not significant at the 5 % level"
    if t.n_excluded:
        s += f"; {t.n_excluded} scenarios excluded as non-finite"
    return s + ")."


def _paired(d: ReportData, s: Comparison) -> list[str]:
    out = []
    if len(s.pairs) > 1 and s.best is not None:
        out.append(
            f"Best recommended point: {_name(s.best)} ({s.best_rule}); each other controller "
            "is compared with it on every scenario."
        )
    if s.paired_note and s.pairs:
        out.append(f"No paired comparison of the recommended points: {s.paired_note}.")
    for pair, tests in s.paired.items():
        by = {t.metric: t for t in tests}
        out += [paired_sentence(by[m], pair) for m in d.objectives if m in by]
    return out


def _scenario_text(rec: dict[str, object]) -> str:
    sw = rec["switch_time"]
    df = (
        f"δ_f {rec['delta_f_before']:+.2f}"
        if sw is None
        else f"δ_f {rec['delta_f_before']:+.2f}→{rec['delta_f_after']:+.2f} at {sw:g} s"
    )
    return f"κ_L {rec['leakage_scale']:.2f}, F_c {rec['friction']:.1f} rad/s², {df}"


def _tracking(d: ReportData) -> list[str]:
    if d.resim is None:
        return []
    rs = d.resim
    j = METRIC_NAMES.index(rs.worst_metric)
    out = []
    for c, i in rs.worst.items():
        v = float(rs.metrics[c][i, j])
        out.append(
            f"Recommended {_name(c)}: worst {rs.worst_metric} {fmt(v, METRICS[rs.worst_metric][0])}"
            f" on scenario {i} ({_scenario_text(d.scenarios.record(i))})."
        )
    case = next((k for k in rs.cases if k.key == "paper_case"), None)
    pr = phase_report(d)
    if case is not None and pr is not None:
        whole = {c: m["max_error_deg"] for c, m in case.metrics.items()}
        s = claim_sentence(pr, whole)
        out += [s] if s else []
    return out


def _limit(d: ReportData) -> list[str]:
    lim = d.limit
    if not lim:
        bad = d.unreadable_text("limit.json")
        return [f"Physical limit: {bad}."] if bad else []
    x = limit_value(d)
    if math.isnan(x):
        return [f"Physical limit: no finite value (solver status {lim.get('status', '?')})."]
    s = f"Physical limit ({lim.get('status', '?')}; {limit_valve(d)}): best reachable RMS error "
    s += fmt(x, "deg")
    where, got = limit_comparison(d)
    if got and x > 0:
        off = limit_comparison(d, ungoverned=True)[1]
        parts = [
            f"{_name(c)} {v / x:.3g}× the limit"
            + (f" ({off[c] / x:.3g}× with its reference governor off)" if c in off else "")
            for c, v in got.items()
        ]
        s += f"; recommended on {where}: " + ", ".join(parts)
    else:
        s += " (no recommended point was simulated on the same scenario and window)"
    return [s + "."]


def _paper_gains(d: ReportData) -> list[str]:
    out = []
    for c, r in d.controllers.items():
        p = r.paper
        if p is None:
            continue
        feas = "feasible" if bool(p["feasible"]) else f"infeasible ({p['reason'] or 'no reason'})"
        out.append(
            f"The paper's {_name(c)} gains: peak command {fmt(float(p['peak_command_V']), 'V')}, "
            f"saturated {pct(float(p['saturation']))} of samples, RMS error "
            f"{fmt(float(p['rms_error_deg']), 'deg')} ({d.aggregate} over scenarios); {feas}."
        )
    return out


def _stability(d: ReportData) -> list[str]:
    out = []
    for row in d.stability:
        if row.label != "recommended" or not row.margins:
            continue
        held = [k for k, v in row.margins.items() if v > 0]
        failed = [k for k, v in row.margins.items() if not v > 0]
        s = f"Recommended {_name(row.controller)}: "
        s += ("checks that hold: " + ", ".join(held)) if held else "no stability check holds"
        if failed:
            s += "; checks that fail: " + ", ".join(
                k + ("" if row.enforced is None or k in row.enforced else " (not enforced)")
                for k in failed
            )
        out.append(s + ".")
    return out


def write_verdict(d: ReportData, s: Comparison) -> list[str]:
    """The verdict sentences of ``d`` and its comparison ``s``, in reading order."""
    return [
        *_fronts(d, s),
        *_ratio(s),
        *_paired(d, s),
        *_tracking(d),
        *_limit(d),
        *_stability(d),
        *_paper_gains(d),
    ]
