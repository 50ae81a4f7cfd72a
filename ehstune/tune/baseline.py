"""The paper's gains as a fixed baseline evaluation stored beside each controller's study.

The baseline is not an optuna trial: the paper's BSMC η2 = 5e10 lies outside the default search
range, and an out-of-range enqueued trial could not be retried after a kill (optuna raises
"value isn't contained in the distribution") and was lost for good after a Ctrl-C. It is the
study user attribute :data:`BASELINE` of ``<study>/<controller>``, written once, idempotently,
before the first round and recomputed by any later run while it is missing, so no kill, retry
or resume can lose it.

Its gains are the paper's value of every gain the paper defines, even where the study fixes that
gain to another value; a gain the paper does not define takes the study's fixed value, else the
controller's default. A controller without paper gains has no baseline.
"""

from __future__ import annotations

from typing import Any

import optuna

from ..analysis.stability import PerturbationBounds
from ..controllers import Gains, get
from ..sim.scenarios import ScenarioSet
from ..study import Study
from .clock import Clock
from .evaluation import evaluate_batch
from .records import finite, info_record

#: Study user attribute holding the baseline record (an info record plus ``kind``, ``values``
#: and ``constraints``).
BASELINE = "ehstune:baseline"


def baseline_gains(study: Study, controller: str) -> Gains | None:
    """The baseline gains of ``controller`` in ``study``, or None without paper gains."""
    spec = get(controller)
    if spec.paper is None:
        return None
    values = dict(spec.paper)
    for name, r in study.ranges(controller).items():
        if name not in values and r.fixed:
            values[name] = r.low
    return spec.make_gains(values, study.options(controller))


def ensure_baselines(
    study: Study,
    studies: dict[str, optuna.Study],
    scenarios: ScenarioSet,
    bounds: PerturbationBounds,
    clock: Clock | None = None,
) -> list[str]:
    """Evaluate and store the baseline of each controller that has paper gains but no baseline
    record yet; returns the controllers evaluated now (``clock``: their evaluation time)."""
    done = []
    for c, s in studies.items():
        if BASELINE in s.user_attrs:
            continue
        gains = baseline_gains(study, c)
        if gains is None:
            continue
        (ev,) = evaluate_batch(study, c, [gains], scenarios, bounds, None, clock)
        record = {
            "kind": "paper",
            **info_record(ev, gains, study.governor),
            "values": list(ev.values),
            "constraints": finite(ev.constraints),
        }
        s.set_user_attr(BASELINE, record)
        done.append(c)
    return done


def baseline_record(s: optuna.Study) -> dict[str, Any] | None:
    """The stored baseline record of one controller's study, if any."""
    rec = s.user_attrs.get(BASELINE)
    return dict(rec) if isinstance(rec, dict) else None
