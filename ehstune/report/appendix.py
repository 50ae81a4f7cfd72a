"""The closing sections of a report: stability (bounds and margins), physical limit, sensitivity."""

from __future__ import annotations

import html
import math

from ..analysis.limit import LIMIT_FILE
from .blocks import Block, _flat, _h, _p, _table, _value
from .data import ReportData, StabilityRow
from .fmt import fmt
from .limits import limit_comparison, limit_value, limit_valve
from .style import label

BOUND_KEYS = ("delta0", "delta1", "delta2", "D2")


def _bounds(b: dict[str, object]) -> list[Block]:
    """The stored perturbation bounds (SPEC §6) as a table, plus their excluded events."""
    if not b:
        return [_p("No perturbation bounds were stored with the results.")]

    def sub(key: str, name: str) -> str:
        v = b.get(key)
        return _value(v.get(name, "")) if isinstance(v, dict) else ""

    rows = [
        (k, _value(b[k]), sub("units", k), sub("origin", k), sub("estimated", k))
        for k in BOUND_KEYS
        if k in b
    ]
    out = [
        _p("Perturbation bounds used by the stability checks:"),
        _table(("bound", "value", "unit", "origin", "estimate before safety factor"), rows),
    ]
    extra = [
        f"{html.escape(k)} = {_value(v)}"
        for k, v in b.items()
        if k not in BOUND_KEYS and isinstance(v, int | float | str) and not isinstance(v, bool)
    ]
    events = b.get("events")
    if isinstance(events, list) and events:
        extra.append(
            "events excluded from δ2: "
            + "; ".join(
                html.escape(
                    f"{e.get('kind', '?')} in scenario {e.get('scenario', '?')} at "
                    f"{fmt(float(e.get('time_s', math.nan)), 's')} (jump "
                    f"{fmt(float(e.get('jump_rad_s3', math.nan)), 'rad/s³')}, "
                    f"{e.get('count', 1)}×)"
                )
                for e in events
                if isinstance(e, dict)
            )
        )
    if extra:
        out.append(_p("; ".join(extra) + "."))
    return out


def stability_blocks(d: ReportData) -> list[Block]:
    out = [_h("Stability"), *_bounds(d.bounds)]
    checks = sorted({k for r in d.stability for k in r.margins})

    def cell(r: StabilityRow, k: str) -> str:
        if k not in r.margins:
            return "n/a"
        mark = " ✓" if r.margins[k] > 0 else " ✗"
        return fmt(r.margins[k]) + mark + (" (enforced)" if k in (r.enforced or ()) else "")

    rows = [
        (label(r.controller), r.label, r.source, *(cell(r, k) for k in checks)) for r in d.stability
    ]
    if rows:
        out.append(_table(("controller", "gains", "source", *checks), rows))
        out.append(
            _p(
                'A margin is positive when the check holds (✓); "enforced" marks the checks '
                f"that the study's <code>{d.study.stability.constraint}</code> mode makes "
                "constraints of the optimizer. A failed LMI does not prove instability (SPEC §6)."
            )
        )
    return out


def extras_blocks(d: ReportData) -> list[Block]:
    out = [_h("Physical limit")]
    if d.limit:
        out.append(_p(f"Plant model of the limit: {html.escape(limit_valve(d))}."))
        out.append(
            _table(("key", "value"), [(html.escape(k), _flat(v)) for k, v in d.limit.items()])
        )
        where, got = limit_comparison(d)
        x = limit_value(d)
        if got and x > 0:
            rows = [(label(c), fmt(v, "deg"), f"{v / x:.3g}") for c, v in got.items()]
            out.append(_p(f"Recommended points against the limit, on {html.escape(where)}:"))
            out.append(_table(("controller", "rms_error_deg", "recommended / limit"), rows))
    elif (bad := d.unreadable_text(LIMIT_FILE)) is not None:
        out.append(_p(html.escape(bad)))
    else:
        out.append(_p("Not computed (no <code>limit.json</code> in the results directory)."))
    out.append(_h("Sensitivity"))
    broken = [d.unreadable_text(n) for n in d.unreadable if n.startswith("sensitivity_")]
    for line in broken:
        out.append(_p(html.escape(str(line))))
    if not d.sensitivity and not broken:
        out.append(_p("Not computed (no <code>sensitivity_&lt;controller&gt;.csv</code>)."))
    for c, df in d.sensitivity.items():
        out.append(
            _table(
                (f"{label(c)} objective", "factor", "S1", "ST"),
                [
                    (str(o), str(f), fmt(float(s1)), fmt(float(sT)))
                    for o, f, s1, sT in df[["objective", "factor", "S1", "ST"]].itertuples(
                        index=False
                    )
                ],
            )
        )
        out.append(Block("img", key=f"sensitivity_{c}", text=f"{label(c)} sensitivity"))
    return out
