"""Re-simulating a stored trial of a results directory, without exporting it first.

``ehstune simulate RESULTS_DIR --trial N|recommended`` picks one trial's gains from
``trials.parquet`` (:func:`stored_trial`) and simulates them over the scenario set stored with
the results (:func:`resimulate`), with the study's plant, grid, sensors and objectives as
stored in ``study.json``. Trial numbers are optuna's, counted per controller, so a study of
several controllers needs the controller named; ``recommended`` is the trial the report
recommends (:func:`ehstune.tune.recommended.trial_gains`). A trial of a study with a reference
governor runs behind the governor it was tuned with
(:func:`ehstune.tune.recommended.trial_governor`).

``--on STUDY.toml`` (:func:`resimulate` with ``on``) runs the same gains, and governor, with
another study's plant, grid, sensors, reference and scenario set instead: how gains tuned on
one case do on another. ``--no-governor`` switches a governor off (the same gains on θd).
"""

from __future__ import annotations

from dataclasses import dataclass

import pandas as pd

from ..controllers import Gains
from ..errors import ConfigError
from ..sim.governor import OFF, Governor
from ..sim.simulation import SimulationResult, simulate_study
from ..study import Study
from .pareto import NoFeasibleTrial
from .recommended import trial_gains, trial_governor
from .results import BASELINE_STATE, Results

#: The ``--trial`` value that names the recommended trial.
RECOMMENDED = "recommended"


@dataclass(frozen=True)
class StoredTrial:
    """One trial of a results directory, with its gains ready to simulate."""

    results: Results
    controller: str
    trial: int  # optuna trial number in the controller's study; -1 for the paper baseline
    recommended: bool  # picked as the recommended trial
    gains: Gains
    row: pd.Series  # the trial's row of trials.parquet

    @property
    def governor(self) -> Governor:
        """The reference governor the trial ran with (the study's, with its tuned values)."""
        return trial_governor(self.results.study, self.row)

    def describe(self, on: Study | None = None, governor: bool = True) -> str:
        """One line: where the gains come from and what they are simulated on."""
        how = " (recommended)" if self.recommended else ""
        paper = " (the paper baseline)" if bool(self.row.get("is_paper", False)) else ""
        if on is None:
            where = f"re-simulated over the {len(self.results.scenarios)} stored scenario(s)"
        else:
            where = f"simulated on study {on.name} ({on.uncertainty.size()} scenario(s))"
        off = ", governor off" if not governor and self.governor.on else ""
        head = f"{self.results.path}: {self.controller} trial {self.trial}{how}{paper}"
        return f"{head}, {where}{off}"


def _controller(res: Results, controller: str | None) -> str:
    ctrls = list(res.study.study.controllers)
    if controller is None:
        if len(ctrls) == 1:
            return ctrls[0]
        raise ConfigError(
            "controller",
            f"study {res.study.name} tuned {', '.join(ctrls)}: name one "
            "(trial numbers are counted per controller)",
        )
    if controller not in ctrls:
        raise ConfigError(
            "controller", f"{controller!r} is not a controller of study {res.study.name}"
        )
    return controller


def stored_trial(
    res: Results, controller: str | None, trial: int | str = RECOMMENDED
) -> StoredTrial:
    """The gains of ``controller``'s trial ``trial`` (a number or ``"recommended"``).

    ``controller`` may be None when the study has one. Raises a one-line :class:`ConfigError`
    for an unknown controller or trial, a trial that did not complete (FAIL, RUNNING, …) or
    diverged in tuning, and a controller with no feasible trial to recommend.
    """
    c = _controller(res, controller)
    rows = res.controller_trials(c)
    rec = trial == RECOMMENDED
    if not rec:
        if isinstance(trial, bool) or not isinstance(trial, int):
            raise ConfigError("trial", f"expected a trial number or {RECOMMENDED!r}, got {trial!r}")
        hit = rows[rows["trial"] == trial]
        if hit.empty:
            known = sorted(int(t) for t in rows["trial"])
            span = f" (it has {known[0]} to {known[-1]})" if known else " (it has none)"
            raise ConfigError("trial", f"{c} has no trial {trial}{span}")
        r = hit.iloc[0]
        why = f": {r['reason']}" if str(r["reason"]) else ""
        if r["state"] not in ("COMPLETE", BASELINE_STATE):
            raise ConfigError(
                "trial", f"{c} trial {trial} is {r['state']}{why}; nothing to re-simulate"
            )
        if bool(r["diverged"]):
            raise ConfigError("trial", f"{c} trial {trial} diverged during tuning{why}")
    try:
        n, gains = trial_gains(res, c, None if rec else int(trial))
    except NoFeasibleTrial as err:
        raise ConfigError("trial", f"{c} has no trial to recommend: {err}") from None
    row = rows[rows["trial"] == n].iloc[0]
    return StoredTrial(res, c, n, rec, gains, row)


def resimulate(
    trial: StoredTrial, on: Study | None = None, governor: bool = True
) -> SimulationResult:
    """``trial``'s gains over the scenario set stored with its results (the study's settings,
    the trial's governor), or with the settings and scenario set of the study ``on``;
    ``governor=False``: with the governor off (the law tracks θd)."""
    res = trial.results
    study, scen = (res.study, res.scenarios) if on is None else (on, None)
    gov = trial.governor if governor else OFF
    return simulate_study(study, trial.controller, trial.gains, scenarios=scen, governor=gov)
