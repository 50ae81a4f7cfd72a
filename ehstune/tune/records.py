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


def study_name(study: Study, controller: str) -> str:
    """Name of the optuna study of ``controller``: ``<study>/<controller>``."""
    return f"{study.name}/{controller}"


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
    """(complete, running, feasible) trial counts of one controller's study."""
    trials = s.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.RUNNING))
    done = [t for t in trials if t.state == TrialState.COMPLETE]
    feas = sum(1 for t in done if trial_info(t).get("feasible"))
    return len(done), len(trials) - len(done), feas
