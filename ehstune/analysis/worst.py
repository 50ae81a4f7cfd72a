"""Worst-case scenario mining (issue 7): the point of the uncertainty box that maximises an
objective for one gain set.

The search space is the study's uncertainty box (:mod:`ehstune.sim.factors`: leakage scale,
friction, constant δ_f, relative parametric errors). The search is scipy's
``differential_evolution`` with ``vectorized=True``, so each generation is one
:func:`ehstune.sim.simulation.run_batch` call over the whole population. The initial population is a
Latin hypercube. With ``include_study`` the study's own in-box scenarios are added to it. DE's
selection is greedy, so the result is then at least as bad as each of them. The full scenario
set, including switching and out-of-box entries, is also simulated once. If one of its scenarios
is worse than the search's best, it is reported as the worst. A diverged run counts as
the worst possible value. :func:`append_fixed` writes a found scenario as
``[[uncertainty.fixed]]`` into a copy of the study file, for the next round of tuning.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from scipy.optimize import differential_evolution
from scipy.stats import qmc

from ..controllers import Gains
from ..errors import ConfigError, EhstuneError
from ..fileio import atomic_write_text, check_output, check_target, name_part
from ..inputfiles import MAX_INPUT_BYTES, parse_toml, read_text
from ..sim.factors import factor_box
from ..sim.governor import Governor
from ..sim.metrics import METRIC_NAMES
from ..sim.scenarios import ScenarioSet
from ..sim.simulation import run_batch
from ..study import Study, parse_study
from .flowbudget import flow_ratios

#: Finite stand-in for +inf (a diverged run) inside the optimiser.
DIVERGED_VALUE = 1e12


def worst_file(controller: str) -> str:
    """``worst_<controller>.json``: the file of a results directory for one controller."""
    return f"worst_{name_part(controller)}.json"


@dataclass(frozen=True)
class WorstResult:
    """The worst scenario found for one gain set and objective."""

    controller: str
    objective: str
    gains: dict[str, float]
    scenario: dict[str, Any]  # ScenarioSet.record of the worst scenario
    value: float  # objective there (+inf when diverged)
    source: str  # "search" or "study set #<i>"
    search_value: float  # best value of the search alone
    study_max: float  # worst value over the study's scenario set
    study_argmax: int
    n_evaluations: int  # simulated scenarios, search and study set together
    generations: int
    elapsed_s: float
    history: list[float] = field(default_factory=list)  # best value after each generation
    governor: dict[str, float] | None = None  # the reference governor's parameters, when on

    def fixed_entry(self) -> dict[str, Any]:
        """The scenario as a ``[[uncertainty.fixed]]`` mapping."""
        s = self.scenario
        d = {k: s[k] for k in ("leakage_scale", "friction", "delta_f_before", "delta_f_after")}
        if s["switch_time"] is not None:
            d["switch_time"] = s["switch_time"]
        if s["relative"]:
            d["relative"] = dict(s["relative"])
        return d

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form; non-finite values become ``None``."""

        def fin(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        return {
            "controller": self.controller,
            "objective": self.objective,
            "gains": self.gains,
            "scenario": self.scenario,
            "value": fin(self.value),
            "diverged": not math.isfinite(self.value),
            "source": self.source,
            "search_value": fin(self.search_value),
            "study_max": fin(self.study_max),
            "study_argmax": self.study_argmax,
            "n_evaluations": self.n_evaluations,
            "generations": self.generations,
            "elapsed_s": round(self.elapsed_s, 3),
            "history": [fin(v) for v in self.history],
            **({"governor": self.governor} if self.governor is not None else {}),
        }

    def to_record(self, trial: int | None = None) -> dict[str, Any]:
        """The ``worst_<controller>.json`` object: ``trial`` (of the gains), then to_dict."""
        return {"trial": trial, **self.to_dict()}

    def save(self, path: str | Path, trial: int | None = None) -> Path:
        """Write :meth:`to_record` as JSON to the file ``path`` atomically."""
        text = json.dumps(self.to_record(trial), indent=2, allow_nan=False) + "\n"
        return atomic_write_text(path, text)

    def to_text(self) -> str:
        s = self.scenario
        rel = ", ".join(f"{k} {v:+.3f}" for k, v in s["relative"].items())
        sw = (
            ""
            if s["switch_time"] is None
            else f" → {s['delta_f_after']:+.3f} at {s['switch_time']:g} s"
        )
        return "\n".join(
            [
                f"{self.controller}: worst {self.objective} = {self.value:.6g} ({self.source}); "
                f"search best {self.search_value:.6g}, study set max {self.study_max:.6g} "
                f"(#{self.study_argmax})",
                f"  scenario: leakage_scale {s['leakage_scale']:.4f}, friction "
                f"{s['friction']:.3f} rad/s², delta_f {s['delta_f_before']:+.4f}{sw}"
                + (f", relative {rel}" if rel else ""),
                f"  {self.generations} generations, {self.n_evaluations} simulated scenarios, "
                f"{self.elapsed_s:.1f} s",
            ]
        )


def write_worst(results_dir: str | Path, result: WorstResult, trial: int | None = None) -> Path:
    """Write ``result`` as ``worst_<controller>.json`` into ``results_dir``."""
    return result.save(Path(results_dir) / worst_file(result.controller), trial)


class WorstOptions(BaseModel):
    """Search settings of :func:`find_worst`, validated on construction.

    ``popsize`` individuals per free factor (scipy's convention) over ``maxiter`` generations;
    ``objective`` None means the study's first.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    objective: str | None = None
    seed: int = Field(0, ge=0, le=2**32 - 1)
    popsize: int = Field(10, ge=1, le=1000)
    maxiter: int = Field(30, ge=1, le=100_000)
    include_study: bool = True

    @model_validator(mode="after")
    def _check(self) -> WorstOptions:
        if self.objective is not None and self.objective not in METRIC_NAMES:
            raise ValueError(
                f"objective must be one of {', '.join(METRIC_NAMES)} (got {self.objective!r})"
            )
        return self

    @classmethod
    def of(cls, **values: Any) -> WorstOptions:
        """Construct, turning a validation error into :class:`ConfigError` naming the option."""
        try:
            return cls(**values)
        except ValidationError as err:
            first = err.errors()[0]
            key = str(first["loc"][0]) if first["loc"] else "objective"
            msg = first["msg"].removeprefix("Value error, ").removeprefix("objective ")
            shown = "" if key == "objective" else f" (got {first['input']!r})"
            raise ConfigError(key, msg + shown) from None


def find_worst(
    study: Study,
    controller: str,
    gains: Gains,
    objective: str | None = None,
    seed: int = 0,
    popsize: int = 10,
    maxiter: int = 30,
    include_study: bool = True,
    scenarios: ScenarioSet | None = None,
    governor: Governor | None = None,
    exclude_untrackable: bool = False,
) -> WorstResult:
    """Search the uncertainty box for the scenario maximising ``objective`` for ``gains``.

    The search settings are those of :class:`WorstOptions` (validated: ConfigError naming
    ``popsize``, ``maxiter``, ``seed`` or ``objective``); ``scenarios`` defaults to the
    study's set; ``governor`` (default the study's ``[governor]``) is the reference governor
    in front of the law (a stored trial's: :func:`ehstune.tune.recommended.trial_governor`).
    With ``exclude_untrackable`` an untrackable scenario (flow ratio above 1,
    :func:`ehstune.analysis.flowbudget.flow_ratios`) scores −1, below every metric, in the
    search and in the study set, so the result is the worst trackable scenario (as the
    decision's searches score them); a set with no trackable scenario reports −1 there.
    """
    opts = WorstOptions.of(
        objective=objective,
        seed=seed,
        popsize=popsize,
        maxiter=maxiter,
        include_study=include_study,
    )
    if gains.kind != controller:
        raise ValueError(f"gains are for {gains.kind}, not {controller}")
    name = opts.objective or study.objectives.names[0]
    seed, popsize, maxiter = opts.seed, opts.popsize, opts.maxiter
    col = METRIC_NAMES.index(name)
    box = factor_box(study.uncertainty, study.sensors.delay_samples)
    if len(box) == 0:
        raise EhstuneError("the uncertainty box has no free factor (every range is a point)")
    scen = study.scenario_set() if scenarios is None else scenarios
    gov = study.governor if governor is None else governor
    t0 = time.perf_counter()
    n_eval = 0

    def values(s: ScenarioSet) -> np.ndarray:
        nonlocal n_eval
        n_eval += len(s)
        res = run_batch(
            study.plant, [gains], s, study.simulation, study.reference,
            sensors=study.sensors, hf_cutoff_hz=study.objectives.hf_cutoff_hz, governor=gov,
        )  # fmt: skip
        v = res.metrics[0][:, col]
        if exclude_untrackable:
            v = np.where(flow_ratios(study, s) > 1.0, -1.0, v)
        return v

    def negative(x: np.ndarray) -> np.ndarray:  # x: (D, S) → (S,), minimised by DE
        v = values(box.scenarios(np.asarray(x).T, "worst"))
        return -np.minimum(v, DIVERGED_VALUE)

    rng = np.random.default_rng(seed)
    lo, hi = np.array(box.bounds).T
    init = qmc.scale(
        qmc.LatinHypercube(len(box), seed=rng).random(max(5, popsize * len(box))), lo, hi
    )
    pts, inside = box.points(scen)
    if include_study and inside.any():
        init = np.vstack([init, pts[inside]])
    history: list[float] = []

    def record(intermediate_result: Any) -> None:  # scipy passes an OptimizeResult
        history.append(-float(intermediate_result.fun))

    out = differential_evolution(
        negative,
        list(box.bounds),
        maxiter=maxiter,
        init=init,
        rng=rng,
        vectorized=True,
        updating="deferred",
        polish=False,
        tol=1e-4,
        callback=record,
    )
    best = box.scenarios(np.asarray(out.x)[None, :], "worst")
    search_value = -float(out.fun)
    study_vals = values(scen)
    i_max = int(np.argmax(np.minimum(study_vals, DIVERGED_VALUE)))
    study_max = float(study_vals[i_max])
    if math.isfinite(search_value) and search_value >= DIVERGED_VALUE:
        search_value = math.inf
    worse = study_max > search_value
    return WorstResult(
        controller=controller,
        objective=name,
        gains=gains.to_dict(),
        scenario=scen.record(i_max) if worse else best.record(0),
        value=study_max if worse else search_value,
        source=f"study set #{i_max}" if worse else "search",
        search_value=search_value,
        study_max=study_max,
        study_argmax=i_max,
        n_evaluations=n_eval,
        generations=int(out.nit),
        elapsed_s=time.perf_counter() - t0,
        history=history,
        governor=gov.params() if gov.on else None,
    )


def _toml_value(v: Any) -> str:
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    x = float(v)
    if not math.isfinite(x):
        raise ValueError("a fixed scenario needs finite values")
    return repr(x)


def _parse_toml(text: str, source: str) -> Study:
    return parse_study(parse_toml(text, source), source)


def check_append_target(path: str | Path) -> tuple[Path, str, Study]:
    """The study copy ``path`` that :func:`append_fixed` would rewrite, its text and study.

    Refused (FileWriteError / ConfigError, one line) unless ``path`` is an existing, writable
    regular file (no symlink, not a file of a results or export directory) that the study
    loader accepts: at most :data:`~ehstune.inputfiles.MAX_INPUT_BYTES`, UTF-8, a valid study.
    Called before a search, so a file that could not be rewritten costs no search.
    """
    p = Path(path)
    if not p.exists() and not p.is_symlink():
        raise ConfigError("path", f"{p} does not exist (copy the study file there first)")
    check_output(p, what="worst --append")
    text = read_text(p, "study file")
    return p, text, _parse_toml(text, str(p))


def append_fixed(path: str | Path, entries: list[dict[str, Any]], comment: str = "") -> Study:
    """Append ``entries`` as ``[[uncertainty.fixed]]`` tables to the study file ``path``.

    ``path`` must be an existing study file, normally a copy of the original. The file is
    validated before it is replaced (atomically, never through a symlink): if the result is
    invalid, ConfigError is raised and the file is unchanged. Returns the new study.
    """
    p, old, _ = check_append_target(path)
    blocks = []
    for e in entries:
        lines = [f"# {' '.join(comment.split())}"] if comment else []
        lines.append("[[uncertainty.fixed]]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in e.items()]
        blocks.append("\n".join(lines))
    new = old.rstrip("\n") + "\n\n" + "\n\n".join(blocks) + "\n"
    if len(new.encode("utf-8")) > MAX_INPUT_BYTES:  # the loader would refuse the result
        raise ConfigError(
            "path", f"{p}: appending would pass the study file limit of {MAX_INPUT_BYTES} bytes"
        )
    study = _parse_toml(new, str(p))  # validate before the file changes
    check_target(p)
    atomic_write_text(p, new)
    return study
