"""95 % intervals of the estimated parameters from the Gauss–Newton covariance (SPEC §12).

With J the Jacobian of the weighted residuals r at the solution (parameters and segment
states) and H = JᵀJ, the covariance of all decision variables is the sandwich H⁻¹·S·H⁻¹,
S the covariance of the score Jᵀr estimated from the residuals themselves: per channel
and log, the Newey–West (Bartlett window) long-run covariance of the score series
g_k = J_kᵀ·r_k. With white residuals (window 0) it is the Gauss–Newton φ·H⁻¹ when every
channel's weight matches its noise, and it stays right when a weight was off (an exact
sensor floored, a noisier rig than the study says). The encoder's quantisation error is
not white: where θ turns round it stays within one count for many samples, so θ's
residuals get a window (:data:`~ehstune.identify.identification.THETA_WINDOW_S`); without
it the intervals of the friction were too narrow on quantised logs (70 % coverage where
95 % was due, 10 seeds). Only the parameters' rows of H⁻¹ are needed (p × n), so S is
formed for the parameters alone. That block, scaled back to SI, gives the standard
errors, the intervals estimate ± 1.96·σ and the correlation matrix; the segment states are
nuisance variables, marginalised out by taking the block. The eigenvalues of the scaled
parameters' information (the inverse of that block, each parameter divided by its start
value) show flat directions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .estimate import Fit

#: A parameter whose Jacobian column (weighted residuals per unit of the scaled parameter,
#: i.e. per 100 % change) has a norm below this is flat: the logs do not depend on it.
FLAT_COLUMN = 1e-3
#: Two-sided 95 % quantile of the normal distribution.
Z95 = 1.959963984540054


@dataclass(frozen=True)
class Intervals:
    """Covariance of the free parameters of a :class:`~ehstune.identify.estimate.Fit`."""

    names: tuple[str, ...]
    estimate: np.ndarray  # (p,) SI
    cov: np.ndarray  # (p, p) SI
    residual_std: dict[str, float]  # channel → residual standard deviation [SI]
    info_eigenvalues: np.ndarray  # (p,) of the scaled information, ascending
    info_eigenvectors: np.ndarray  # (p, p) columns, in the order of ``names``

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.cov), 0.0, None))

    @property
    def ci95(self) -> np.ndarray:
        """(p, 2) lower and upper ends [SI]."""
        h = Z95 * self.std
        return np.column_stack([self.estimate - h, self.estimate + h])

    @property
    def correlation(self) -> np.ndarray:
        s = self.std
        with np.errstate(invalid="ignore", divide="ignore"):
            c = self.cov / np.outer(s, s)
        return np.clip(np.nan_to_num(c), -1.0, 1.0)

    flat: tuple[str, ...] = ()  # parameters the residuals do not depend on at all

    def relative_halfwidth(self, scale: dict[str, float]) -> dict[str, float]:
        """Half-width of each 95 % interval over the parameter's scale (its start value);
        inf for a flat parameter or a non-positive variance."""
        var = np.diag(self.cov)
        return {
            n: float(Z95 * math.sqrt(v) / scale[n]) if v > 0 and n not in self.flat else math.inf
            for n, v in zip(self.names, var, strict=True)
        }


def _parameter_rows(h: sp.csr_matrix, p: int) -> np.ndarray:
    """The first ``p`` rows (p, n) of H⁻¹, H (n, n) sparse symmetric: a sparse LU of the
    Jacobi-scaled D⁻¹HD⁻¹ (D = √diag H) solved for p unit vectors. The scaling matters: a
    parameter the logs pin very tightly (a valve limit the spool sits at) has a curvature
    many decades above the others', and an unscaled inverse loses its variance to rounding.
    A singular H (an exactly flat direction) falls back to the pseudo-inverse."""
    n = h.shape[0]
    d = np.sqrt(np.maximum(h.diagonal(), 1e-300))
    dinv = sp.diags(1.0 / d)
    hs = (dinv @ h @ dinv).tocsc()
    e = np.zeros((n, p))
    e[np.arange(p), np.arange(p)] = 1.0
    try:
        x = spla.splu(hs).solve(e)
        if not np.isfinite(x).all():
            raise RuntimeError("not finite")
    except (RuntimeError, ValueError):
        x = np.linalg.pinv(hs.toarray()) @ e
    return (x / d[:, None]).T / d[None, :p].T


def _inverse(h: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.inv(h)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(h)


def _blocks(rows: np.ndarray) -> list[np.ndarray]:
    """``rows`` split where they stop being consecutive (one block per log)."""
    cut = np.flatnonzero(np.diff(rows) != 1) + 1
    return np.split(rows, cut)


def _long_run(g: np.ndarray, lags: int) -> np.ndarray:
    """Σ_k g_k g_kᵀ + Σ_{l=1..L} (1 − l/(L+1))·Σ_k (g_k g_{k−l}ᵀ + g_{k−l} g_kᵀ) of the
    score series ``g`` (n, p): the Newey–West (Bartlett) long-run covariance."""
    s = g.T @ g
    for lag in range(1, min(lags, g.shape[0] - 1) + 1):
        c = g[lag:].T @ g[:-lag]
        s += (1.0 - lag / (lags + 1.0)) * (c + c.T)
    return s


def gauss_newton(
    fit: Fit,
    names: tuple[str, ...],
    scale: dict[str, float],
    sigma: dict[str, float],
    lags: dict[str, int] | None = None,
) -> Intervals:
    """Intervals of the free parameters ``names`` of ``fit`` (scales and channel weights
    ``sigma`` [SI] as in its problem). ``lags``: channel → Bartlett window [samples] of its
    residuals' autocorrelation (default 0: white)."""
    J = fit.jac
    m, n_z = J.shape
    p = len(names)
    h = (J.T @ J).tocsr()
    col = np.sqrt(h.diagonal()[:p])
    flat = tuple(n for n, c in zip(names, col, strict=True) if not c > FLAT_COLUMN)
    hi_p = _parameter_rows(h, p) if p else np.zeros((0, n_z))
    a = np.asarray(J @ hi_p.T)  # (m, p): each row's weight in the parameters' step
    cov_scaled = np.zeros((p, p))
    res_std: dict[str, float] = {}
    for ch, rows in fit.rows.items():
        rc = fit.residual[rows]
        res_std[ch] = float(
            np.sqrt(float(rc @ rc) / max(rows.size - n_z * rows.size / m, 1.0)) * sigma[ch]
        )
        for blk in _blocks(rows):
            g = a[blk] * fit.residual[blk][:, None]
            cov_scaled += _long_run(g, (lags or {}).get(ch, 0))
    cov_scaled *= m / max(m - n_z, 1)
    s = np.array([scale[n] for n in names])
    ev, evec = np.linalg.eigh(_inverse(cov_scaled)) if p else (np.zeros(0), np.zeros((0, 0)))
    return Intervals(
        names=names,
        estimate=np.array([fit.values[n] for n in names]),
        cov=cov_scaled * np.outer(s, s),
        residual_std=res_std,
        info_eigenvalues=ev,
        info_eigenvectors=evec,
        flat=flat,
    )
