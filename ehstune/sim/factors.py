"""The uncertainty box of a study as named factors, and points of the box as scenarios.

The factors are ``leakage_scale``, ``friction`` [rad/s²] and ``delta_f``, constant over the run,
with the ranges of ``[uncertainty]``, plus one ``rel_<name>`` for each relative parametric error
of ``uncertainty.relative`` (half-width r gives [−r, r]), plus the deployment factors of SPEC §10
(``valve_bandwidth``, ``valve_damping``, ``load_torque``, ``load_time``, ``delay_samples``; the
delay is rounded to an integer sample count). A factor whose range is a single value is held at
that value and is not free. Points have shape (M, D), one column per free factor in
:attr:`FactorBox.names` order. Sensitivity analysis and worst-case search both use this box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .plant import RELATIVE_FIELDS
from .scenarios import EFFECT_NAMES, ScenarioSet, Uncertainty


@dataclass(frozen=True)
class FactorBox:
    """Free factors with their [low, high] bounds and the held value of the others."""

    names: tuple[str, ...]
    bounds: tuple[tuple[float, float], ...]
    held: tuple[tuple[str, float], ...]

    def __len__(self) -> int:
        return len(self.names)

    def problem(self) -> dict[str, object]:
        """The SALib problem definition."""
        return {
            "num_vars": len(self),
            "names": list(self.names),
            "bounds": [list(b) for b in self.bounds],
        }

    def scenarios(self, x: np.ndarray, source: str = "box") -> ScenarioSet:
        """Scenarios at the points ``x`` (M, D): constant δ_f, ``switch_time`` = inf."""
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        if x.shape[1] != len(self):
            raise ValueError(f"points must have {len(self)} columns, got {x.shape[1]}")
        m = x.shape[0]
        cols = {n: x[:, j] for j, n in enumerate(self.names)}
        cols.update({n: np.full(m, v) for n, v in self.held})
        rel = np.column_stack(
            [cols[f"rel_{n}"] if f"rel_{n}" in cols else np.zeros(m) for n in RELATIVE_FIELDS]
        )
        df = cols["delta_f"].copy()
        fx = np.column_stack([cols[n] for n in EFFECT_NAMES])
        i_d = EFFECT_NAMES.index("delay_samples")
        fx[:, i_d] = np.round(fx[:, i_d])
        return ScenarioSet(
            cols["leakage_scale"].copy(),
            cols["friction"].copy(),
            df,
            df.copy(),
            np.full(m, math.inf),
            rel,
            (source,) * m,
            -1,
            fx,
        )

    def points(self, scen: ScenarioSet) -> tuple[np.ndarray, np.ndarray]:
        """The scenarios of ``scen`` as points (S, D) and a mask (S,) of those in the box.

        A scenario is in the box when its δ_f is constant (equal before and after, or no
        switch), its free factors lie within their bounds and its other factors equal their held
        value (0 for a relative error the study does not vary).
        """
        cols = {
            "leakage_scale": scen.leakage_scale,
            "friction": scen.friction,
            "delta_f": scen.delta_f_before,
        }
        cols.update({f"rel_{n}": scen.relative[:, j] for j, n in enumerate(RELATIVE_FIELDS)})
        cols.update({n: scen.fx[:, j] for j, n in enumerate(EFFECT_NAMES)})
        pts = (
            np.column_stack([cols[n] for n in self.names])
            if self.names
            else np.zeros((len(scen), 0))
        )
        ok = (scen.delta_f_before == scen.delta_f_after) | ~np.isfinite(scen.switch_time)
        for j, (lo, hi) in enumerate(self.bounds):
            ok &= (pts[:, j] >= lo) & (pts[:, j] <= hi)
        for n, v in self.held:
            ok &= np.isclose(cols[n], v, rtol=0.0, atol=1e-12)
        used = {"leakage_scale", "friction", "delta_f"} | {f"rel_{n}" for n in RELATIVE_FIELDS}
        used |= set(EFFECT_NAMES)  # always free or held
        for n in used - set(self.names) - {h for h, _ in self.held}:
            ok &= cols[n] == 0.0
        return pts, ok


def factor_box(u: Uncertainty, delay_samples: int = 0) -> FactorBox:
    """The box of the ``[uncertainty]`` section (see the module docstring); ``delay_samples``
    is the ``[sensors]`` value, used when ``u`` does not give one."""
    ranges: list[tuple[str, float, float]] = [
        ("leakage_scale", u.leakage_scale[0], u.leakage_scale[1]),
        ("friction", u.friction[0], u.friction[1]),
        ("delta_f", u.delta_f[0], u.delta_f[1]),
    ]
    ranges += [(f"rel_{n}", -r, r) for n, r in u.relative.items()]
    ranges += [(n, *u.effect_range(n, delay_samples)) for n in EFFECT_NAMES]
    free = [(n, lo, hi) for n, lo, hi in ranges if hi > lo]
    held = tuple((n, lo) for n, lo, hi in ranges if not hi > lo)
    return FactorBox(tuple(n for n, _, _ in free), tuple((lo, hi) for _, lo, hi in free), held)
