"""Worst cases inside the loop (``[adaptive]``): the box's worst scenarios of the current front
added to the tuning set while tuning, and the earlier trials re-evaluated on the larger set.

Every ``worst_every`` generations (search k is due once k·worst_every·population trials are
evaluated), the front of those trials (evaluated on the current set) gives the points of
``worst_points`` (``best``: lowest first objective, ``knee``: the ``[report]`` rule's point);
:func:`ehstune.analysis.worst.find_worst` searches the uncertainty box for each one's worst
scenario on the study's first objective (seeded from the study seed, controller, replicate,
search and point); with ``[objectives] untrackable = "exclude"`` the search scores untrackable
points below every value, so it finds the worst trackable scenario. A scenario worse than
every scenario of the set is added (deduplicated, at most ``worst_max`` per optuna study).
Each search is recorded, with the scenarios it added, in the optuna study's user attribute
:data:`ADAPTIVE`, so a resumed run (or another machine) rebuilds the same set from the
storage instead of searching again.

The set of one optuna study (controller, replicate) is the study's scenario set followed by
the scenarios its searches added, in order. Trials evaluated on a smaller set are
re-evaluated on the current one before the sampler sees them (in the worker's in-memory copy
only: optuna keeps the values a trial was first told). The results files are all on one
set: the study's scenarios followed by every study's additions (:func:`final_set`).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import optuna
import pandas as pd
from optuna.trial import FrozenTrial, TrialState

from ..analysis.stability import PerturbationBounds
from ..analysis.worst import find_worst
from ..controllers import REGISTRY, Gains, get
from ..sim.governor import Governor
from ..sim.noise import noise_key
from ..sim.plant import RELATIVE_FIELDS
from ..sim.scenarios import EFFECT_FACTORS, EFFECT_NAMES, ScenarioSet
from ..study import Study
from .dashboard import DASHBOARD_CONSTRAINTS_KEY
from .evaluation import Evaluation, evaluate_batch
from .mirror import Mirror
from .pareto import front, recommend
from .records import INFO, info_record, told_state, trial_info

#: Study user attribute: the list of searches done (see the module docstring).
ADAPTIVE = "ehstune:adaptive"
#: ``source`` of an added scenario.
SOURCE = "worst"

Evaluate = Callable[[str, list[Gains], list[Governor], ScenarioSet], list[Evaluation]]
#: The numeric columns two scenarios are compared on to deduplicate.
_KEY_COLS = (
    "leakage_scale",
    "friction",
    "delta_f_before",
    "delta_f_after",
    "switch_time",
    *(f"rel_{n}" for n in RELATIVE_FIELDS),
    *EFFECT_NAMES,
)


def searches(storage: optuna.storages.BaseStorage, study_id: int) -> list[dict[str, Any]]:
    """The searches recorded in one optuna study, in order."""
    rec = storage.get_study_user_attrs(study_id).get(ADAPTIVE)
    return list(rec) if isinstance(rec, list) else []


def added_rows(entries: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The scenario rows (``ScenarioSet.to_frame`` columns) added by ``entries``, in order."""
    return [row for e in entries for row in e.get("added", [])]


def with_rows(base: ScenarioSet, rows: Sequence[dict[str, Any]]) -> ScenarioSet:
    """``base`` followed by the scenarios ``rows`` (JSON rows: ``switch_time`` None = inf)."""
    if not rows:
        return base
    extra = pd.DataFrame([{**r, "switch_time": _inf(r["switch_time"])} for r in rows])
    df = pd.concat([base.to_frame().reset_index(drop=True), extra], ignore_index=True)
    df["noise_seed"] = df["noise_seed"].astype(np.int64)
    df.index.name = "scenario"
    return ScenarioSet.from_frame(df, base.seed)


def _inf(v: float | None) -> float:
    return math.inf if v is None else float(v)


