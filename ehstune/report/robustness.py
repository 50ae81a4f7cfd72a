"""How far to trust a point: its worst case in the box, the share of the box where it meets a
tracking target, and what the stability certificates of the study cover.

- **Worst case**: ``worst_<controller>.json`` as written by ``ehstune worst`` (its ``trial``,
  ``gains``, ``objective``, ``value``, ``study_max``). A file for another trial, other gains
  or another objective is stale. With ``compute=True`` a missing or stale file is replaced by
  a fresh :func:`~ehstune.analysis.worst.find_worst` search (the command's defaults).
- **Target share**: a scrambled Sobol sample of the factor box (seeded by the study's seed),
  simulated in one :func:`~ehstune.sim.simulation.run_batch` call; the share of scenarios with
  ``rms_error_deg`` ≤ the target and its 95 % Wilson interval (a diverged run misses).
- **Certificates**: per controller, the completed trials whose enforced checks all hold and
  which diverged in simulation anyway.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import qmc

from ..analysis.stability import certificate_of, checks_of
from ..analysis.worst import worst_file
from ..controllers import REGISTRY, Gains
from ..errors import EhstuneError
from ..sim.factors import factor_box
from ..sim.governor import Governor
from ..sim.metrics import METRIC_NAMES
from ..sim.simulation import run_batch
from ..tune import resultsfiles
from ..tune.results import EVALUATED_STATES
from .data import ReportData, _enforced

#: z of a two-sided 95 % interval.
Z95 = 1.959963984540054


@dataclass(frozen=True)
class WorstCase:
    """The box worst case of one point; ``status`` ok | computed | missing | stale | failed |
    unreadable (a damaged file: ``note`` is "FILE: why"; never searched anew over it)."""

    controller: str
    trial: int
    status: str
    objective: str
    value: float = math.nan  # worst of ``objective`` found (inf: diverged)
    study_max: float = math.nan  # worst over the study's set, as the search recorded it
    source: str = ""  # "search" or "study set #i"
    scenario: dict[str, Any] | None = None
    note: str = ""  # why stale / failed, in words
    record: dict[str, Any] | None = None  # a new search's worst_<controller>.json, to write


def _num(v: object) -> float:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


def _same_gains(a: object, b: dict[str, float]) -> bool:
    if not isinstance(a, dict) or set(a) != set(b):
        return False
    return all(math.isclose(_num(a[k]), b[k], rel_tol=1e-9, abs_tol=0.0) for k in b)


def _same_governor(recorded: object, governor: Governor) -> bool:
    if not governor.on:
        return recorded is None
    return _same_gains(recorded, governor.params())


def read_worst(
    d: ReportData, controller: str, trial: int, gains: Gains, governor: Governor | None = None
) -> WorstCase:
    """``worst_<controller>.json`` of ``d``'s directory checked against ``trial``/``gains`` and
    the reference ``governor`` the trial ran behind (default the study's)."""
    obj = d.objectives[0]
    try:
        w = resultsfiles.read_worst(d.path, controller)
    except resultsfiles.UnreadableFile as err:
        return WorstCase(controller, trial, "unreadable", obj, note=f"{err.file}: {err.why}")
    if w is None:
        return WorstCase(controller, trial, "missing", obj, note=f"no {worst_file(controller)}")
    name = worst_file(controller)
    why = []
    if w.get("trial") != trial:
        why.append(f"it records trial {w.get('trial')}, not {trial}")
    elif not _same_gains(w.get("gains"), gains.to_dict()):
        why.append(f"its gains are not those of trial {trial}")
    elif not _same_governor(w.get("governor"), d.study.governor if governor is None else governor):
        why.append(f"its reference governor is not that of trial {trial}")
    if w.get("objective") != obj:
        why.append(f"it maximises {w.get('objective')}, not {obj}")
    if why:
        return WorstCase(controller, trial, "stale", obj, note=f"{name}: " + "; ".join(why))
    value = math.inf if w.get("diverged") else _num(w.get("value"))
    return WorstCase(
        controller,
        trial,
        "ok",
        obj,
        value,
        _num(w.get("study_max")) if w.get("study_max") is not None else math.inf,
        str(w.get("source", "")),
        w.get("scenario") if isinstance(w.get("scenario"), dict) else None,
    )


def worst_case(
    d: ReportData,
    controller: str,
    trial: int,
    gains: Gains,
    compute: bool,
    governor: Governor | None = None,
) -> WorstCase:
    """The cached worst case of a point, searched anew when missing or stale and ``compute``
    (behind ``governor``, the trial's; default the study's).

    A new search is not written here: its result rides on the :class:`WorstCase`
    (``result``) and the report writes ``worst_<controller>.json`` together with its other
    files (:func:`ehstune.report.render.write_report`), so a report that fails writes nothing.
    """
    got = read_worst(d, controller, trial, gains, governor)
    if got.status in ("ok", "unreadable") or not compute:  # a damaged file is shown, not replaced
        return got
    from ..analysis.worst import find_worst

    try:
        w = find_worst(d.study, gains.kind, gains, None, scenarios=d.scenarios, governor=governor)
    except (EhstuneError, ValueError) as err:
        return WorstCase(controller, trial, "failed", got.objective, note=f"{got.note}; {err}")
    note = f"{got.note}: searched by this report and written to {worst_file(controller)}"
    return WorstCase(
        controller,
        trial,
        "computed",
        w.objective,
        w.value,
        w.study_max,
        w.source,
        w.scenario,
        note,
        w.to_record(trial),
    )


@dataclass(frozen=True)
class TargetShare:
    """Share of ``n`` box scenarios where RMS error ≤ ``target_deg``, with a 95 % interval."""

    target_deg: float
    n: int
    hits: int
    diverged: int
    low: float
    high: float
    factors: tuple[str, ...]

    @property
    def share(self) -> float:
        return self.hits / self.n


def wilson_interval(hits: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial share ``hits``/``n``."""
    if n <= 0:
        return math.nan, math.nan
    p = hits / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def box_sample(d: ReportData, n: int) -> tuple[np.ndarray, tuple[str, ...]]:
    """(n, D) scrambled Sobol points of the study's factor box, seeded by the study's seed."""
    box = factor_box(d.study.uncertainty)
    if len(box) == 0:
        return np.zeros((0, 0)), ()
    with warnings.catch_warnings():  # n need not be a power of two
        warnings.simplefilter("ignore", UserWarning)
        u = qmc.Sobol(len(box), scramble=True, seed=d.study.study.seed).random(n)
    lo, hi = np.array(box.bounds).T
    return qmc.scale(u, lo, hi), box.names


def target_share(
    d: ReportData, gains: Gains, governor: Governor | None = None
) -> TargetShare | None:
    """:class:`TargetShare` of ``gains`` (behind ``governor``, default the study's) for
    ``[report] target_rms_deg`` (None when unset or the box has no free factor)."""
    cfg = d.study.report
    if cfg.target_rms_deg is None:
        return None
    pts, names = box_sample(d, cfg.target_samples)
    if not names:
        return None
    st = d.study
    scen = factor_box(st.uncertainty).scenarios(pts, "target")
    b = run_batch(
        st.plant, [gains], scen, st.simulation, st.reference,
        sensors=st.sensors, hf_cutoff_hz=st.objectives.hf_cutoff_hz, governor=governor,
    )  # fmt: skip
    rms = b.metrics[0][:, METRIC_NAMES.index("rms_error_deg")]
    ok = np.isfinite(rms) & (rms <= cfg.target_rms_deg) & ~b.diverged[0]
    hits = int(ok.sum())
    lo, hi = wilson_interval(hits, len(scen))
    return TargetShare(cfg.target_rms_deg, len(scen), hits, int(b.diverged[0].sum()), lo, hi, names)


@dataclass(frozen=True)
class CertificateCount:
    """Completed trials of one controller that pass ``basis`` and of those, how many diverged.

    ``basis`` is the enforced checks, or the certificate when the mode enforces none; empty
    when the controller has no stability check (simulation only).
    """

    controller: str
    basis: tuple[str, ...]
    enforced: bool
    passing: int
    diverged: int


def certificate_counts(d: ReportData) -> dict[str, CertificateCount]:
    """Per controller: trials that pass their checks, and those that diverged anyway."""
    out = {}
    for c, r in d.controllers.items():
        enforced = _enforced(c, d.study.stability.constraint) or ()
        known = c in REGISTRY
        basis = enforced or (certificate_of(c) if known else ())
        if not known or not checks_of(c):
            basis = ()
        t = r.trials
        done = t[t["state"].isin(EVALUATED_STATES)] if len(t) else t
        if not basis or not len(done):
            out[c] = CertificateCount(c, basis, bool(enforced), 0, 0)
            continue
        cols = [f"margin_{k}" for k in basis]
        if not set(cols) <= set(done.columns):
            out[c] = CertificateCount(c, basis, bool(enforced), 0, 0)
            continue
        m = done[cols].astype(float).to_numpy()
        passing = np.all(m > 0.0, axis=1)
        div = done["diverged"].astype(bool).to_numpy()
        out[c] = CertificateCount(
            c, basis, bool(enforced), int(passing.sum()), int((passing & div).sum())
        )
    return out
