"""The validation scenario set: box draws the tuner never saw, the study's fixed rows and the
corners of the box (issue 21).

- **Seed**: ``[validation] seed``, or by default ``SeedSequence([study seed, 0x56414C])``'s
  first 32-bit word (0x56414C is "VAL"): a stream independent of the tuning set's, which is
  seeded by ``[study].seed`` itself. The noise keys of the set come from this seed too.
- **Rows**, in this order: the study's ``[[uncertainty.fixed]]`` rows and its paper case (they
  state where the box must hold, so they are part of its intent), then the corners of the
  box's ranged factors (:func:`ehstune.sim.factors.factor_box`, deployment factors included)
  when ``corners``, then ``scenarios`` draws of the box with the tuning set's sampler
  (``[uncertainty] sampling``, Sobol or LHS).
- **Corners**: 2^D for D ranged factors, all of them up to :data:`MAX_CORNERS` (D ≤ 8); above
  that, :data:`MAX_CORNERS` distinct corners drawn without replacement from the validation
  seed, always with the all-low and all-high corners.
- **Untrackable** scenarios: those whose peak-speed flow demand exceeds what the valve passes
  at full command (:func:`ehstune.analysis.flowbudget.flow_demand` ratio above 1).
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..analysis.flowbudget import flow_ratios
from ..requirements import ValidationConfig
from ..sim.factors import FactorBox, factor_box
from ..sim.noise import noise_key
from ..sim.plant import RELATIVE_FIELDS
from ..sim.scenarios import EFFECT_FACTORS, EFFECT_NAMES, ScenarioSet, sample_scenarios
from ..study import Study

#: Mixed with ``[study].seed`` to seed the validation set ("VAL").
SEED_TAG = 0x56414C
#: Most box corners a validation set holds (2^8: every corner of up to 8 ranged factors).
MAX_CORNERS = 256


def validation_seed(study: Study, cfg: ValidationConfig) -> int:
    """The seed of the validation set: ``cfg.seed`` or the documented derivation (module doc)."""
    if cfg.seed is not None:
        return int(cfg.seed)
    ss = np.random.SeedSequence([study.study.seed, SEED_TAG])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def concat_sets(parts: list[ScenarioSet], seed: int, keep_keys: bool = False) -> ScenarioSet:
    """The rows of ``parts`` in order, as one set whose noise keys derive from ``seed`` (with
    ``keep_keys``: those of the parts)."""
    parts = [p for p in parts if len(p)]

    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(p, name) for p in parts], axis=0)

    return ScenarioSet(
        cat("leakage_scale"),
        cat("friction"),
        cat("delta_f_before"),
        cat("delta_f_after"),
        cat("switch_time"),
        cat("relative"),
        tuple(s for p in parts for s in p.source),
        seed,
        np.concatenate([p.fx for p in parts], axis=0),
        np.concatenate([p.keys for p in parts]) if keep_keys else None,
    )


def study_box(study: Study) -> FactorBox:
    """The study's factor box; on the ideal loop (``[simulation] effects = false``) without the
    deployment factors, which that loop does not simulate."""
    u, delay = study.uncertainty, study.sensors.delay_samples
    if not study.simulation.effects:
        low = {n: u.effect_range(n, delay)[0] for n in EFFECT_NAMES}
        low["delay_samples"] = int(low["delay_samples"])
        u = u.model_copy(update=low)
    return factor_box(u, delay)


def box_corners(study: Study, seed: int) -> ScenarioSet:
    """The corners of the study's box (see the module docstring for the cap), as scenarios."""
    box = study_box(study)
    d = len(box)
    lo = np.array([b[0] for b in box.bounds])
    hi = np.array([b[1] for b in box.bounds])
    if d <= int(math.log2(MAX_CORNERS)):
        bits = np.array(list(itertools.product((0, 1), repeat=d)), dtype=bool).reshape(-1, d)
    else:
        rng = np.random.default_rng(np.random.SeedSequence([seed, SEED_TAG, d]))
        picked: set[int] = {0, 2**d - 1}
        while len(picked) < MAX_CORNERS:
            picked.add(int(rng.integers(0, 2**d)))
        codes = sorted(picked)
        bits = np.array([[(c >> (d - 1 - j)) & 1 for j in range(d)] for c in codes], dtype=bool)
    return box.scenarios(np.where(bits, hi, lo), "corner")


