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
95 % was due, 10 seeds, measured with the forward-difference Jacobian whose spikes
:func:`~ehstune.identify.estimate._jacobian` describes).

The window's lagged terms are formed from the fitted residuals r̂ = (I − c)·e, c = J H⁻¹ Jᵀ,
not from the noise e. Each segment's free states take the slow part of θ out of its
residuals, so the lagged products of the score come out negative where the noise has none,
and the window shrank the intervals instead of widening them: coverage of kt with a
first-order valve was 0.90 with no window, 0.82 with 10 ms and 0.75 with 30 ms (40 seeds).
:func:`_projection_lag_terms` adds back what that projection takes off the lagged terms
when the noise is white (residual variance × Σ_l w_l Σ_k a_k a_{k−l}ᵀ c_{k,k−l}), so the
window now adds only the correlation the residuals have beyond the fit's own: with it, the
10 ms and 30 ms windows give the intervals of no window to within a few percent on these
logs (their quantisation error is close to white). This needs H⁻¹'s blocks of neighbouring
segments: with a window those blocks of H⁻¹ are solved for, a group of segments at a time
(:func:`_neighbour_blocks`, memory linear in the number of segments); otherwise only the
parameters' rows (p × n) are, and S is formed for the parameters alone. The parameters'
block of the sandwich, scaled back to SI, gives the standard errors, the intervals
estimate ± 1.96·σ and the correlation matrix; the segment states are nuisance variables,
marginalised out by taking the block. The eigenvalues of the scaled
parameters' information (the inverse of that block, each parameter divided by its start
value) show flat directions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .problem import Fit

#: A parameter whose Jacobian column (weighted residuals per unit of the scaled parameter,
#: i.e. per 100 % change) has a norm below this is flat: the logs do not depend on it.
FLAT_COLUMN = 1e-3
#: Add :func:`_projection_lag_terms` to a windowed channel's long-run covariance (False:
#: the plain Newey–West sum of the fitted residuals' score, for comparison).
PROJECTION_CORRECTION = True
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


class _Inverse:
    """Columns of H⁻¹, H (n, n) sparse symmetric, from one sparse LU of the Jacobi-scaled
    D⁻¹HD⁻¹ (D = √diag H) solved for unit vectors. The scaling matters: a parameter the logs
    pin very tightly (a valve limit the spool sits at) has a curvature many decades above the
    others', and an unscaled inverse loses its variance to rounding. A singular H (an exactly
    flat direction) falls back to the pseudo-inverse."""

    def __init__(self, h: sp.csr_matrix) -> None:
        self.n = h.shape[0]
        self.d = np.sqrt(np.maximum(h.diagonal(), 1e-300))
        dinv = sp.diags(1.0 / self.d)
        self.hs = (dinv @ h @ dinv).tocsc()
        try:
            self.lu: Any = spla.splu(self.hs)
        except (RuntimeError, ValueError):
            self.lu = None
        self.pinv: np.ndarray | None = None

    def columns(self, cols: np.ndarray) -> np.ndarray:
        """H⁻¹[:, cols] (n, len(cols))."""
        e = np.zeros((self.n, cols.size))
        e[cols, np.arange(cols.size)] = 1.0
        x = self.lu.solve(e) if self.lu is not None else None
        if x is None or not np.isfinite(x).all():
            if self.pinv is None:
                self.pinv = np.linalg.pinv(self.hs.toarray())
            x = self.pinv @ e
        return x / self.d[:, None] / self.d[None, cols]


#: Segments whose columns of H⁻¹ are solved for at once by :func:`_neighbour_blocks`.
SEGMENTS_PER_SOLVE = 64


def _neighbour_blocks(inv: _Inverse, p: int, ns: int) -> sp.csr_matrix:
    """H⁻¹ where the windowed covariance reads it, as a sparse (n, n): the parameters'
    columns whole, and of each segment's columns (``p + j·ns`` … for segment j, in order
    across the logs) the parameters' rows and the rows of the segment and its neighbours.
    Solved in groups of :data:`SEGMENTS_PER_SOLVE` segments, so memory grows with the number
    of segments, not with its square (a dense H⁻¹ of a 10-minute log cut into 0.1 s segments
    would hold 24 000² numbers)."""
    n = inv.n
    n_seg = (n - p) // ns
    rows_l, cols_l, vals_l = [], [], []
    par = inv.columns(np.arange(p))
    for c in range(p):
        rows_l.append(np.arange(n))
        cols_l.append(np.full(n, c))
        vals_l.append(par[:, c])
    for j0 in range(0, n_seg, SEGMENTS_PER_SOLVE):
        j1 = min(j0 + SEGMENTS_PER_SOLVE, n_seg)
        cols = np.arange(p + j0 * ns, p + j1 * ns)
        x = inv.columns(cols)
        for k, col in enumerate(cols):
            j = int(col - p) // ns
            near = np.arange(p + max(j - 1, 0) * ns, p + min(j + 2, n_seg) * ns)
            rows = np.concatenate([np.arange(p), near])
            rows_l.append(rows)
            cols_l.append(np.full(rows.size, col))
            vals_l.append(x[rows, k])
    return sp.csr_matrix(
        (np.concatenate(vals_l), (np.concatenate(rows_l), np.concatenate(cols_l))), shape=(n, n)
    )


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


