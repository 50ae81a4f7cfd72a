"""Validated numbers of candidate points: re-simulation on the validation set (issue 21).

:func:`validate` simulates every candidate on every scenario of the validation set
(:func:`~ehstune.decide.valset.validation_scenarios`), one
:func:`~ehstune.sim.simulation.run_batch` call per controller (its candidates × the scenarios),
then runs the worst-case searches of :mod:`ehstune.decide.worstcases` for the ``top`` candidates
of each controller and measures the rail-to-rail reversal rate, and reduces it all to one row per
candidate:

- ``val_<m>``: the requirements' ``statistic`` of metric ``m`` over the candidate's validation
  scenarios: the set's rows, plus the scenarios its worst-case searches found (one per searched
  metric, simulated on every metric like the set's rows); ``val_<m>_median`` their median,
  ``worst_<m>`` their maximum and ``worst_<m>_scenario`` where it is (JSON,
  :func:`~ehstune.decide.valset.scenario_record`). A diverged run counts as +inf.
- with ``untrackable = "exclude"``, scenarios whose flow ratio is above 1 (searched ones too)
  are left out of all of these; ``n_untrackable`` counts them (in both modes) and
  ``n_validation`` the scenarios the numbers are over.
- ``rail_reversal_hz``: reversals per second of the applied command (|Δu| ≥ 1.8·u_max between
  two samples, after ``t_skip``), from one full-rate run on the candidate's worst-saturation
  validation scenario (set or searched); its ``val_``, median and ``worst_`` are that number.
- ``diverged``: a run over those scenarios diverged; ``searched``: the searches ran.

With ``cache`` (a results directory), the per-scenario rows are kept in ``validation.parquet``
(:mod:`ehstune.decide.validationfile`) and reused for every candidate with the same key
(controller, replicate, trial, gains and governor); the file is rewritten after each step, so
an interrupted validation resumes. ``frame.attrs`` holds ``simulated`` (closed loops run by this
call), ``notes`` (one-line notes, e.g. a damaged cache recomputed), ``digest`` and ``times``
(step → (wall, CPU) seconds, for the steps ``set``, ``search`` and ``rail``).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
import zlib
from pathlib import Path

import numpy as np
import pandas as pd
from pydantic import ValidationError

from ..analysis.flowbudget import flow_ratios
from ..controllers import REGISTRY, Gains, get
from ..errors import ConfigError
from ..requirements import Requirements, ValidationConfig
from ..sim.governor import Governor
from ..sim.metrics import METRIC_NAMES, aggregate
from ..sim.scenarios import ScenarioSet
from ..sim.simulation import run_batch, trace_frame
from ..study import Study
from ..tune.recommended import trial_governor
from .validationfile import KEY_COLUMNS, VALIDATION_FILE, empty_cache, read_cache, write_cache
from .valset import (
    concat_sets,
    scenario_from_record,
    scenario_json,
    validation_scenarios,
    validation_seed,
)
from .valstats import Points, candidate_stats, empty_stats
from .worstcases import search_metrics, search_worst

__all__ = ["rail_reversal_rate", "validate", "validation_digest", "validation_scenarios"]

#: A rail-to-rail reversal: |Δu| ≥ 2·RAIL_SHARE·u_max in one sample (as the report's).
RAIL_SHARE = 0.9
Key = tuple[str, int, int, str]


def rail_reversal_rate(u: np.ndarray, dt: float, u_max: float) -> float:
    """Rail-to-rail reversals per second of the applied command ``u`` (N,) [V] every ``dt`` [s]."""
    u = np.asarray(u, dtype=np.float64)
    if u.size < 2:
        return math.nan
    return int(np.count_nonzero(np.abs(np.diff(u)) >= 2.0 * RAIL_SHARE * u_max)) / (
        (u.size - 1) * dt
    )


def candidate_gains(study: Study, row: pd.Series) -> tuple[Gains, Governor]:
    """The gains and governor of a candidate row (trials.parquet columns)."""
    c = str(row["controller"])
    if c not in REGISTRY:
        raise ConfigError("candidates", f"{c!r} is not a controller of this installation")
    spec = get(c)
    vals = {n: float(row[n]) for n in spec.gain_names if n in row.index and pd.notna(row[n])}
    try:
        g = spec.make_gains(vals, study.options(c))
    except (ValidationError, ValueError):
        raise ConfigError("candidates", f"{c} trial {row['trial']} has no valid gains") from None
    return g, trial_governor(study, row)


def gains_key(g: Gains, gov: Governor) -> str:
    """A short digest of a gain set and its governor (the cache key beside the trial)."""
    d = {"gains": g.to_dict(), "governor": gov.params() if gov.on else None}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def validation_digest(
    study: Study, scenarios: ScenarioSet, cfg: ValidationConfig, req: Requirements
) -> str:
    """What decides a cached row's values: the study's evaluation settings, the validation
    set, the search budget and seed, and which scenarios are excluded."""
    from ..tune.runner import evaluation_digest

    d = {
        "evaluation": evaluation_digest(study, scenarios),
        "seed": validation_seed(study, cfg),
        "worst": [cfg.worst_popsize, cfg.worst_maxiter],
        "untrackable": req.untrackable,
    }
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def search_seed(vseed: int, key: Key, metric: str) -> int:
    """The seed of one worst-case search: from the validation seed, the candidate and metric."""
    c, rep, trial, gk = key
    ent = [vseed, zlib.crc32(c.encode()), rep, trial + 1, int(gk[:8], 16)]
    ss = np.random.SeedSequence([*ent, METRIC_NAMES.index(metric)])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def _batch(
    study: Study, gains: list[Gains], govs: list[Governor], scen: ScenarioSet, record: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """run_batch of ``gains`` (behind ``govs``) × ``scen`` with the study's settings: metrics
    (G, S, M), diverged (G, S) and, with ``record``, the full-rate trace of each (g, 0)."""
    st = study
    b = run_batch(
        st.plant, gains, scen, st.simulation, st.reference,
        record=[(k, 0) for k in range(len(gains))] if record else (), decimation=1,
        sensors=st.sensors, hf_cutoff_hz=st.objectives.hf_cutoff_hz, governor=govs,
    )  # fmt: skip
    return b.metrics, b.diverged, b.traces


def _rows(key: Key, metrics: np.ndarray, div: np.ndarray, **cols: object) -> pd.DataFrame:
    """Cache rows of one candidate: metrics (N, M), diverged (N,), other columns."""
    n = metrics.shape[0]
    d: dict[str, object] = dict(zip(KEY_COLUMNS, key, strict=True))
    d.update({m: metrics[:, j] for j, m in enumerate(METRIC_NAMES)})
    d.update(diverged=div.astype(bool), rail_reversal_hz=np.full(n, math.nan), **cols)
    return pd.DataFrame({k: v if isinstance(v, np.ndarray) else [v] * n for k, v in d.items()})


class _Clock:
    """Wall and CPU seconds (this process, every thread) of the steps of a call."""

    def __init__(self) -> None:
        self.laps: dict[str, tuple[float, float]] = {}
        self._t = (time.perf_counter(), time.process_time())

    def lap(self, name: str) -> None:
        now = (time.perf_counter(), time.process_time())
        self.laps[name] = (now[0] - self._t[0], now[1] - self._t[1])
        self._t = now


class _Run:
    """The state of one :func:`validate` call: the cache frame and what was simulated."""

    def __init__(
        self, study: Study, scen: ScenarioSet, cfg: ValidationConfig, req: Requirements,
        path: Path | None, digest: str,
    ) -> None:  # fmt: skip
        self.study, self.scen, self.cfg, self.req = study, scen, cfg, req
        self.path, self.digest = path, digest
        raw, note = read_cache(path, digest) if path is not None else (None, None)
        self.raw = empty_cache() if raw is None else raw
        self.notes = [note] if note else []
        self.sims = 0
        self.vseed = validation_seed(study, cfg)
        self.exclude = req.untrackable == "exclude"
        self.excluded = flow_ratios(study, scen) > 1.0
        self.set_json = [scenario_json(scen, i) for i in range(len(scen))]
        self._index: dict[Key, np.ndarray] | None = None
        self._points: dict[Key, Points] = {}

    def save(self) -> None:
        if self.path is not None:
            write_cache(self.path, self.raw, self.digest)

    def rows(self, k: Key) -> pd.DataFrame:
        """The cache rows of candidate ``k`` (an index of the rows by key, rebuilt on change)."""
        if self._index is None:
            cols = [self.raw[c].tolist() for c in KEY_COLUMNS]
            index: dict[Key, list[int]] = {}
            for i, (c, r, t, gk) in enumerate(zip(*cols, strict=True)):
                index.setdefault((str(c), int(r), int(t), str(gk)), []).append(i)
            self._index = {k: np.array(v, dtype=np.int64) for k, v in index.items()}
        return self.raw.iloc[self._index.get(k, np.zeros(0, dtype=np.int64))]

    def points(self, k: Key) -> Points:
        """The validation points of ``k`` (kept until the cache frame changes)."""
        if k not in self._points:
            self._points[k] = Points(self.rows(k), self.set_json, self.excluded, self.study)
        return self._points[k]

    def changed(self) -> None:
        self._index = None
        self._points = {}

    def add(self, rows: pd.DataFrame) -> None:
        self.raw = pd.concat([self.raw, rows], ignore_index=True) if len(self.raw) else rows
        self.changed()

    def simulate_set(self, todo: list[tuple[Key, Gains, Governor]]) -> None:
        """Every candidate of ``todo`` (one controller) on every scenario: one batch."""
        n_s = len(self.scen)
        met, div, _ = _batch(self.study, [g for _, g, _ in todo], [v for *_, v in todo], self.scen)
        self.sims += len(todo) * n_s
        for a, (k, _, _) in enumerate(todo):
            old = self.rows(k)
            self.raw = self.raw.drop(old[old["source"].eq("set")].index).reset_index(drop=True)
            self.changed()
            rows = _rows(k, met[a], div[a], scenario=np.arange(n_s), source="set", scenario_json="")
            self.add(rows)

    def search(self, k: Key, g: Gains, gov: Governor) -> None:
        """The worst-case searches of one candidate that are not cached yet."""
        p = self.points(k)
        inc = p.included(False, self.exclude)
        use = np.flatnonzero(inc) if inc.any() else np.array([0])
        found: list[tuple[str, dict[str, object]]] = []
        for m in search_metrics(self.req):
            if f"search:{m}" in p.searches:
                continue
            jm = METRIC_NAMES.index(m)
            a = int(use[np.argmax(p.metrics[use, jm])])
            si = int(p.set_index[a])
            rec, from_start, n_ev = search_worst(
                self.study, g, gov, m, self.scen.subset([si]), float(p.metrics[a, jm]),
                self.cfg, search_seed(self.vseed, k, m), self.exclude,
            )  # fmt: skip
            self.sims += n_ev
            if from_start:  # a marker: the search ran, and found nothing worse than row si
                row = self.raw.loc[[p.row[a]]].copy()
                row["source"] = f"search:{m}"
                self.add(row.reset_index(drop=True))
            else:
                found.append((m, rec))
        if found:
            n_s = len(self.scen)
            sets = [scenario_from_record(rec, self.vseed, n_s) for _, rec in found]
            one = concat_sets(sets, self.vseed, keep_keys=True)
            met, div, _ = _batch(self.study, [g], [gov], one)
            self.sims += len(found)
            for q, (m, _) in enumerate(found):
                js = scenario_json(one, q)
                self.add(_rows(k, met[0, q : q + 1], div[0, q : q + 1], scenario=-1,
                               source=f"search:{m}", scenario_json=js))  # fmt: skip

    def measure_rail(self, k: Key, g: Gains, gov: Governor, searched: bool) -> bool:
        """Measure the rail-reversal rate on the candidate's worst-saturation scenario unless
        cached; whether something was simulated."""
        p = self.points(k)
        a = p.worst_saturation(p.included(searched, self.exclude))
        if a is None or not math.isnan(p.rail[a]):
            return False
        one = scenario_from_record(json.loads(p.json[a]))
        _, _, tr = _batch(self.study, [g], [gov], one, record=True)
        self.sims += 1
        f = trace_frame(tr[0])
        st = self.study.simulation
        u = f["u"].to_numpy()[f["t"].to_numpy() >= st.t_skip - 1e-12]
        rate = rail_reversal_rate(u, st.sample_time, self.study.plant.u_max)
        self.raw.loc[p.row[a], "rail_reversal_hz"] = rate
        self._points.pop(k, None)
        return True


def validate(
    study: Study,
    candidates: pd.DataFrame,
    scenarios: ScenarioSet,
    cfg: ValidationConfig,
    requirements: Requirements,
    cache: Path | None,
    searches: bool = True,
) -> pd.DataFrame:
    """Validated numbers of every candidate (module docstring): one row per candidate, in
    order, its columns first. ``requirements`` may have unfilled defaults (they are filled
    from the study); ``cache`` is the results directory of ``validation.parquet`` (None: no
    cache); ``searches=False`` runs no worst-case search: every candidate's numbers are over
    the set alone (``searched`` False), whatever searched rows the cache holds."""
    req = study.effective_requirements(requirements)
    cands = candidates.reset_index(drop=True)
    for col in ("controller", "trial"):
        if col not in cands.columns:
            raise ConfigError("candidates", f"column {col!r} is missing")
    reps = cands["replicate"].tolist() if "replicate" in cands.columns else [0] * len(cands)
    first: dict[Key, tuple[Gains, Governor]] = {}
    keys: list[Key] = []
    for i in range(len(cands)):
        row = cands.iloc[i]
        g, gov = candidate_gains(study, row)
        k = (str(row["controller"]), int(reps[i]), int(row["trial"]), gains_key(g, gov))
        keys.append(k)
        first.setdefault(k, (g, gov))
    path = None if cache is None else Path(cache) / VALIDATION_FILE
    run = _Run(study, scenarios, cfg, req, path, validation_digest(study, scenarios, cfg, req))
    controllers = list(dict.fromkeys(k[0] for k in first))
    n_s = len(scenarios)
    clock = _Clock()
    for c in controllers:  # 1. the set: one batch per controller
        todo = [(k, *gv) for k, gv in first.items() if k[0] == c]
        todo = [t for t in todo if run.rows(t[0])["source"].eq("set").sum() != n_s]
        if todo:
            run.simulate_set(todo)
            run.save()
    clock.lap("set")
    searched: set[Key] = set()
    j_min = METRIC_NAMES.index(req.minimise or study.objectives.names[0])
    for c in controllers if searches else ():  # 2. worst-case searches of the top candidates
        ranked = []
        for k in (k for k in first if k[0] == c):
            p = run.points(k)
            v = p.metrics[p.included(False, run.exclude), j_min]
            ranked.append((float(aggregate(v, req.statistic)) if v.size else math.inf, k))
        for _, k in sorted(ranked)[: cfg.top]:
            searched.add(k)
            n_before = run.sims
            run.search(k, *first[k])
            if run.sims != n_before:
                run.save()
    clock.lap("search")
    changed = [run.measure_rail(k, *gv, k in searched) for k, gv in first.items()]
    if any(changed):  # 3. rail-to-rail reversals
        run.save()
    clock.lap("rail")
    stats = {k: candidate_stats(run.points(k), k in searched, run.exclude, req.statistic)
             for k in first}  # fmt: skip
    out = cands.copy()
    for col in empty_stats():
        out[col] = pd.Series([stats[k][col] for k in keys], index=out.index)
    out.attrs.update(simulated=run.sims, notes=run.notes, digest=run.digest, times=clock.laps)
    return out