def _row(rec: dict[str, Any], effects: bool, seed: int, index: int) -> dict[str, Any]:
    """A JSON row of ``ScenarioSet.to_frame`` for the scenario record ``rec`` (its noise key
    that of row ``index`` of a set seeded with ``seed``; deployment factors at their defaults
    without ``effects``)."""
    row: dict[str, Any] = {k: float(rec[k]) for k in ("leakage_scale", "friction")}
    row |= {k: float(rec[k]) for k in ("delta_f_before", "delta_f_after")}
    sw = rec.get("switch_time")
    row["switch_time"] = None if sw is None or not math.isfinite(sw) else float(sw)
    row["source"] = SOURCE
    rel = rec.get("relative") or {}
    row |= {f"rel_{n}": float(rel.get(n, 0.0)) for n in RELATIVE_FIELDS}
    for n in EFFECT_NAMES:
        row[n] = float(rec[n]) if effects and n in rec else float(EFFECT_FACTORS[n][0])
    key = np.array([noise_key(max(seed, 0), index)], dtype=np.uint64).view(np.int64)
    row["noise_seed"] = int(key[0])
    return row


def _keys(s: ScenarioSet) -> set[tuple[float, ...]]:
    return {tuple(r) for r in s.to_frame()[list(_KEY_COLS)].to_numpy(float).tolist()}


def _row_key(row: dict[str, Any]) -> tuple[float, ...]:
    return tuple(_inf(row[k]) if k == "switch_time" else float(row[k]) for k in _KEY_COLS)


def final_set(base: ScenarioSet, per_study: Sequence[Sequence[dict[str, Any]]]) -> ScenarioSet:
    """``base`` followed by every study's added scenarios (in the order given, repeats
    dropped): the set of the results files."""
    seen, rows = _keys(base), []
    for entries in per_study:
        for row in added_rows(entries):
            if (k := _row_key(row)) not in seen:
                seen.add(k)
                rows.append(row)
    return with_rows(base, rows)


def trial_inputs(study: Study, c: str, t: FrozenTrial) -> tuple[Gains, Governor]:
    """The gains and governor a stored trial ran with (from its parameters, as suggested)."""
    vals = {n: r.low if r.fixed else t.params[n] for n, r in study.ranges(c).items()}
    gov = {
        n: r.low if r.fixed else t.params[f"governor.{n}"]
        for n, r in study.governor_ranges().items()
    }
    g = get(c).make_gains(vals, study.options(c))
    return g, (study.governor.with_params(gov) if gov else study.governor)


def revise(
    study: Study,
    c: str,
    trials: Sequence[FrozenTrial],
    scenarios: ScenarioSet,
    evaluate: Evaluate,
) -> list[FrozenTrial]:
    """Copies of the COMPLETE ``trials`` evaluated on fewer scenarios than ``scenarios``,
    re-evaluated on it (values, state, constraints, info record; ``first_scenarios`` keeps the
    size of the set the storage's values are over). A diverged trial (PRUNED) stays as it is:
    it diverges on any larger set too."""
    n = len(scenarios)
    todo = [
        t
        for t in trials
        if t.state == TrialState.COMPLETE and trial_info(t).get("scenarios", n) < n
    ]
    if not todo:
        return []
    inputs = [trial_inputs(study, c, t) for t in todo]
    evs = evaluate(c, [g for g, _ in inputs], [gv for _, gv in inputs], scenarios)
    out = []
    for t, (g, gv), ev in zip(todo, inputs, evs, strict=True):
        old = trial_info(t)
        new = copy.deepcopy(t)
        state = told_state(ev.diverged)
        new.state = state
        new.values = list(ev.values) if state == TrialState.COMPLETE else None
        first = int(old.get("first_scenarios", old["scenarios"]))
        new.user_attrs[INFO] = {
            **info_record(ev, g, gv),
            "scenarios": n,
            "first_scenarios": first,
        }
        for k, v in ev.constraints.items():
            new.system_attrs[f"constraints:{k}"] = float(v)
        new.system_attrs[DASHBOARD_CONSTRAINTS_KEY] = [float(v) for v in ev.constraints.values()]
        out.append(new)
    return out


def local_evaluate(study: Study, bounds: PerturbationBounds) -> Evaluate:
    """:data:`Evaluate` in this process (:func:`evaluate_batch`)."""

    def run(c: str, g: list[Gains], gv: list[Governor], s: ScenarioSet) -> list[Evaluation]:
        return evaluate_batch(study, c, g, s, bounds, gv)

    return run


def _seed(study: Study, c: str, replicate: int, k: int, i: int) -> int:
    key = [study.study.seed, REGISTRY.index(c), replicate, k, i]
    return int(np.random.SeedSequence(key).generate_state(1)[0])


