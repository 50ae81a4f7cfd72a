"""Which trial an export takes from a results directory: the ``--pick`` of ``ehstune export``.

``decided`` (the point of a current ``decision.json``, :mod:`ehstune.decide`, replicate
included; ``recommended`` when there is none or it deploys another controller),
``recommended`` (the ``[report]`` rule on the controller's feasible front), ``trial:N`` or
``best:<metric>`` (the feasible trial with the smallest stored aggregate of that metric).

With ``[study] replicates`` every replicate is its own optuna study, numbered from trial 0, so
a trial number alone does not name a trial: ``@rR`` names the replicate (``trial:7@r1``;
``r0`` is the study's own run). ``trial:N`` without it is refused when more than one replicate
has a trial N; ``recommended`` and ``best:<metric>`` without it pick in replicate 0.
"""

from __future__ import annotations

import re
from typing import Any

from ..errors import ConfigError
from ..sim.metrics import METRIC_NAMES
from ..tune.results import Results
from .manifest import ExportError

_REPLICATE = re.compile(r"^(?P<base>.+)@r(?P<r>[0-9]+)$")


def _expected(pick: str) -> ConfigError:
    return ConfigError(
        "pick",
        f"expected decided, recommended, trial:N or best:<{'|'.join(METRIC_NAMES)}>, each but "
        f"decided optionally followed by @rR (a replicate), got {pick!r}",
    )


def split_replicate(pick: str) -> tuple[str, int | None]:
    """``trial:7@r1`` → (``trial:7``, 1); without ``@rR`` → (pick, None)."""
    m = _REPLICATE.match(pick)
    return (m["base"], int(m["r"])) if m else (pick, None)


def parse_pick(pick: str) -> tuple[str, Any]:
    """``decided`` | ``recommended`` | ``trial:N`` | ``best:<metric>`` (the last three with an
    optional ``@rR``) → (kind, argument); ConfigError otherwise."""
    base, rep = split_replicate(pick)
    if base in ("recommended", "decided"):
        if base == "decided" and rep is not None:
            raise _expected(pick)
        return base, None
    kind, sep, arg = base.partition(":")
    if sep and kind == "trial" and arg.isdigit():
        return "trial", int(arg)
    if sep and kind == "best" and arg in METRIC_NAMES:
        return "best", arg
    raise _expected(pick)


def decided_point(results: Results, controller: str | None) -> tuple[str, str]:
    """(controller, pick) of the ``decided`` pick: the current ``decision.json``'s point
    (``trial:N@rR``) when it deploys ``controller`` (or any, with ``controller`` None); else
    ``recommended``. ExportError when ``controller`` is None and there is no deployed point."""
    from ..decide.run import current_decision
    from ..tune.resultsfiles import UnreadableFile

    try:
        dec = current_decision(results.path)
    except UnreadableFile as err:
        raise ExportError(f"{results.path}: {err}") from None
    if dec is not None and dec.controller is not None:
        if controller is None or controller == dec.controller:
            return dec.controller, f"trial:{dec.trial}@r{dec.replicate or 0}"
    if controller is None:
        why = "deploys nothing" if dec is not None else "is missing or stale (run `ehstune decide`)"
        raise ExportError(f"{results.path}: decision.json {why}; give --controller")
    return controller, "recommended"


def _replicates(results: Results, controller: str, trial: int | None = None) -> list[int]:
    t = results.controller_trials(controller, None)
    if trial is not None:
        t = t[t["trial"] == trial]
    return sorted({int(r) for r in t["replicate"]})


def pick_point(results: Results, controller: str, pick: str) -> tuple[int, int]:
    """(trial number, replicate) of ``controller`` chosen by ``pick`` (module docstring)."""
    from ..tune.pareto import (  # pymoo: only --pick needs it
        NoFeasibleTrial,
        feasible_trials,
        recommend,
    )

    kind, arg = parse_pick(pick)
    _, rep = split_replicate(pick)
    if kind == "trial" and rep is None:
        reps = _replicates(results, controller, int(arg))
        if len(reps) > 1:
            raise ExportError(
                f"{results.path}: --pick {pick} is ambiguous: {controller} has a trial {arg} in "
                f"replicates {', '.join(map(str, reps))}; name one, e.g. --pick {pick}@r{reps[0]}"
            )
        rep = reps[0] if reps else 0
    rep = 0 if rep is None else rep
    trials = results.controller_trials(controller, rep)
    if trials.empty:
        if rep and _replicates(results, controller):
            have = ", ".join(f"r{r}" for r in _replicates(results, controller))
            raise ExportError(f"{results.path}: {controller} has no replicate {rep} ({have})")
        raise ExportError(f"{results.path}: no trials of {controller}")
    if kind == "trial":
        return int(arg), rep
    if kind == "best":
        feas = feasible_trials(trials, [arg])
        if feas.empty:
            raise ExportError(f"{results.path}: no feasible {controller} trial to pick from")
        best = feas.sort_values([arg, "trial"], kind="stable").iloc[0]
        return int(best["trial"]), rep
    objectives = list(results.study.objectives.names)
    try:
        return recommend(trials, objectives, results.study.report), rep
    except NoFeasibleTrial as err:
        raise ExportError(f"{results.path}: {controller}: {err}") from None
