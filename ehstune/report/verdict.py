"""The verdict of a report: short sentences, each built from the numbers it states.

Nothing here is a fixed claim: every comparative word ("lower", "better", "holds") is chosen
by comparing the numbers printed in the same sentence.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from ..sim.metrics import METRIC_NAMES, METRICS

if TYPE_CHECKING:
    from ..tune.pareto import PairedTest
    from .data import ReportData

#: Tracking tolerance the paper's figures suggest [deg] (SPEC §9).
TRACKING_TOL_DEG = 0.05
#: Smallest number of paired scenarios for which a two-sided signed-rank p can fall below 0.05.
MIN_WILCOXON_N = 6


def fmt(x: float, unit: str = "") -> str:
    """Three significant digits; "—" for NaN, "∞" for +inf; unit appended when given."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    if math.isinf(x):
        return "∞" if x > 0 else "−∞"
    s = f"{x:.3g}"
    if unit in ("deg", "°"):
        return f"{s}°"
    return f"{s} {unit}" if unit and unit != "1" else s


def times(k: float) -> str:
    """A factor ≥ 1 as "7.3×" (two significant digits) or "140×" (integer from 10 on)."""
    return f"{k:.0f}×" if k >= 10 else f"{k:.2g}×"


def pct(share: float) -> str:
    return "—" if math.isnan(share) else f"{100.0 * share:.0f} %"


def fmt_p(p: float) -> str:
    if math.isnan(p):
        return "p undefined"
    return "p < 0.001" if p < 0.001 else f"p = {p:.2g}"


def label(c: str) -> str:
    """The report label of controller ``c`` (its spec's ``label``; the name upper-cased if
    the controller is not registered in this process)."""
    from ..controllers import REGISTRY

    return REGISTRY.get(c).label if c in REGISTRY else c.upper()


def colour(c: str) -> str:
    """The report colour of controller ``c`` (its spec's ``color``; grey if unregistered)."""
    from ..controllers import REGISTRY

    return REGISTRY.get(c).color if c in REGISTRY else "#555555"


_name = label


def _fronts(d: ReportData) -> list[str]:
    reps = d.controllers
    ok = [c for c, r in reps.items() if r.counts["feasible"] > 0]
    binding = [
        f"{_name(c)}: the binding constraint is '{r.binding[0][0]}', violated in "
        f"{r.binding[0][1]} of {r.counts['complete']} completed trials."
        for c, r in reps.items()
        if r.counts["feasible"] == 0 and r.binding
    ]
    if not ok:
        return [
            "Neither controller has a feasible trial, so no gains can be recommended.",
            *binding,
        ]
    pair = d.pair()
    if len(ok) == 1 or pair is None:
        c = ok[0]
        others = [k for k in reps if k != c]
        if not others:
            tail = "no other controller is part of this study, so there is no comparison."
        else:
            tried = [k for k in others if reps[k].counts["trials"] > 0]
            why = "has no feasible trial" if tried else "has no trials in this study"
            tail = f"{_name(others[0])} {why}, so there is no comparison."
        return [
            f"Only {_name(c)} has feasible trials ({reps[c].counts['feasible']} of "
            f"{reps[c].counts['complete']}); {tail}",
            *binding,
        ]
    a, b = pair
    na, nb = _name(a), _name(b)
    a_of_b = d.dominance[(a, b)]
    b_of_a = d.dominance[(b, a)]
    ha, hb = reps[a].hypervolume, reps[b].hypervolume
    nums = (
        f"{na}'s front dominates {pct(a_of_b)} of {nb}'s and {nb}'s dominates {pct(b_of_a)} of "
        f"{na}'s; hypervolume {fmt(ha)} ({na}) vs {fmt(hb)} ({nb}), common normalisation"
    )
    if a_of_b > b_of_a and ha > hb:
        return [f"{na}'s front is better on both indicators: {nums}."]
    if b_of_a > a_of_b and hb > ha:
        return [f"{nb}'s front is better on both indicators: {nums}."]
    return [f"Neither front is better on both indicators: {nums}."]


def _ratio(d: ReportData) -> list[str]:
    r = d.chatter_ratio
    pair = d.pair()
    if math.isnan(r) or pair is None:
        return []
    na, nb = _name(pair[0]), _name(pair[1])
    if abs(math.log(r)) < math.log(1.05):
        return [
            "At equal RMS error both fronts reach about the same chattering energy "
            f"(ratio {nb}/{na} {r:.2f})."
        ]
    lo, hi, k = (na, nb, r) if r > 1 else (nb, na, 1.0 / r)
    return [
        f"At equal RMS error {lo}'s chattering energy is {times(k)} lower than {hi}'s "
        "(geometric mean over the RMS range both fronts reach)."
    ]


