"""Simulated margins of a chosen point on its worst scenario (issue 21): how far each
deployment factor can move before a requirement fails.

On one scenario (a :func:`~ehstune.decide.valset.scenario_record`, normally the chosen point's
worst one), each factor is pushed away from the scenario's value in the harmful direction until
some requirement limit fails (a limited metric above its limit, the rail-reversal rate above its
limit when it has one, or a diverged run); the margin is the largest push before the first
failure:

- ``delay_samples``: extra samples of measurement delay (integers up to the kernel's
  ``MAX_DELAY`` in total): every count in one batch, the margin the count before the first
  that fails;
- ``flow_gain_scale``: the true valve flow gain k_t multiplied by s ≥ 1 (up to
  :data:`MAX_FLOW_SCALE`);
- ``valve_bandwidth_hz``: the lowest valve bandwidth f_v (down to the scenario's / 1000), when
  the valve has dynamics (``[plant] valve_order`` ≥ 1);
- ``valve_damping``: the lowest valve damping ζ (down to the scenario's / 100), for a
  second-order valve;
- ``supply_drop_share``: the largest share s of the supply pressure lost, Ps·(1 − s) (while it
  stays above the return pressure and 1 bar); the law keeps the nominal Ps.

The continuous ones are found by k-section, the vectorised form of bisection: each round
simulates :data:`PROBES` points of the current bracket in one ``run_batch`` call (log-spaced for
the scales; the supply pressure, a plant parameter, one call per point and :data:`PROBES` = 1:
plain bisection) and keeps the bracket between the last passing and the first failing point;
:data:`ROUNDS` rounds. This assumes a requirement that fails stays failed further out; the
margin is the largest probe before the first failing one. A margin that reaches its cap is
listed in ``at_cap`` (the true margin is larger); when the point already fails on the scenario,
every margin is ``None`` (``baseline_ok`` false).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..controllers import Gains
from ..requirements import RAIL_REVERSAL, Requirements
from ..sim.governor import Governor
from ..sim.metrics import METRIC_NAMES
from ..sim.plant import RELATIVE_FIELDS, PlantParams
from ..sim.scenarios import EFFECT_NAMES, ScenarioSet
from ..sim.sensors import MAX_DELAY
from ..sim.simulation import run_batch, trace_frame
from ..study import Study
from .validation import rail_reversal_rate
from .valset import scenario_from_record

#: Largest flow-gain scale tried.
MAX_FLOW_SCALE = 10.0
#: Probes per k-section round and rounds (continuous margins).
PROBES, ROUNDS = 8, 4
#: Bisection steps of the supply-pressure margin (one simulation each).
SUPPLY_STEPS = 12

Probe = Callable[[np.ndarray], list[str]]  # t (P,) in [0, 1] → failing requirement per probe


@dataclass(frozen=True)
class Margins:
    """Margins of one point on one scenario (module docstring); ``limiting`` names, for each
    margin, the requirement that fails just beyond it."""

    delay_samples: int | None
    flow_gain_scale: float | None
    valve_bandwidth_hz: float | None
    valve_damping: float | None
    supply_drop_share: float | None
    baseline_ok: bool
    baseline_failure: str = ""
    at_cap: tuple[str, ...] = ()
    limiting: dict[str, str] = field(default_factory=dict)
    scenario: dict[str, Any] = field(default_factory=dict)
    simulated: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        d = asdict(self)
        d["at_cap"] = list(self.at_cap)
        return d


class _Checker:
    """Runs probes of one gain set and says which requirement each fails ("" = passes)."""

    def __init__(self, study: Study, gains: Gains, gov: Governor, limits: Mapping[str, float]):
        self.study, self.gains, self.gov, self.limits = study, gains, gov, dict(limits)
        self.sims = 0

    def failures(self, scen: ScenarioSet, plant: PlantParams | None = None) -> list[str]:
        st = self.study
        rail = RAIL_REVERSAL in self.limits
        b = run_batch(
            plant or st.plant, [self.gains], scen, st.simulation, st.reference,
            record=[(0, i) for i in range(len(scen))] if rail else (), decimation=1,
            sensors=st.sensors, hf_cutoff_hz=st.objectives.hf_cutoff_hz, governor=self.gov,
            law=st.plant,
        )  # fmt: skip
        self.sims += len(scen)
        out = []
        for i in range(len(scen)):
            why = "diverged" if b.diverged[0, i] else ""
            for m, lim in self.limits.items():
                if why or m == RAIL_REVERSAL:
                    continue
                v = float(b.metrics[0, i, METRIC_NAMES.index(m)])
                if not v <= lim:
                    why = m
            if rail and not why:
                f = trace_frame(b.traces[i])
                u = f["u"].to_numpy()[f["t"].to_numpy() >= st.simulation.t_skip - 1e-12]
                r = rail_reversal_rate(u, st.simulation.sample_time, st.plant.u_max)
                if not r <= self.limits[RAIL_REVERSAL]:
                    why = RAIL_REVERSAL
            out.append(why)
        return out


def ksection(probe: Probe, probes: int = PROBES, rounds: int = ROUNDS) -> tuple[float, bool, str]:
    """(largest t in [0, 1] before the first failing probe, whether t = 1 passed, the failing
    requirement beyond it), t = 0 assumed passing; ``probes`` points per round."""
    lo, hi, why = 0.0, 1.0, ""
    ts = np.linspace(0.0, 1.0, probes + 1)[1:]  # the first round includes the cap
    for _ in range(rounds):
        fails = probe(ts)
        bad = [j for j, f in enumerate(fails) if f]
        if not bad:
            lo = float(ts[-1])
            if lo == 1.0:
                return 1.0, True, ""
        else:
            j = bad[0]
            lo, hi, why = (float(ts[j - 1]) if j else lo), float(ts[j]), fails[j]
        ts = np.linspace(lo, hi, probes + 2)[1:-1]
    return lo, False, why


def _with(
    scen: ScenarioSet, ts: np.ndarray, edit: Callable[[ScenarioSet, float, int], None]
) -> ScenarioSet:
    """``len(ts)`` copies of the one-row ``scen``, copy i edited by ``edit(copy, t_i, i)``."""
    s = scen.subset(np.zeros(len(ts), dtype=np.int64))
    for i, t in enumerate(ts):
        edit(s, float(t), i)
    return s


def margins(
    study: Study,
    controller: str,
    gains: Gains,
    governor: Governor,
    scenario_record: Mapping[str, Any] | str,
    requirements: Requirements,
) -> Margins:
    """The margins of ``gains`` (behind ``governor``) of ``controller`` on the scenario
    ``scenario_record`` (a mapping or its JSON) under ``requirements``' limits."""
    if gains.kind != controller:
        raise ValueError(f"gains are for {gains.kind}, not {controller}")
    rec = json.loads(scenario_record) if isinstance(scenario_record, str) else dict(scenario_record)
    req = study.effective_requirements(requirements)
    chk = _Checker(study, gains, governor, req.limits or {})
    base = scenario_from_record(rec)
    first = chk.failures(base)[0]
    if first:
        return Margins(None, None, None, None, None, False, first, scenario=rec, simulated=chk.sims)
    caps: list[str] = []
    lim: dict[str, str] = {}
    fx = EFFECT_NAMES.index

    # delay: every extra count at once
    d0 = int(np.rint(base.fx[0, fx("delay_samples")]))
    extra = np.arange(1, MAX_DELAY - d0 + 1)
    delay = 0
    if extra.size:

        def delay_edit(s: ScenarioSet, k: float, i: int) -> None:
            s.fx[i, fx("delay_samples")] = d0 + k

        fails = chk.failures(_with(base, extra.astype(float), delay_edit))
        bad = [j for j, f in enumerate(fails) if f]
        delay = int(extra[bad[0] - 1]) if bad and bad[0] else (0 if bad else int(extra[-1]))
        if bad:
            lim["delay_samples"] = fails[bad[0]]
        else:
            caps.append("delay_samples")
    # flow gain: true kt × s, log-spaced in [1, cap]
    j_kt = RELATIVE_FIELDS.index("kt")
    rel0 = float(base.relative[0, j_kt])
    s_cap = min(MAX_FLOW_SCALE, 11.0 / (1.0 + rel0))

    def kt_edit(s: ScenarioSet, t: float, i: int) -> None:
        s.relative[i, j_kt] = (1.0 + rel0) * s_cap**t - 1.0

    t, capped, why = ksection(lambda ts: chk.failures(_with(base, ts, kt_edit)))
    flow = s_cap**t
    _note("flow_gain_scale", capped, why, caps, lim)
    bw = damp = None
    if study.plant.valve_order >= 1:
        f0 = float(base.fx[0, fx("valve_bandwidth")])

        def bw_edit(s: ScenarioSet, t: float, i: int) -> None:
            s.fx[i, fx("valve_bandwidth")] = f0 * 1e-3**t

        t, capped, why = ksection(lambda ts: chk.failures(_with(base, ts, bw_edit)))
        bw = f0 * 1e-3**t
        _note("valve_bandwidth_hz", capped, why, caps, lim)
    if study.plant.valve_order == 2:
        z0 = float(base.fx[0, fx("valve_damping")])

        def z_edit(s: ScenarioSet, t: float, i: int) -> None:
            s.fx[i, fx("valve_damping")] = z0 * 1e-2**t

        t, capped, why = ksection(lambda ts: chk.failures(_with(base, ts, z_edit)))
        damp = z0 * 1e-2**t
        _note("valve_damping", capped, why, caps, lim)
    # supply pressure: a plant parameter, one simulation per probe (bisection)
    p = study.plant
    s_max = 1.0 - max(1.0001 * p.Pr, 1e5) / p.Ps

    def supply(ts: np.ndarray) -> list[str]:
        return [
            chk.failures(base, p.model_copy(update={"Ps": p.Ps * (1.0 - s_max * float(x))}))[0]
            for x in ts
        ]

    supply_share = 0.0
    if s_max > 0.0:
        t, capped, why = ksection(supply, probes=1, rounds=SUPPLY_STEPS)
        supply_share = s_max * t
        _note("supply_drop_share", capped, why, caps, lim)
    return Margins(delay, flow, bw, damp, supply_share, True, "", tuple(caps), lim, rec, chk.sims)


def _note(name: str, capped: bool, why: str, caps: list[str], lim: dict[str, str]) -> None:
    if capped:
        caps.append(name)
    else:
        lim[name] = why
