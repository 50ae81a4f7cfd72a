"""The results of an ``[adaptive]`` study on one set: every trial and baseline re-evaluated on
the study's scenarios followed by every optuna study's added worst cases (:mod:`.adaptive`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import optuna
import pandas as pd
from optuna.trial import FrozenTrial

from ..analysis.stability import PerturbationBounds
from ..sim.scenarios import ScenarioSet
from ..study import Study
from .adaptive import final_set, local_evaluate, revise, searches
from .baseline import baseline_gains, baseline_record
from .records import finite, info_record

Trials = dict[str, Sequence[FrozenTrial]]


def on_final_set(
    study: Study,
    studies: list[dict[str, optuna.Study]],
    trials: list[Trials],
    base: ScenarioSet,
    bounds: PerturbationBounds,
) -> tuple[ScenarioSet, dict[str, Any], list[Trials], list[dict[str, dict[str, Any] | None]]]:
    """(final set, the ``study.json`` entry ``adaptive``, each replicate's trials and baseline
    records on the final set). ``studies``/``trials``: per replicate, per controller."""
    entries = {
        s.study_name: searches(s._storage, s._study_id) for reps in studies for s in reps.values()
    }
    final = final_set(base, list(entries.values()))
    evaluate = local_evaluate(study, bounds)
    out: list[Trials] = []
    for r, reps in enumerate(studies):
        got: Trials = {}
        for c in reps:
            ts = list(trials[r][c])
            new = {t._trial_id: t for t in revise(study, c, ts, final, evaluate)}
            got[c] = [new.get(t._trial_id, t) for t in ts]
        out.append(got)
    baselines = [
        {c: _baseline(study, c, s, final, bounds) for c, s in reps.items()} for reps in studies
    ]
    meta = {
        "base_scenarios": len(base),
        "added_scenarios": len(final) - len(base),
        "searches": entries,
    }
    return final, {"adaptive": meta}, out, baselines


def _baseline(
    study: Study, c: str, s: optuna.Study, final: ScenarioSet, bounds: PerturbationBounds
) -> dict[str, Any] | None:
    """The stored baseline record of ``s`` re-evaluated on ``final`` (None without one)."""
    rec = baseline_record(s)
    gains = baseline_gains(study, c)
    if rec is None or gains is None:
        return rec
    (ev,) = local_evaluate(study, bounds)(c, [gains], [study.governor], final)
    return {
        **rec,
        **info_record(ev, gains, study.governor),
        "values": list(ev.values),
        "constraints": finite(ev.constraints),
    }


def fill_first_scenarios(frame: pd.DataFrame, n_base: int) -> pd.DataFrame:
    """``first_scenarios`` as integers: the baseline rows ``n_base``, trials never evaluated
    0."""
    col = (
        frame["first_scenarios"]
        if "first_scenarios" in frame
        else pd.Series(float("nan"), index=frame.index)
    )
    col = col.where(~frame["is_paper"].astype(bool), n_base).fillna(0).astype("int64")
    return frame.assign(first_scenarios=col)