def n_corners(study: Study) -> int:
    """How many corners :func:`box_corners` gives for the study's box."""
    return min(2 ** len(study_box(study)), MAX_CORNERS)


def validation_scenarios(study: Study, cfg: ValidationConfig) -> ScenarioSet:
    """The validation set of ``study`` (module docstring); deterministic for given inputs."""
    seed = validation_seed(study, cfg)
    u = study.uncertainty
    delay = study.sensors.delay_samples
    parts = []
    if u.fixed or u.paper_case:
        only = u.model_copy(update={"scenarios": 0, "corners": False})
        parts.append(sample_scenarios(only, seed, delay))
    if cfg.corners:
        parts.append(box_corners(study, seed))
    draws = u.model_copy(update={"scenarios": cfg.scenarios, "corners": False})
    parts.append(
        sample_scenarios(draws.model_copy(update={"fixed": [], "paper_case": False}), seed, delay)
    )
    out = concat_sets(parts, seed)
    return out if study.simulation.effects else out.without_effects()


def scenario_record(scen: ScenarioSet, i: int) -> dict[str, Any]:
    """Scenario ``i`` as JSON-ready fields: :meth:`ScenarioSet.record` with every deployment
    factor and the noise key (``noise_seed``, int64), so that it is re-simulated identically."""
    rec = scen.record(i)
    rec.update({n: float(scen.fx[i, j]) for j, n in enumerate(EFFECT_NAMES)})
    rec["delay_samples"] = int(scen.fx[i, EFFECT_NAMES.index("delay_samples")])
    rec["noise_seed"] = int(scen.keys[i : i + 1].view(np.int64)[0])
    return rec


def scenario_json(scen: ScenarioSet, i: int) -> str:
    """:func:`scenario_record` as compact JSON (sorted keys)."""
    return json.dumps(scenario_record(scen, i), sort_keys=True, allow_nan=False)


def scenario_from_record(rec: Mapping[str, Any], seed: int = 0, index: int = 0) -> ScenarioSet:
    """A one-row set from a :meth:`ScenarioSet.record` / :func:`scenario_record` mapping; a
    missing deployment factor is its SPEC default, a missing noise key ``noise_key(seed,
    index)``."""
    sw = rec.get("switch_time")
    rel_in = rec.get("relative") or {}
    rel = np.array([[float(rel_in.get(n, 0.0)) for n in RELATIVE_FIELDS]])
    fx = np.array([[float(rec.get(n, EFFECT_FACTORS[n][0])) for n in EFFECT_NAMES]])
    key = rec.get("noise_seed")
    keys = (
        np.array([int(key)], dtype=np.int64).view(np.uint64)
        if key is not None
        else np.array([noise_key(seed, index)], dtype=np.uint64)
    )
    return ScenarioSet(
        np.array([float(rec["leakage_scale"])]),
        np.array([float(rec["friction"])]),
        np.array([float(rec["delta_f_before"])]),
        np.array([float(rec["delta_f_after"])]),
        np.array([math.inf if sw is None else float(sw)]),
        rel,
        (str(rec.get("source", "record")),),
        seed,
        fx,
        keys,
    )


def validation_summary(study: Study, cfg: ValidationConfig, scen: ScenarioSet) -> dict[str, int]:
    """What a decision says about its validation set: ``scenarios`` (box draws), ``corners``,
    ``fixed`` (fixed rows and paper case), ``size``, ``seed`` and ``untrackable`` (scenarios
    whose flow ratio is above 1)."""
    src = scen.source
    return {
        "scenarios": sum(s in ("sobol", "lhs") for s in src),
        "corners": sum(s == "corner" for s in src),
        "fixed": sum(s in ("fixed", "paper") for s in src),
        "size": len(scen),
        "seed": validation_seed(study, cfg),
        "untrackable": int(np.count_nonzero(flow_ratios(study, scen) > 1.0)),
    }
