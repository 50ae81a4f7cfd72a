"""What ehstune stores about a trial in optuna: names, the info record, counts.

The info record (user attribute ``"ehstune"`` of a trial, or the baseline record of a study)
holds ``metrics``, ``margins`` (JSON-safe: ±inf as strings, NaN as null), ``gains``,
``feasible``, ``diverged``, ``reason``, ``duration_s`` and, when a reference governor was on,
``governor`` (its ``[governor]`` table with the trial's parameters).
"""

from __future__ import annotations

import math
from typing import Any

import optuna
from optuna.trial import FrozenTrial, TrialState

from ..controllers import Gains
from ..sim.governor import Governor
from ..study import Study
from .evaluation import Evaluation

#: User attribute of a trial holding its info record.
INFO = "ehstune"

#: States of an evaluated trial: COMPLETE (told its objective values), or PRUNED (it diverged,
#: or its gains could not be simulated: stored without values, see :func:`told_state`).
EVALUATED = (TrialState.COMPLETE, TrialState.PRUNED)


def told_state(diverged: bool) -> TrialState:
    """The state an evaluated trial is stored in: PRUNED when it diverged (or its gains were
    invalid), else COMPLETE.

    A diverged trial has no objective values to plot (its metrics are infinite); told as the
    metrics' finite ceilings (66.4°, 400 V², ...) they set optuna-dashboard's axes and bury the
    feasible points. PRUNED trials are drawn by neither its Pareto nor its history plot. Its
    reason and metrics stay in the info record, its constraints (``divergence`` = +1) on the
    trial: TPE ranks it among the infeasible trials by their violation as before; NSGA-II
    fills each generation with COMPLETE trials (diverged ones no longer take places in it).
    """
    return TrialState.PRUNED if diverged else TrialState.COMPLETE


def study_name(study: Study, controller: str, replicate: int = 0) -> str:
    """Name of the optuna study of ``controller``: ``<study>/<controller>``; replicate
    ``r`` ≥ 1 of it (``[study] replicates``): ``<study>/<controller>/r<r>``."""
    return f"{study.name}/{controller}" + (f"/r{replicate}" if replicate else "")


def trial_info(t: FrozenTrial) -> dict[str, Any]:
    """ehstune's record of a trial (metrics, margins, gains, feasibility, reason)."""
    return dict(t.user_attrs.get(INFO) or {})


def finite(d: dict[str, float]) -> dict[str, float | str | None]:
    """JSON-safe copy: ±inf become the strings "inf"/"-inf", NaN becomes None."""
    return {k: (v if math.isfinite(v) else None if math.isnan(v) else str(v)) for k, v in d.items()}


def unjson(v: float | str | None) -> float:
    """Inverse of :func:`finite` for one value."""
    return math.nan if v is None else float(v)


def info_record(ev: Evaluation, gains: Gains, governor: Governor | None = None) -> dict[str, Any]:
    """The info record of one evaluated gain set (with the reference governor it ran with,
    when one was on: ``governor``, its ``[governor]`` table)."""
    gov = {"governor": governor.model_dump()} if governor is not None and governor.on else {}
    return {
        **gov,
        "metrics": finite(ev.metrics),
        "margins": finite(ev.margins),
        "gains": gains.to_dict(),
        "feasible": ev.feasible,
        "diverged": ev.diverged,
        "reason": ev.reason,
        "duration_s": ev.duration_s,
    }


def counts(s: optuna.Study) -> tuple[int, int, int]:
    """(evaluated, running, feasible) trial counts of one controller's study (evaluated:
    :data:`EVALUATED`, which the ``trials`` target counts)."""
    trials = s.get_trials(deepcopy=False, states=(*EVALUATED, TrialState.RUNNING))
    done = [t for t in trials if t.state in EVALUATED]
    feas = sum(1 for t in done if trial_info(t).get("feasible"))
    return len(done), len(trials) - len(done), feas
