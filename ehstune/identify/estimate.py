"""Grey-box estimation of the plant parameters from rig logs (SPEC §12).

Method: segment-wise output error ("multiple shooting" without continuity constraints),
solved by Levenberg–Marquardt on the sparse normal equations (:func:`_levenberg_marquardt`)
over the compiled simulator of :mod:`ehstune.identify.model`. Each log is cut into 0.1 s
segments; every segment starts from its own free initial state, so a parameter error cannot
make a run drift for seconds (the plant integrates), and the fit stays close to convex from
the study's values. The measured state is only the first guess of that state: re-starting
from the noisy measurement itself would put the sensor noise into the model's input (errors
in variables), bias the estimate and make the intervals too narrow. The decision variables
are the parameters divided by their start values (the study's) and the scaled segment
states; the Jacobian is by finite differences (the minmod of the forward and backward ones,
because the friction's sign makes the model jump: :func:`_jacobian`) with its sparsity given
(a segment's residuals depend on the parameters and its own state only), so one Jacobian
costs about 2 × (parameters + states per segment) simulations.

Two guards keep a fit out of local minima, both measured on a second-order valve (40 noise
seeds, 0.5 s logs). A segment whose pressure state was pushed onto its bound stays there (the
model's clamp holds a pressure at Pr whatever its start, so that state's column is zero);
after the fit each segment is offered the end of its predecessor's run as its start
(:func:`_continuity_restart`), and the fit resumes when that lowers the cost. A fit whose
cost is far above the noise's (``FAILED_FIT_COST``) is tried again from a fit on 0.02 s
segments, and the lower cost is kept.

The valve's state (x_v, ẋ_v) at each segment's start is not a decision variable: the valve
is driven by the logged ``u`` alone and forgets its own start within milliseconds, so its
run over the whole log from rest (:meth:`~ehstune.identify.model.PlantModel.valve_run`, at
the current parameters) gives it. Free valve states let a wrong bandwidth or damping be
absorbed segment by segment, and a second-order valve then stalled far from the truth
(cost 8x the truth's from the default start); with the valve's run it converges, and a
rate-limited spool, whose position lags a chattering command by milliseconds, starts right.
``Problem.valve_free`` (``IdentifyOptions.free_valve_states``) restores the free states.

Residuals are weighted per channel by the sensor noise of the study's ``[sensors]`` (the
encoder's quantisation q as σ² = q²/12 plus ``theta_noise``; ``pressure_noise``;
``omega_noise`` when ω is logged and the speed is "exact"); the covariance in
:mod:`ehstune.identify.intervals` then uses each channel's residual variance.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .model import CHANNELS
from .problem import (
    Fit,
    Problem,
    first_states,
    layout,
    predict,
    residual,
    residual_rows,
    segment_columns,
    unpack,
)
from .segments import measured

#: Relative finite-difference step of the Jacobian (variables are scaled to about 1).
FD_STEP = 1e-6
#: Initial Levenberg–Marquardt damping (relative to JᵀJ's diagonal). The first step starts
#: from segment states guessed from the measurements, whose cost is ~10⁵ times the noise's;
#: an almost undamped Gauss–Newton step from there (1e-4) threw the parameters far off (F_c
#: to 2.8× its start on a second-order valve) and pressure states onto their bounds, where
#: the fit then stalled at 2–3× the truth's cost (2 of 40 seeds, intervals 5 σ off).
INIT_LAMBDA = 1.0
#: Rounds of :func:`_continuity_restart` after the fit (each followed by a refit).
RESTART_ROUNDS = 2
#: A segment's restart is taken when it lowers its cost by this share of its residuals.
RESTART_MARGIN = 0.1
#: A fit from the guessed states whose cost is above this many times its degrees of
#: freedom (1 when the study's noise figures are right) is taken as a local minimum and
#: tried again from a fit on segments of ``SHORT_SEGMENT_S``; the lower cost is kept.
FAILED_FIT_COST = 1.25
#: Segment length [s] of that fit: a parameter error has no time to make the run drift, so
#: it converges from the study's values where 0.1 s segments stalled (B 37 % off at 39×
#: the noise's cost, second-order valve, seed 14).
SHORT_SEGMENT_S = 0.02


def _jacobian(
    pb: Problem,
    z: np.ndarray,
    r0: np.ndarray,
    starts: list[np.ndarray],
    offs: list[int],
    fun: Callable[[np.ndarray], np.ndarray],
) -> sp.csr_matrix:
    """Finite-difference Jacobian (m, n_z): two simulations per free parameter and two per
    state component (that component of every segment perturbed at once; a segment's
    residuals see only its own state).

    Each entry is the minmod of the forward and the backward difference (the one of smaller
    magnitude, 0 when they disagree in sign), not the forward difference. The model is not
    smooth: the Coulomb friction F_c·sgn(ω) is evaluated in each RK4 stage, so the one-step
    map jumps (by up to ~h·F_c in ω, h the RK4 step) when a perturbation moves a stage's ω
    across 0, and every later sample of that segment jumps with it. A difference that
    straddles such a jump gets jump/step in its column, a spike of a few samples that held
    60 % of the column's norm (β and valve_bandwidth, second-order valve, seed 15). The
    spike inflates JᵀJ in that direction, so the interval came out too narrow
    (valve_damping's σ 2.8× too small) and the Levenberg–Marquardt steps pointed the wrong
    way (fits crawling to the iteration limit). A jump lies on one side of the point only,
    so the minmod drops it, and where the model is smooth the two differences agree to
    O(step). With friction 0 (no sgn) the columns had no spikes at all; with the minmod the
    standard errors agree to 4 digits between steps of 1e-7 and 1e-6."""
    n_z, npar, ns = z.size, len(pb.free), pb.n_dec
    base = segment_columns(pb, starts, offs)
    m = r0.size
    rows, cols, data = [], [], []
    ar = np.arange(m)

    def diff(idx: np.ndarray, h: np.ndarray) -> np.ndarray:
        zp, zm = z.copy(), z.copy()
        zp[idx] += h
        zm[idx] -= h
        fwd, bwd = fun(zp) - r0, r0 - fun(zm)
        return np.where(fwd * bwd > 0.0, np.sign(fwd) * np.minimum(np.abs(fwd), np.abs(bwd)), 0.0)

    for j in range(npar):
        h = FD_STEP * max(abs(z[j]), 1.0)
        rows.append(ar)
        cols.append(np.full(m, j))
        data.append(diff(np.array([j]), np.array([h])) / h)
    for i in range(ns):
        idx = np.arange(npar + i, n_z, ns)
        hs = FD_STEP * np.maximum(np.abs(z[idx]), 1.0)
        col = base + i
        rows.append(ar)
        cols.append(col)
        data.append(diff(idx, hs) / hs[(col - npar - i) // ns])
    return sp.csr_matrix(
        (np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))), shape=(m, n_z)
    )


def _levenberg_marquardt(
    fun: Callable[[np.ndarray], np.ndarray],
    jac: Callable[[np.ndarray, np.ndarray], sp.csr_matrix],
    z: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    max_iter: int,
) -> tuple[np.ndarray, np.ndarray, sp.csr_matrix, int, str]:
    """Levenberg–Marquardt on the normal equations, steps projected onto the bounds; returns
    z, residual, Jacobian, evaluations, status. JᵀJ is sparse (arrow-shaped: the parameters
    couple to everything, a segment's states only to themselves), so each damped step is a
    sparse LU: linear in the number of segments, where a dense solve is cubic."""
    r = fun(z)
    cost, lam, nfev = float(r @ r), INIT_LAMBDA, 1
    J = jac(z, r)
    status = "maximum number of iterations reached"
    for _ in range(max_iter):
        g = J.T @ r
        H = (J.T @ J).tocsc()
        d = np.maximum(H.diagonal(), 1e-12)
        accepted = False
        while lam < 1e12:
            try:
                step = spla.splu((H + sp.diags(lam * d)).tocsc()).solve(-g)
            except RuntimeError:  # exactly singular: more damping
                lam *= 10.0
                continue
            if not np.isfinite(step).all():
                lam *= 10.0
                continue
            zn = np.clip(z + step, lo, hi)
            rn = fun(zn)
            nfev += 1
            cn = float(rn @ rn)
            if cn < cost:
                accepted = True
                break
            lam *= 10.0
        if not accepted:
            status = "converged (no decrease along the damped step)"
            break
        rel = (cost - cn) / max(cost, 1e-300)
        z, r, cost = zn, rn, cn
        lam = max(lam / 10.0, 1e-9)
        J = jac(z, r)
        if rel < 1e-10:
            status = "converged (relative cost decrease below 1e-10)"
            break
    return z, r, J, nfev, status


def _segment_costs(pb: Problem, r: np.ndarray, starts: list[np.ndarray]) -> list[np.ndarray]:
    """Sum of the squared weighted residuals of each segment (all channels), per log (S,)."""
    out, r0 = [], 0
    for g, s, chs in zip(pb.logs, starts, pb.channels(), strict=True):
        rr = r[r0 : r0 + g.n * len(chs)].reshape(len(chs), g.n)
        r0 += g.n * len(chs)
        out.append(np.add.reduceat((rr * rr).sum(axis=0), s[:-1]))
    return out


def _continuity_restart(
    pb: Problem, z: np.ndarray, r: np.ndarray, starts: list[np.ndarray], offs: list[int]
) -> np.ndarray | None:
    """Decision vector with the stuck segments' states replaced, or None when none is stuck.

    Segment s's candidate start (θ, ω, P1, P2) is segment s − 1's prediction at its end, at
    the current parameters: the segments are contiguous, so at a converged fit that state is
    within the noise of the truth. A segment is replaced when its candidate's cost is lower
    than its own by more than ``RESTART_MARGIN`` times its number of residuals; the segments
    are taken in order, so a replaced segment's end seeds the next one."""
    vals, xs = unpack(pb, z, starts, offs)
    seg_cost = _segment_costs(pb, r, starts)
    out = z.copy()
    sc = pb.state_scale()
    changed = False
    for g, s, x, off, cs, chs in zip(
        pb.logs, starts, xs, offs, seg_cost, pb.channels(), strict=True
    ):
        x = x.copy()
        for k in range(1, s.size - 1):
            a, b, c = int(s[k - 1]), int(s[k]), int(s[k + 1])
            prev = pb.model.simulate(vals, g.u[a : b + 1], np.array([0, b + 1 - a]), x[k - 1 : k])
            cand = x[k].copy()
            cand[:4] = prev[-1]
            if not np.isfinite(cand).all():
                continue
            y = pb.model.simulate(vals, g.u[b:c], np.array([0, c - b]), cand[None, :])
            cc = 0.0
            for ch in chs:
                rc = (measured(g, ch)[b:c] - y[:, ch]) / pb.sigma[CHANNELS[ch]]
                cc += float(rc @ rc) if np.isfinite(rc).all() else math.inf
            if cc < cs[k] - RESTART_MARGIN * (c - b) * len(chs):
                x[k] = cand
                changed = True
        zs = sc.to_scaled(x).ravel()
        lo, hi = sc.bounds(s.size - 1)
        out[off : off + zs.size] = np.clip(zs, lo, hi)
    return out if changed else None


def _restarts(  # type: ignore[no-untyped-def]
    pb: Problem, got, fun, jac, lo: np.ndarray, hi: np.ndarray, max_iter: int
):
    """``got`` (z, r, J, nfev, status of a fit) after up to ``RESTART_ROUNDS`` rounds of
    :func:`_continuity_restart`, each refitted and kept when it lowers the cost."""
    z, r, J, nfev, status = got
    starts, offs, _ = layout(pb)
    for _ in range(RESTART_ROUNDS):
        zr = _continuity_restart(pb, z, r, starts, offs)
        if zr is None:
            break
        z2, r2, J2, nf2, st2 = _levenberg_marquardt(fun, jac, zr, lo, hi, max_iter)
        nfev += nf2
        if float(r2 @ r2) >= float(r @ r):
            break
        z, r, J, status = z2, r2, J2, st2
    return z, r, J, nfev, status


def solve(
    pb: Problem,
    x0: list[np.ndarray] | None = None,
    max_iter: int = 50,
    lower: dict[str, float] | None = None,
) -> Fit:
    """Solve ``pb`` from the parameters' start values and the segment states ``x0`` (per
    log (S, 6); None: guessed from the measurements). ``lower``: lower bounds of the free
    parameters [SI] (default 0)."""
    t0 = time.perf_counter()
    starts, offs, _n_z = layout(pb)
    sc = pb.state_scale()
    x0_given = x0
    if x0 is None:
        x0 = first_states(pb)
    z0 = np.concatenate(
        [np.array([pb.values[n] / pb.scale[n] for n in pb.free])]
        + [sc.to_scaled(x).ravel() for x in x0]
    )
    lo_p = np.array([(lower or {}).get(n, 0.0) / pb.scale[n] for n in pb.free])
    hi_p = np.full(len(pb.free), np.inf)
    st_b = [sc.bounds(s.size - 1) for s in starts]
    lo = np.concatenate([lo_p] + [b[0] for b in st_b])
    hi = np.concatenate([hi_p] + [b[1] for b in st_b])
    z0 = np.clip(z0, lo, hi)

    def fun(z: np.ndarray) -> np.ndarray:
        vals, xs = unpack(pb, z, starts, offs)
        return residual(pb, predict(pb, vals, xs, starts))

    def jac(z: np.ndarray, r: np.ndarray) -> sp.csr_matrix:
        return _jacobian(pb, z, r, starts, offs, fun)

    z, r, J, nfev, status = _levenberg_marquardt(fun, jac, z0, lo, hi, max_iter)
    z, r, J, nfev, status = _restarts(pb, (z, r, J, nfev, status), fun, jac, lo, hi, max_iter)
    if (
        x0_given is None
        and pb.free
        and float(r @ r) > FAILED_FIT_COST * max(r.size - z.size, 1)
        and pb.segment_s > 1.5 * SHORT_SEGMENT_S
    ):
        # Far above the noise: a local minimum. Start again from a fit on short segments.
        short = replace(pb, segment_s=SHORT_SEGMENT_S)
        pre = solve(short, None, max_iter, lower)
        ss = short.starts()
        zs = np.concatenate(
            [np.array([pre.values[n] / pb.scale[n] for n in pb.free])]
            + [sc.to_scaled(x[np.searchsorted(q, s[:-1])]).ravel()
               for s, q, x in zip(starts, ss, pre.states, strict=True)]
        )  # fmt: skip
        z2, r2, J2, nf2, st2 = _levenberg_marquardt(fun, jac, np.clip(zs, lo, hi), lo, hi, max_iter)
        got = _restarts(pb, (z2, r2, J2, nf2, st2), fun, jac, lo, hi, max_iter)
        nfev += got[3] + pre.nfev
        if float(got[1] @ got[1]) < float(r @ r):
            z, r, J, _, status = got
    vals, xs = unpack(pb, z, starts, offs)
    preds = predict(pb, vals, xs, starts)
    return Fit(
        values=vals,
        states=xs,
        predictions=preds,
        jac=J,
        residual=r,
        rows=residual_rows(pb),
        n_free=len(pb.free),
        nfev=nfev,
        status=status,
        elapsed_s=time.perf_counter() - t0,
        seg_col=segment_columns(pb, starts, offs),
        n_dec=pb.n_dec,
    )
