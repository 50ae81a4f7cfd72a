"""Metrics split by phase: before and after the δ_f switch, without and with the load step.

Two partitions of the metric window [t_skip, T) of every scenario (SPEC §4, §5, §10):

- ``df_before`` / ``df_after``: samples with t_k < t_switch and t_k ≥ t_switch;
- ``load_off`` / ``load_on``: samples with t_k < t_L and t_k ≥ t_L (a scenario without a
  load torque, T_L = 0, is ``load_off`` throughout).

A sample belongs to the phase of the interval it starts, the rule by which the kernel applies
the switch and the load (SPEC §1, §10). The two phases of a partition hold every sample of the
window once: squared-error sums add up to the whole window's, and the whole window's maxima are
the larger of the two. A phase without samples (a switch at or after T, or a load step before
t_skip) has NaN metrics and 0 samples, never 0. The load phases are listed only when some
scenario of the set has a load step.

The compiled part is an option of the generated loops (:data:`ehstune.sim.lawloops.LoopFlags`
``phases``): lane steps that keep one set of accumulators per phase next to the whole window's,
read-only on the kernel's own state, so the whole-window metrics are bit for bit those of the
loop without it, and the tuning loop (option off) is unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from . import kernel as K
from .metrics import METRIC_NAMES, aggregate

#: Every phase slot the compiled loops accumulate, in this order.
PHASE_SLOTS: tuple[str, ...] = ("df_before", "df_after", "load_off", "load_on")
#: The Δf phases (always listed) and the load phases (listed when the set has a load step).
DF_PHASES, LOAD_PHASES = PHASE_SLOTS[:2], PHASE_SLOTS[2:]
#: Human description of each phase.
PHASE_TEXT: dict[str, str] = {
    "df_before": "before the δ_f switch",
    "df_after": "after the δ_f switch",
    "load_off": "before the load step",
    "load_on": "with the load torque",
}
#: Accumulators of one phase slot: Σe², max|e|, Σ(Δu)², n_sat, max|u_cmd|, Σy², Σ|Δx_v|, n.
ACCUMULATORS: tuple[str, ...] = ("se2", "emax", "sdu2", "nsat", "peak", "hfs", "trav", "n")
N_ACC = len(ACCUMULATORS)
#: Workspace rows of the phase accumulators (one block of N_ACC rows per slot).
ROWS = len(PHASE_SLOTS) * N_ACC
#: Output columns of one slot: the metrics in METRIC_NAMES order, then the sample count.
SLOT_COLUMNS: tuple[str, ...] = (*METRIC_NAMES, "samples")
N_OUT = len(PHASE_SLOTS) * len(SLOT_COLUMNS)
assert len(METRIC_NAMES) == 7 and N_ACC == 8  # the lane steps below write these by position


@nb.njit(cache=True, inline="always")
def _add(
    w: np.ndarray, l: int, L: int, b: int, wj: float, e2: float, ae: float, du2: float,
    sat: float, auc: float, y2: float, dx: float,
) -> None:  # fmt: skip
    """Add one sample with weight ``wj`` (0 or 1) to the slot whose first row is ``b``."""
    w[b * L + l] += wj * e2
    m = wj * ae
    w[(b + 1) * L + l] = m if m > w[(b + 1) * L + l] else w[(b + 1) * L + l]
    w[(b + 2) * L + l] += wj * du2
    w[(b + 3) * L + l] += wj * sat
    m = wj * auc
    w[(b + 4) * L + l] = m if m > w[(b + 4) * L + l] else w[(b + 4) * L + l]
    w[(b + 5) * L + l] += wj * y2
    w[(b + 6) * L + l] += wj * dx
    w[(b + 7) * L + l] += wj


@nb.njit(cache=True, inline="always")
def accumulate(
    w: np.ndarray, l: int, L: int, p0: int, t: float, e: float, uc: float, ua: float,
    xv: float, wk: float, umax: float, hf_a: float,
) -> None:  # fmt: skip
    """The phase accumulators of one sample at ``t`` [s] (rows ``p0`` on), arguments as in
    :func:`ehstune.sim.kernel.accumulate`. Call it before that one: it reads the previous
    command, filter output and spool position that one then updates."""
    du = ua - w[K._U * L + l]
    y = hf_a * (w[K._HFY * L + l] + du)
    dx = abs(xv - w[K._XVP * L + l])
    sat = 1.0 if abs(uc) > umax else 0.0
    after = 1.0 if t >= w[(K._SC + K._SSW) * L + l] else 0.0
    on = 1.0 if (t >= w[K._LTIME * L + l]) & (w[K._LACC * L + l] != 0.0) else 0.0
    e2, ae, du2, auc, y2 = e * e, abs(e), du * du, abs(uc), y * y
    _add(w, l, L, p0, wk * (1.0 - after), e2, ae, du2, sat, auc, y2, dx)
    _add(w, l, L, p0 + N_ACC, wk * after, e2, ae, du2, sat, auc, y2, dx)
    _add(w, l, L, p0 + 2 * N_ACC, wk * (1.0 - on), e2, ae, du2, sat, auc, y2, dx)
    _add(w, l, L, p0 + 3 * N_ACC, wk * on, e2, ae, du2, sat, auc, y2, dx)


@nb.njit(cache=True)
def finish(w: np.ndarray, l: int, L: int, p0: int, ts: float, out: np.ndarray) -> None:
    """Metrics of every phase slot of a finished lane into ``out`` (N_OUT values, slot by
    slot in SLOT_COLUMNS order): +inf when the lane diverged, NaN for an empty phase."""
    dead = w[K._DEAD * L + l] > 0.0
    nc = len(SLOT_COLUMNS)
    for j in range(len(PHASE_SLOTS)):
        b, o = p0 + j * N_ACC, j * nc
        n = w[(b + 7) * L + l]
        out[o + 7] = n
        if dead or n == 0.0:
            v = math.inf if dead else math.nan
            for m in range(7):
                out[o + m] = v
            continue
        out[o] = math.degrees(math.sqrt(w[b * L + l] / n))
        out[o + 1] = math.degrees(w[(b + 1) * L + l])
        out[o + 2] = w[(b + 2) * L + l] / n
        out[o + 3] = w[(b + 3) * L + l] / n
        out[o + 4] = w[(b + 4) * L + l]
        out[o + 5] = w[(b + 5) * L + l] / n
        out[o + 6] = w[(b + 6) * L + l] / (n * ts)


def phase_windows(
    switch_time: np.ndarray, load_torque: np.ndarray, load_time: np.ndarray,
    n_steps: int, k_skip: int, ts: float,
) -> np.ndarray:  # fmt: skip
    """Sample ranges [k_first, k_end) of every phase slot, shape (S, 4, 2), by the kernel's
    rule (t_k = k·Ts compared with the boundary); an empty phase has k_first = k_end."""
    t = np.arange(n_steps) * ts  # the kernel's t = k * ts, bit for bit
    sw = np.searchsorted(t, np.asarray(switch_time, dtype=np.float64), side="left")
    lt = np.searchsorted(t, np.asarray(load_time, dtype=np.float64), side="left")
    lt = np.where(np.asarray(load_torque) != 0.0, lt, n_steps)  # no load: "off" throughout
    out = np.empty((sw.size, len(PHASE_SLOTS), 2), dtype=np.int64)
    for j, kb in ((0, sw), (2, lt)):
        kb = np.clip(kb, k_skip, n_steps)
        out[:, j, 0], out[:, j, 1] = k_skip, kb
        out[:, j + 1, 0], out[:, j + 1, 1] = kb, n_steps
    return out


@dataclass(frozen=True)
class PhaseMetrics:
    """Per-phase metrics of one gain set over a scenario set.

    ``values`` (S, P, M) in METRIC_NAMES order (NaN: empty phase, +inf: diverged run);
    ``samples`` (S, P) samples in each phase; ``windows`` (S, P, 2) the phase as [t_start,
    t_end) [s] (equal when empty). ``names`` are the P phases listed (see the module doc).
    """

    names: tuple[str, ...]
    values: np.ndarray
    samples: np.ndarray
    windows: np.ndarray

    def metric(self, phase: str, metric: str) -> np.ndarray:
        """One metric of one phase over the scenarios, shape (S,)."""
        return self.values[:, self.names.index(phase), METRIC_NAMES.index(metric)]

    def aggregate(self, spec: str = "max") -> dict[str, dict[str, float]]:
        """Phase → metric → ``spec`` aggregate over the scenarios where the phase has
        samples (NaN when it has none; +inf when one of them diverged), plus ``scenarios``:
        how many entered it."""
        out: dict[str, dict[str, float]] = {}
        for p, name in enumerate(self.names):
            has = self.samples[:, p] > 0
            agg = {"scenarios": float(has.sum())}
            v = self.values[has, p, :]
            for m, metric in enumerate(METRIC_NAMES):
                agg[metric] = float(aggregate(v[:, m], spec)) if has.any() else math.nan
            out[name] = agg
        return out

    def scenario(self, i: int) -> dict[str, dict[str, float]]:
        """Phase → its window, sample count and metrics for scenario ``i``."""
        out = {}
        for p, name in enumerate(self.names):
            rec = {
                "t_start": float(self.windows[i, p, 0]),
                "t_end": float(self.windows[i, p, 1]),
                "samples": float(self.samples[i, p]),
            }
            rec.update({m: float(self.values[i, p, j]) for j, m in enumerate(METRIC_NAMES)})
            out[name] = rec
        return out

    def to_dict(self, spec: str = "max") -> dict[str, object]:
        """The ``phases`` object of ``simulate --json``: non-finite values become ``None``,
        counts are integers (docs/results-format.md)."""

        def clean(d: dict[str, float]) -> dict[str, object]:
            return {
                k: (int(v) if k in ("samples", "scenarios") else v if math.isfinite(v) else None)
                for k, v in d.items()
            }

        return {
            "names": list(self.names),
            "scenarios": [
                {p: clean(r) for p, r in self.scenario(i).items()}
                for i in range(self.values.shape[0])
            ],
            "aggregate": {p: clean(r) for p, r in self.aggregate(spec).items()},
        }


def phase_metrics(
    raw: np.ndarray, switch_time: np.ndarray, load_torque: np.ndarray, load_time: np.ndarray,
    n_steps: int, k_skip: int, ts: float,
) -> PhaseMetrics:  # fmt: skip
    """:class:`PhaseMetrics` from the compiled loops' phase columns ``raw`` (S, N_OUT) of
    one gain set; the scenario columns give the windows and whether to list the load."""
    raw = np.asarray(raw, dtype=np.float64).reshape(raw.shape[0], len(PHASE_SLOTS), -1)
    load = bool(np.any(np.asarray(load_torque) != 0.0))
    keep = [PHASE_SLOTS.index(p) for p in (*DF_PHASES, *(LOAD_PHASES if load else ()))]
    k = phase_windows(switch_time, load_torque, load_time, n_steps, k_skip, ts)[:, keep]
    samples = k[:, :, 1] - k[:, :, 0]
    values = np.array(raw[:, keep, : len(METRIC_NAMES)])
    dead = np.isinf(raw[:, 0, 0])  # a diverged run: +inf in every slot, counts cut short
    counted = raw[:, keep, len(METRIC_NAMES)].astype(np.int64)
    if not np.array_equal(counted[~dead], samples[~dead]):  # the kernel counted the same
        raise AssertionError("phase sample counts disagree with the time grid")
    values[samples == 0] = math.nan  # an empty phase has no metrics, diverged or not
    return PhaseMetrics(tuple(PHASE_SLOTS[j] for j in keep), values, samples, k * ts)


def _cell(v: float, width: int, spec: str) -> str:
    return f"{'-':>{width}}" if math.isnan(v) else f"{v:>{width}{spec}}"


def phase_table(pm: PhaseMetrics, spec: str = "max") -> str:
    """Fixed-width lines of ``pm``: one per scenario and phase, then one per phase with the
    ``spec`` aggregate; an empty phase shows ``-``."""
    head = (
        f"{'#':>3} {'phase':<10} {'from s':>7} {'to s':>7} {'samples':>8}  {'rms_err°':>9} "
        f"{'max_err°':>9} {'chatter V²':>11} {'hf_pow V²':>10} {'travel V/s':>10} "
        f"{'sat':>6} {'peak V':>10}"
    )

    def cells(m: dict[str, float]) -> str:
        return (
            f"{_cell(m['rms_error_deg'], 9, '.4g')} {_cell(m['max_error_deg'], 9, '.4g')} "
            f"{_cell(m['chattering'], 11, '.4g')} {_cell(m['hf_power'], 10, '.4g')} "
            f"{_cell(m['travel'], 10, '.4g')} {_cell(m['saturation'], 6, '.3f')} "
            f"{_cell(m['peak_command_V'], 10, '.4g')}"
        )

    lines = ["per phase (" + "; ".join(f"{p}: {PHASE_TEXT[p]}" for p in pm.names) + ")", head]
    for i in range(pm.values.shape[0]):
        for p, r in pm.scenario(i).items():
            lines.append(
                f"{i:>3} {p:<10} {r['t_start']:>7.4g} {r['t_end']:>7.4g} "
                f"{int(r['samples']):>8}  {cells(r)}"
            )
    for p, a in pm.aggregate(spec).items():
        lines.append(f"{spec:>3} {p:<10} {int(a['scenarios']):>7} scenarios {'':>7} {cells(a)}")
    return "\n".join(lines)
