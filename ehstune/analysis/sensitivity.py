"""Variance-based (Sobol) sensitivity of each objective to each uncertainty factor (issue 7).

For one gain set, the factors of the study's uncertainty box (:mod:`ehstune.sim.factors`) are
sampled with Saltelli's scheme on a scrambled Sobol sequence (SALib ``sample.sobol``, first and
total order only: N·(D + 2) points). All sampled scenarios are simulated by one
:func:`ehstune.sim.simulation.run_batch` call over the study's full horizon. SALib's
``analyze.sobol``
gives S1 and ST with bootstrap confidence half-widths (95 %). An objective that is constant over
the sample (for example ``saturation`` = 0 everywhere) has no variance to split, and one with a
diverged (infinite) sample has none that is finite: their indices are NaN. Indices are computed
on the per-scenario metrics, before any aggregation over scenarios.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from SALib.analyze import sobol as sobol_analyze
from SALib.sample import sobol as sobol_sample

from ..controllers import Gains
from ..errors import EhstuneError
from ..fileio import atomic_path, name_part
from ..sim.factors import FactorBox, factor_box
from ..sim.governor import Governor
from ..sim.metrics import METRIC_NAMES
from ..sim.simulation import run_batch
from ..study import Study

#: Columns of a sensitivity table (``sensitivity_<controller>.csv``).
COLUMNS: tuple[str, ...] = ("objective", "factor", "S1", "S1_conf", "ST", "ST_conf")


def sensitivity_file(controller: str) -> str:
    """``sensitivity_<controller>.csv``: the file of a results directory for one controller."""
    return f"sensitivity_{name_part(controller)}.csv"


class SensitivityError(EhstuneError):
    """Sobol indices cannot be computed (no free factor, diverged samples, bad N)."""


@dataclass(frozen=True)
class SensitivityResult:
    """Sobol indices of one gain set: ``table`` has :data:`COLUMNS`, one row per pair."""

    controller: str
    gains: dict[str, float]
    table: pd.DataFrame
    n_base: int  # N of the Saltelli scheme
    n_runs: int  # simulated scenarios, N·(D + 2)
    n_diverged: int  # of those, diverged (then the metrics' indices are NaN)
    elapsed_s: float

    def to_text(self) -> str:
        """A fixed-width table of the indices."""
        head = f"{'objective':<16} {'factor':<14} {'S1':>8} {'±':>7} {'ST':>8} {'±':>7}"
        lines = [
            f"{self.controller}: Sobol indices, N = {self.n_base}, {self.n_runs} simulated "
            f"scenarios in {self.elapsed_s:.1f} s; gains "
            + ", ".join(f"{k}={v:.4g}" for k, v in self.gains.items()),
        ]
        if self.n_diverged:
            lines.append(
                f"warning: {self.n_diverged} of {self.n_runs} sampled scenarios diverged; the "
                "metrics' indices are undefined (NaN), 'diverged' shows what drives divergence"
            )
        lines.append(head)
        for r in self.table.itertuples(index=False):
            lines.append(
                f"{r.objective:<16} {r.factor:<14} {r.S1:>8.3f} {r.S1_conf:>7.3f} "
                f"{r.ST:>8.3f} {r.ST_conf:>7.3f}"
            )
        return "\n".join(lines)

    def save(self, path: str | Path) -> Path:
        """Write :attr:`table` as CSV to the file ``path`` atomically (never via a symlink)."""
        with atomic_path(path) as tmp:
            self.table.to_csv(tmp, index=False)
        return Path(path)


def write_sensitivity(results_dir: str | Path, result: SensitivityResult) -> Path:
    """Write ``result`` as ``sensitivity_<controller>.csv`` into ``results_dir``."""
    return result.save(Path(results_dir) / sensitivity_file(result.controller))


def saltelli_sample(box: FactorBox, n: int, seed: int) -> np.ndarray:
    """Saltelli's sample of ``box`` for first and total order, shape (N·(D + 2), D).

    ``n`` must be a power of two.
    """
    if len(box) == 0:
        raise SensitivityError("the uncertainty box has no free factor (every range is a point)")
    if n < 2 or n & (n - 1):
        raise SensitivityError(f"N must be a power of two ≥ 2, got {n}")
    rng = np.random.default_rng(seed)
    return np.asarray(
        sobol_sample.sample(box.problem(), n, calc_second_order=False, scramble=True, seed=rng)
    )


def sobol_table(box: FactorBox, y: np.ndarray, outputs: Sequence[str], seed: int) -> pd.DataFrame:
    """S1, ST and their 95 % confidence half-widths from outputs ``y`` (N·(D + 2), K).

    An output that is constant, or not finite everywhere, has NaN indices. Returns a frame with
    :data:`COLUMNS`.
    """
    y = np.asarray(y, dtype=np.float64).reshape(-1, len(outputs))
    # SALib seeds its bootstrap only for a truthy seed (``if seed:``): seed 0, our default,
    # would give confidence intervals that change from run to run. Derive a non-zero one.
    boot_seed = int(np.random.SeedSequence(seed).generate_state(1)[0]) | 1
    rows = []
    for k, name in enumerate(outputs):
        yk = y[:, k]
        if not np.isfinite(yk).all() or np.ptp(yk) <= 1e-12 * max(1.0, float(np.abs(yk).max())):
            idx = dict.fromkeys(("S1", "S1_conf", "ST", "ST_conf"), np.full(len(box), np.nan))
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                idx = sobol_analyze.analyze(
                    box.problem(), yk, calc_second_order=False, num_resamples=200, seed=boot_seed
                )
        for j, f in enumerate(box.names):
            rows.append((name, f, *(float(idx[c][j]) for c in ("S1", "S1_conf", "ST", "ST_conf"))))
    return pd.DataFrame(rows, columns=list(COLUMNS))


def sobol_indices(
    box: FactorBox,
    evaluate: Callable[[np.ndarray], np.ndarray],
    outputs: Sequence[str],
    n: int,
    seed: int,
) -> pd.DataFrame:
    """Sobol indices of the outputs of ``evaluate`` (one call on the whole Saltelli sample).

    ``evaluate`` maps points (M, D) to outputs (M, len(outputs)).
    """
    x = saltelli_sample(box, n, seed)
    return sobol_table(box, evaluate(x), outputs, seed)


def sobol_sensitivity(
    study: Study,
    controller: str,
    gains: Gains,
    n: int = 1024,
    seed: int = 0,
    objectives: Sequence[str] | None = None,
    governor: Governor | None = None,
) -> SensitivityResult:
    """Sobol indices of ``objectives`` (default: the study's) of ``gains`` over the box,
    behind ``governor`` (default the study's ``[governor]``; a stored trial's:
    :func:`ehstune.tune.recommended.trial_governor`).

    All N·(D + 2) scenarios of the Saltelli sample run in one :func:`run_batch` call over the
    study's horizon. If some diverge, the metrics' indices are undefined (NaN). The table then
    also has the indices of the 0/1 output ``diverged``, i.e. which factor drives divergence.
    """
    if gains.kind != controller:
        raise ValueError(f"gains are for {gains.kind}, not {controller}")
    names = list(objectives or study.objectives.names)
    unknown = [o for o in names if o not in METRIC_NAMES]
    if unknown:
        raise SensitivityError(f"unknown objective {unknown[0]!r} (known: {METRIC_NAMES})")
    cols = [METRIC_NAMES.index(o) for o in names]
    box = factor_box(study.uncertainty, study.sensors.delay_samples)
    t0 = time.perf_counter()
    x = saltelli_sample(box, n, seed)
    res = run_batch(
        study.plant, [gains], box.scenarios(x, "saltelli"), study.simulation, study.reference,
        sensors=study.sensors, hf_cutoff_hz=study.objectives.hf_cutoff_hz,
        governor=study.governor if governor is None else governor,
    )  # fmt: skip
    div = res.diverged[0]
    y = res.metrics[0][:, cols]
    if div.any():
        names, y = [*names, "diverged"], np.column_stack([y, div.astype(np.float64)])
    table = sobol_table(box, y, names, seed)
    elapsed = time.perf_counter() - t0
    return SensitivityResult(controller, gains.to_dict(), table, n, len(x), int(div.sum()), elapsed)