def paired_sentence(t: PairedTest, pair: tuple[str, str]) -> str:
    """One sentence for the paired comparison of the recommended points of ``pair`` (x, y)."""
    unit = METRICS[t.metric][0]
    if t.n == 0:
        return f"{t.metric}: no scenario where both recommended points stayed finite."
    na, nb = _name(pair[0]), _name(pair[1])
    s = (
        f"{t.metric}: {na} lower in {t.wins}, higher in {t.losses}, equal in {t.ties} of "
        f"{t.n} scenarios (median {na} − {nb} {fmt(t.median_diff, unit)}"
    )
    if not math.isnan(t.median_ratio):
        s += f", median ratio {t.median_ratio:.3g}"
    s += f"; Wilcoxon {fmt_p(t.p_value)}"
    if t.n < MIN_WILCOXON_N:
        s += f"; with {t.n} scenarios the test cannot reach p < 0.05"
    elif not t.p_value < 0.05:
        s += "; not significant at the 5 % level"
    if t.n_excluded:
        s += f"; {t.n_excluded} scenarios excluded as non-finite"
    return s + ")."


def _paired(d: ReportData) -> list[str]:
    by = {t.metric: t for t in d.paired}
    pair = d.pair()
    if pair is None:
        return []
    return [paired_sentence(by[m], pair) for m in d.objectives if m in by]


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
    if case is not None:
        above = [c for c, m in case.metrics.items() if not m["max_error_deg"] <= TRACKING_TOL_DEG]
        vals = ", ".join(
            f"{_name(c)} {fmt(m['max_error_deg'], 'deg')}" for c, m in case.metrics.items()
        )
        if len(above) == len(case.metrics):
            verdict = f"no recommended point stays within {TRACKING_TOL_DEG}°"
        elif above:
            verdict = f"only {', '.join(_name(c) for c in case.metrics if c not in above)} stays "
            verdict += f"within {TRACKING_TOL_DEG}°"
        else:
            verdict = f"every recommended point stays within {TRACKING_TOL_DEG}°"
        out.append(f"On the paper's case the max |error| is {vals}: {verdict}.")
    return out


def _same_scenario(a: dict[str, object], b: dict[str, object]) -> bool:
    keys = ("leakage_scale", "friction", "delta_f_before", "delta_f_after")
    if not all(
        isinstance(a.get(k), int | float) and isinstance(b.get(k), int | float) for k in keys
    ):
        return False
    sa, sb = a.get("switch_time"), b.get("switch_time")
    return all(math.isclose(float(a[k]), float(b[k]), abs_tol=1e-12) for k in keys) and (  # type: ignore[arg-type]
        (sa is None and sb is None)
        or (isinstance(sa, int | float) and isinstance(sb, int | float) and math.isclose(sa, sb))
    )


def limit_value(d: ReportData) -> float:
    """The limit's RMS error [deg] from ``limit.json`` (NaN when absent or not finite)."""
    x = (d.limit or {}).get("rms_error_deg")
    return float(x) if isinstance(x, int | float) and not isinstance(x, bool) else math.nan


def limit_comparison(d: ReportData) -> tuple[str, dict[str, float]]:
    """Where the physical limit applies and each recommended point's RMS error [deg] there.

    The scenario of ``limit.json`` is found by ``scenario_index`` (an index into the study's
    set), else by its ``scenario`` record (a scenario of the set, or the paper's case traced for
    the report), else ``scenario`` as an index or "paper". Empty when the limit's window ends
    before the run does (different windows are not comparable) or no match is found.
    """
    lim = d.limit or {}
    if d.resim is None or not lim:
        return "", {}
    window = lim.get("window")
    if isinstance(window, list) and len(window) == 2:
        if float(window[1]) < d.study.simulation.duration - 1e-6:
            return "", {}
    rs = d.resim
    j = METRIC_NAMES.index("rms_error_deg")
    case = next((k for k in rs.cases if k.key == "paper_case"), None)
    idx = lim.get("scenario_index")
    rec = lim.get("scenario")
    if not isinstance(idx, int) and isinstance(rec, dict):
        same = [i for i in range(len(d.scenarios)) if _same_scenario(rec, d.scenarios.record(i))]
        idx = same[0] if same else None
        if idx is None and case is not None and _same_scenario(rec, case.scenario):
            idx = "paper"
    if idx is None and isinstance(rec, int | str):
        idx = rec
    if isinstance(idx, int) and not isinstance(idx, bool) and 0 <= idx < len(d.scenarios):
        return f"scenario {idx}", {c: float(m[idx, j]) for c, m in rs.metrics.items()}
    if idx in ("paper", "paper_case") and case is not None:
        return "the paper's case", {c: m["rms_error_deg"] for c, m in case.metrics.items()}
    return "", {}


def _limit(d: ReportData) -> list[str]:
    lim = d.limit
    if not lim:
        return []
    x = limit_value(d)
    if math.isnan(x):
        return [f"Physical limit: no finite value (solver status {lim.get('status', '?')})."]
    s = f"Physical limit ({lim.get('status', '?')}): best reachable RMS error {fmt(x, 'deg')}"
    where, got = limit_comparison(d)
    if got and x > 0:
        parts = [f"{_name(c)} {v / x:.3g}× the limit" for c, v in got.items()]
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


def write_verdict(d: ReportData) -> list[str]:
    """The verdict sentences of ``d``, in reading order."""
    return [
        *_fronts(d),
        *_ratio(d),
        *_paired(d),
        *_tracking(d),
        *_limit(d),
        *_stability(d),
        *_paper_gains(d),
    ]