def search(
    study: Study,
    c: str,
    replicate: int,
    k: int,
    frame: pd.DataFrame,
    scenarios: ScenarioSet,
    n_added: int,
) -> dict[str, Any]:
    """Search ``k`` (1, 2, ...) of one optuna study: the worst scenarios of the front of
    ``frame`` (one controller's trials table, on ``scenarios``), ``n_added`` added so far.
    Returns its record (``search``, ``after_trials``, ``points``, ``added``)."""
    from .recommended import trial_governor

    cfg, names = study.adaptive, list(study.objectives.names)
    rows = frame[~frame["is_paper"].astype(bool)]
    fr = front(rows, names)
    picks: list[tuple[str, int]] = []  # (point kind, trial number)
    if not fr.empty:
        for p in cfg.worst_points:
            if p == "best":
                n = int(fr["trial"].iloc[int(np.argmin(fr[names[0]].to_numpy(float)))])
            else:
                n = recommend(rows, names, study.report)
            if all(n != m for _, m in picks):  # the knee may be the best point
                picks.append((p, n))
    seen = _keys(scenarios)
    points: list[dict[str, Any]] = []
    added: list[dict[str, Any]] = []
    spec = get(c)
    for i, (kind, n) in enumerate(picks):
        if n_added + len(added) >= cfg.worst_max:
            break
        row = rows[rows["trial"] == n].iloc[0]
        vals = {g: float(row[g]) for g in spec.gain_names if g in row.index and pd.notna(row[g])}
        gains = spec.make_gains(vals, study.options(c))
        w = find_worst(
            study, c, gains, None, _seed(study, c, replicate, k, i), cfg.worst_popsize,
            cfg.worst_maxiter, True, scenarios, trial_governor(study, row),
            study.objectives.untrackable == "exclude",
        )  # fmt: skip
        new = _row(w.scenario, study.simulation.effects, study.study.seed, len(scenarios) + i)
        fresh = w.source == "search" and _row_key(new) not in seen
        if fresh:
            seen.add(_row_key(new))
            added.append(new)
        value = w.value if math.isfinite(w.value) else None
        points.append({"point": kind, "trial": n, "value": value, "added": fresh})
    n_done = int(rows["state"].isin(["COMPLETE", "PRUNED"]).sum())
    return {"search": k, "after_trials": n_done, "points": points, "added": added}


class TuningSet:
    """The tuning set of one optuna study (``study_id`` of ``storage``) and its searches,
    kept in step with the storage by :meth:`step`; ``scenarios``: the current set."""

    def __init__(
        self,
        study: Study,
        c: str,
        replicate: int,
        base: ScenarioSet,
        storage: optuna.storages.BaseStorage,
        study_id: int,
        evaluate: Evaluate,
    ) -> None:
        self.study, self.c, self.replicate, self.base = study, c, replicate, base
        self.storage, self.study_id, self.evaluate = storage, study_id, evaluate
        self.entries: list[dict[str, Any]] = []
        self.scenarios = base

    def step(self, mirror: Mirror, target: int) -> None:
        """Rebuild the set from the recorded searches, re-evaluate the trials of ``mirror``
        (the in-memory copy) that are on fewer scenarios and run the searches that are due,
        recording each before it is used (none once ``target`` trials are evaluated: no trial
        would be asked on its result). Call under the claim lock, after a sync."""
        from .frame import trials_frame
        from .records import EVALUATED

        cfg, pop = self.study.adaptive, self.study.study.population
        while True:
            entries = searches(self.storage, self.study_id)
            if entries != self.entries:
                self.entries = entries
                self.scenarios = with_rows(self.base, added_rows(entries))
            mine = mirror.study.get_trials(deepcopy=False)
            for t in revise(self.study, self.c, mine, self.scenarios, self.evaluate):
                mirror.revise(t)
            k = len(self.entries) + 1
            n = k * cfg.worst_every * pop
            done = mirror.study.get_trials(deepcopy=False, states=EVALUATED)
            if len(added_rows(self.entries)) >= cfg.worst_max or len(done) < n or n >= target:
                return
            first = sorted(done, key=lambda t: t.number)[:n]
            frame = trials_frame({self.c: mirror.study}, {self.c: first})
            n_added = len(added_rows(self.entries))
            entry = search(self.study, self.c, self.replicate, k, frame, self.scenarios, n_added)
            entry["generation"] = k * cfg.worst_every
            self.storage.set_study_user_attr(self.study_id, ADAPTIVE, [*self.entries, entry])
