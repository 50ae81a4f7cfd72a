"""95 % intervals of the estimated parameters from the Gauss–Newton covariance (SPEC §12).

With J the Jacobian of the weighted residuals at the solution (parameters and segment
states), H = JᵀJ and φ_c the residual variance of channel c in its weight's units
(RSS_c / (N_c − n·N_c/N): the degrees of freedom shared out by sample count), the covariance
of all decision variables is the sandwich H⁻¹·(Σ_c φ_c·J_cᵀJ_c)·H⁻¹. It reduces to
φ·H⁻¹ when every channel's weight matches its noise, and stays right when a weight was off
(an exact sensor floored, a noisier rig than the study says). The parameters' block, scaled
back to SI, gives the standard errors, the intervals estimate ± 1.96·σ and the correlation
matrix; the segment states are nuisance variables and are marginalised out by taking the
block. The eigenvalues of the scaled parameters' information (the inverse of that block,
each parameter divided by its start value) show flat directions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .estimate import Fit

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

    def relative_halfwidth(self, scale: dict[str, float]) -> dict[str, float]:
        """Half-width of each 95 % interval over the parameter's scale (its start value)."""
        return {n: float(Z95 * s / scale[n]) for n, s in zip(self.names, self.std, strict=True)}


def _inverse(h: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.inv(h)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(h)


def gauss_newton(
    fit: Fit, names: tuple[str, ...], scale: dict[str, float], sigma: dict[str, float]
) -> Intervals:
    """Intervals of the free parameters ``names`` of ``fit`` (scales and channel weights
    ``sigma`` [SI] as in its problem)."""
    J = fit.jac
    m, n_z = J.shape
    h = (J.T @ J).toarray()
    meat = np.zeros_like(h)
    res_std: dict[str, float] = {}
    for ch, rows in fit.rows.items():
        jc = J[rows]
        rc = fit.residual[rows]
        dof = max(rows.size - n_z * rows.size / m, 1.0)
        phi = float(rc @ rc) / dof
        res_std[ch] = float(np.sqrt(phi) * sigma[ch])
        meat += phi * (jc.T @ jc).toarray()
    hi = _inverse(h)
    cov_z = hi @ meat @ hi
    p = len(names)
    s = np.array([scale[n] for n in names])
    cov_scaled = cov_z[:p, :p]
    ev, evec = np.linalg.eigh(_inverse(cov_scaled)) if p else (np.zeros(0), np.zeros((0, 0)))
    return Intervals(
        names=names,
        estimate=np.array([fit.values[n] for n in names]),
        cov=cov_scaled * np.outer(s, s),
        residual_std=res_std,
        info_eigenvalues=ev,
        info_eigenvectors=evec,
    )