def _projection_lag_terms(
    fit: Fit, hinv: sp.csr_matrix, a: np.ndarray, blk: np.ndarray, lags: int, p: int
) -> np.ndarray:
    """Σ_{l=1..L} w_l·(C_l + C_lᵀ), C_l = Σ_k a_k a_{k−l}ᵀ·c_{k,k−l}, over the rows ``blk`` of
    one log and channel: c = J H⁻¹ Jᵀ is the fit's projection (the residuals are
    r̂ = (I − c)·e), w_l the Bartlett weights, ``hinv`` (n_z, n_z) H⁻¹'s blocks
    (:func:`_neighbour_blocks`). Times the residual
    variance it is what the projection takes off the lagged terms of :func:`_long_run` when
    the noise is white, so adding it back unbiases them. A row's Jacobian has the
    parameters' columns and its segment's states only, so c of two rows takes H⁻¹'s block
    of the two segments; rows more than a segment apart (a window longer than a segment)
    are left out."""
    ns = fit.n_dec
    assert fit.seg_col is not None
    base = fit.seg_col[blk]
    cols = np.concatenate(
        [np.broadcast_to(np.arange(p), (blk.size, p)), base[:, None] + np.arange(ns)], axis=1
    )  # (n, q) the columns of each row
    jr = fit.jac[blk]
    jc = np.asarray(jr[np.arange(blk.size)[:, None], cols].todense())  # (n, q) their values
    seg_ids, first = np.unique(base, return_index=True)
    seg = np.searchsorted(seg_ids, base)
    u_same = np.empty_like(jc)  # J_k·H⁻¹[cols_k, cols_k]
    u_prev = np.zeros_like(jc)  # J_k·H⁻¹[cols_k, cols of the previous segment]
    for i, f0 in enumerate(first):
        rows = seg == i
        ck = cols[f0]
        u_same[rows] = jc[rows] @ hinv[np.ix_(ck, ck)].toarray()
        if i > 0:
            u_prev[rows] = jc[rows] @ hinv[np.ix_(ck, cols[first[i - 1]])].toarray()
    out = np.zeros((p, p))
    for lag in range(1, min(lags, blk.size - 1) + 1):
        d = seg[lag:] - seg[:-lag]
        c = np.where(
            d == 0,
            np.einsum("ij,ij->i", u_same[lag:], jc[:-lag]),
            np.where(d == 1, np.einsum("ij,ij->i", u_prev[lag:], jc[:-lag]), 0.0),
        )
        cl = (a[blk[lag:]] * c[:, None]).T @ a[blk[:-lag]]
        out += (1.0 - lag / (lags + 1.0)) * (cl + cl.T)
    return out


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
    windowed = p and fit.seg_col is not None and any(v > 0 for v in (lags or {}).values())
    inv = _Inverse(h) if p else None
    hinv = _neighbour_blocks(inv, p, fit.n_dec) if inv is not None and windowed else None
    if inv is None:
        hi_p = np.zeros((0, n_z))
    elif hinv is not None:
        hi_p = hinv[:p].toarray()  # the parameters' rows of every column solved
    else:
        hi_p = inv.columns(np.arange(p)).T  # H symmetric: the parameters' columns
    a = np.asarray(J @ hi_p.T)  # (m, p): each row's weight in the parameters' step
    cov_scaled = np.zeros((p, p))
    res_std: dict[str, float] = {}
    for ch, rows in fit.rows.items():
        rc = fit.residual[rows]
        var = float(rc @ rc) / max(rows.size - n_z * rows.size / m, 1.0)  # whitened
        res_std[ch] = float(np.sqrt(var) * sigma[ch])
        lag = (lags or {}).get(ch, 0)
        for blk in _blocks(rows):
            g = a[blk] * fit.residual[blk][:, None]
            cov_scaled += _long_run(g, lag)
            if lag > 0 and hinv is not None and PROJECTION_CORRECTION:
                cov_scaled += var * _projection_lag_terms(fit, hinv, a, blk, lag, p)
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
