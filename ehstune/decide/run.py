"""The decision of a results directory, end to end: candidates → validation → choice →
margins → ``decision.json``.

:func:`decide` reads the stored trials (:func:`ehstune.tune.results.load_results`), takes the
candidates of :mod:`ehstune.decide.candidates`, re-simulates them on the validation set
(:mod:`ehstune.decide.validation`, cached in ``validation.parquet``), applies the rule of
:mod:`ehstune.decide.choose`, computes the simulated margins of the chosen point on its worst
validation scenario (:mod:`ehstune.decide.margins`) and writes ``decision.json``
(:mod:`ehstune.decide.decisionfile`).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import pandas as pd

from ..controllers import REGISTRY, get
from ..errors import EhstuneError
from ..fileio import Owned, check_output
from ..requirements import ValidationConfig
from ..tune.results import Results, load_results
from .candidates import candidate_frame, candidates_digest, replicate_column
from .choose import Decision, Key, choose
from .decisionfile import DECISION_FILE, read_decision, write_decision


class NoCandidates(EhstuneError):
    """A results directory has no candidate to decide between (no feasible trial)."""


def _gains(row: pd.Series) -> dict[str, float]:
    c = str(row["controller"])
    names = get(c).gain_names if c in REGISTRY else ()
    return {n: float(row[n]) for n in names if n in row.index and pd.notna(row[n])}


def _governor(row: pd.Series) -> dict[str, float] | None:
    vals = {
        str(k).removeprefix("governor_"): float(v)
        for k, v in row.items()
        if str(k).startswith("governor_") and pd.notna(v) and math.isfinite(float(v))
    }
    return vals or None


def _key(row: pd.Series) -> Key:
    return (str(row["controller"]), int(row["trial"]), int(row.get("replicate", 0)))


def decision_digest(
    res: Results, cands: pd.DataFrame, cfg: ValidationConfig, searches: bool = True
) -> str:
    """What a decision depends on: the candidates, the effective requirements, the validation
    settings, whether the validation's worst-case searches ran, and the study's objectives; a
    ``decision.json`` with another digest is stale. (A decision with the searches has the
    digest it had before the searches could be turned off.)"""
    req = res.study.effective_requirements().model_dump(mode="json")
    if not req.get("resolution"):  # no resolution band: the digest it had before there was one
        req.pop("resolution", None)
    d: dict[str, Any] = {
        "candidates": candidates_digest(cands),
        "requirements": req,
        "validation": cfg.model_dump(mode="json"),
        "objectives": list(res.study.objectives.names),
        "scenarios": res.meta.get("scenario_digest"),
    }
    if not searches:
        d["searches"] = False
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def candidates_of(res: Results) -> pd.DataFrame:
    """The candidates of a loaded results directory (:func:`candidate_frame`), of the
    controllers this installation has: a stored controller without its plug-in cannot be
    re-simulated, so it is left out of the decision (the report says it is not re-simulated)."""
    t = res.trials.assign(replicate=replicate_column(res.trials))
    t = t[t["controller"].isin(list(REGISTRY))]
    return candidate_frame(t, list(res.study.objectives.names))


def _margins(res: Results, d: Decision, row: pd.Series) -> dict[str, Any] | None:
    """The chosen point's margins on its worst validation scenario of the minimised metric."""
    try:
        from .margins import margins as compute_margins
    except ImportError:  # margins not available in this installation
        return None
    from .validation import candidate_gains

    rec_text = row.get(f"worst_{d.minimise}_scenario")
    if not isinstance(rec_text, str) or not rec_text:
        return None
    gains, gov = candidate_gains(res.study, row)
    req = res.study.effective_requirements()
    out = compute_margins(res.study, str(row["controller"]), gains, gov, json.loads(rec_text), req)
    names = ("delay_samples", "flow_gain_scale", "valve_bandwidth_hz", "valve_damping",
             "supply_drop_share")  # fmt: skip
    vals = {k: getattr(out, k) for k in names}
    return {k: (None if v is None else float(v)) for k, v in vals.items()}


def decide(
    results_dir: str | Path,
    worst: bool = True,
    write: bool = True,
    validation: ValidationConfig | None = None,
    margins: bool = True,
) -> Decision:
    """The decision of ``results_dir`` (module docstring); written to ``decision.json`` and
    the validation cached in ``validation.parquet`` when ``write``.

    ``worst=False`` skips every worst-case computation: the validation's worst-case searches
    (the candidates' numbers are then over the validation set alone, and the digest says so)
    and the margins; ``margins=False`` skips only the margins (bisections on the chosen
    point's worst scenario); ``validation`` replaces the study's ``[validation]`` (for
    example a smaller set in a test). Raises
    :class:`NoCandidates` when no controller has a feasible trial (after writing a
    ``decision.json`` that deploys nothing).
    """
    from .validation import validate
    from .valset import box_corners, validation_scenarios, validation_seed

    res = load_results(results_dir)
    st = res.study
    cfg = validation or st.validation
    req = st.effective_requirements()
    objectives = list(st.objectives.names)
    if write:
        check_output(res.path / DECISION_FILE, (Owned(res.path, (DECISION_FILE,)),),
                     what="decide")  # fmt: skip
    cands = candidates_of(res)
    digest = decision_digest(res, cands, cfg, searches=worst)
    order = REGISTRY.names()
    if cands.empty:
        dec = replace(choose(cands, objectives, req, order), digest=digest)
        if write:
            write_decision(res.path, dec)
        raise NoCandidates(f"{res.path}: {dec.reason}")
    scen = validation_scenarios(st, cfg)
    val = validate(st, cands, scen, cfg, req, res.path if write else None, searches=worst)
    gains = {_key(r): _gains(r) for _, r in val.iterrows()}
    govs = {k: g for k, g in ((_key(r), _governor(r)) for _, r in val.iterrows()) if g}
    dec = choose(val, objectives, req, order, gains, govs)
    n_corners = len(box_corners(st, validation_seed(st, cfg))) if cfg.corners else 0
    info: dict[str, Any] = {
        "scenarios": cfg.scenarios,
        "corners": n_corners,
        "seed": validation_seed(st, cfg),
        "total": len(scen),
        "top": cfg.top,
        "searched": bool(worst),
        "simulated": int(val.attrs.get("simulated", 0)),
    }
    found = None
    if dec.controller is not None:
        k = (dec.controller, int(dec.trial or 0), int(dec.replicate or 0))
        row = next(r for _, r in val.iterrows() if _key(r) == k)
        for col in ("n_validation", "n_untrackable"):
            if col in row.index:
                info[col.removeprefix("n_")] = int(row[col])
        if worst and margins:
            found = _margins(res, dec, row)
    dec = replace(dec, margins=found, validation=info, digest=digest)
    if write:
        write_decision(res.path, dec)
    return dec


def current_decision(results_dir: str | Path, searches: bool | None = None) -> Decision | None:
    """``decision.json`` of ``results_dir`` when it is still current (same candidates,
    requirements and validation settings; with ``searches`` True or False, also made with or
    without the validation's worst-case searches; None: either), else None; a damaged file
    raises :class:`~ehstune.tune.resultsfiles.UnreadableFile`."""
    dec = read_decision(results_dir)
    if dec is None:
        return None
    res = load_results(results_dir)
    cands = candidates_of(res)
    modes = (True, False) if searches is None else (searches,)
    digests = {decision_digest(res, cands, res.study.validation, s) for s in modes}
    return dec if dec.digest in digests else None
