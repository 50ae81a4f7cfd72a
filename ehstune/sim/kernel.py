"""The compiled batch simulator: S scenarios × G gain sets of one controller in one call.

Runs are processed in blocks of :data:`LANES` independent closed loops. Inside a block the
state lives in one flat workspace and every per-sample loop over lanes is branch-free, so
LLVM emits packed (SIMD) instructions (checked with ``inspect_asm``: vsqrtpd, vdivpd on ymm);
blocks are spread over threads with ``prange``. Metrics are accumulated online (SPEC §4):
memory without traces is O(S·G). The kernel does no I/O.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from ..controllers import control_law
from .plant import plant_rhs, sgn
from .reference import reference_sine

LANES = 16  # runs per block: 4 ymm registers of float64 per quantity

#: Columns of the metrics array returned by :func:`run_batch`.
METRIC_COLUMNS: tuple[str, ...] = (
    "rms_error_deg",
    "max_error_deg",
    "chattering",
    "saturation",
    "peak_command_V",
    "diverged",
)

#: Channels of a trace row: t, θ, θd, e [rad], u_cmd, u [V], τL = A·PL [N·m], s1, s2.
TRACE_CHANNELS: tuple[str, ...] = ("t", "theta", "theta_d", "e", "u_cmd", "u", "tau_L", "s1", "s2")

#: Columns of the per-scenario true-plant array: nominal values with relative errors applied.
TRUE_COLUMNS: tuple[str, ...] = ("I", "B", "V01", "V02", "kt", "beta")

#: Columns of the per-scenario disturbance array.
SCEN_COLUMNS: tuple[str, ...] = (
    "leakage_scale",
    "friction",
    "delta_f_before",
    "delta_f_after",
    "switch_time",
)


@nb.njit(cache=True, inline="always")
def rk4_step(
    th: float,
    om: float,
    p1: float,
    p2: float,
    h: float,
    u0: float,
    um: float,
    u1: float,
    opdf: float,
    leak: float,
    fric: float,
    A: float,
    I: float,
    B: float,
    V01: float,
    V02: float,
    Ps: float,
    Pr: float,
    kt: float,
    beta: float,
    c1: float,
    c2: float,
    c3: float,
) -> tuple[float, float, float, float]:
    """One classical RK4 step of length ``h`` [s] with the command at t, t+h/2, t+h.

    Pressures are clamped to [Pr, Ps] after the step (SPEC §1).
    """
    a1, b1, c1_, d1 = plant_rhs(
        th, om, p1, p2, u0, opdf, leak, fric, A, I, B, V01, V02, Ps, Pr, kt, beta, c1, c2, c3
    )
    hh = 0.5 * h
    a2, b2, c2_, d2 = plant_rhs(
        th + hh * a1,
        om + hh * b1,
        p1 + hh * c1_,
        p2 + hh * d1,
        um,
        opdf,
        leak,
        fric,
        A,
        I,
        B,
        V01,
        V02,
        Ps,
        Pr,
        kt,
        beta,
        c1,
        c2,
        c3,
    )
    a3, b3, c3_, d3 = plant_rhs(
        th + hh * a2,
        om + hh * b2,
        p1 + hh * c2_,
        p2 + hh * d2,
        um,
        opdf,
        leak,
        fric,
        A,
        I,
        B,
        V01,
        V02,
        Ps,
        Pr,
        kt,
        beta,
        c1,
        c2,
        c3,
    )
    a4, b4, c4_, d4 = plant_rhs(
        th + h * a3,
        om + h * b3,
        p1 + h * c3_,
        p2 + h * d3,
        u1,
        opdf,
        leak,
        fric,
        A,
        I,
        B,
        V01,
        V02,
        Ps,
        Pr,
        kt,
        beta,
        c1,
        c2,
        c3,
    )
    s = h / 6.0
    th = th + s * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    om = om + s * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
    p1 = min(max(p1 + s * (c1_ + 2.0 * c2_ + 2.0 * c3_ + c4_), Pr), Ps)
    p2 = min(max(p2 + s * (d1 + 2.0 * d2 + 2.0 * d3 + d4), Pr), Ps)
    return th, om, p1, p2


# Workspace of a block: one flat float64 array, row j of lane l at w[j * LANES + l]. One base
# pointer with constant row offsets lets LLVM prove that the rows do not alias, which it
# needs to vectorise the lane loops (separate small arrays defeat its alias analysis).
_TH, _OM, _P1, _P2, _V, _U, _UC, _OPDF, _S1, _S2 = 0, 1, 2, 3, 4, 5, 6, 7, 8, 9
_SE2, _EMAX, _SDU2, _NSAT, _PEAK, _DEAD = 10, 11, 12, 13, 14, 15
_G = 16  # 9 rows: the kernel gain row (GAIN_ROW)
_TP = _G + 9  # 6 rows: TRUE_COLUMNS
_SC = _TP + 6  # 5 rows: SCEN_COLUMNS
_LIM = _SC + 5  # divergence limit on |θ|
_NW = _LIM + 1

# Lane loops are separate functions: inlined into the time loop, Python's scoping keeps the
# loop's last values alive after it, and LLVM refuses to vectorise such loops. They compile
# without fastmath, so the vector code computes exactly the bits of the scalar code
# (closedloop.py, deploy.py); error_model="numpy" drops the division-by-zero branches.


@nb.njit(cache=True, error_model="numpy", boundscheck=False)
def _control_lanes(
    w: np.ndarray,
    t: float,
    thd: float,
    thd1: float,
    thd2: float,
    thd3: float,
    wk: float,
    ts: float,
    nom: np.ndarray,
    gmin: float,
) -> None:
    """Controller, valve clip, STABC integrator and online metrics of one sample, all lanes."""
    A, I_n, B_n, V01n, V02n = nom[0], nom[1], nom[2], nom[3], nom[4]
    Ps, Pr, kt_n, beta_n, umax = nom[5], nom[6], nom[7], nom[8], nom[12]
    L = LANES
    for l in range(L):
        th = w[_TH * L + l]
        uc, s1, s2 = control_law(
            th, w[_OM * L + l], w[_P1 * L + l], w[_P2 * L + l], thd, thd1, thd2, thd3,
            w[_V * L + l], w[_G * L + l], w[(_G + 1) * L + l], w[(_G + 2) * L + l],
            w[(_G + 3) * L + l], w[(_G + 5) * L + l], w[(_G + 6) * L + l],
            w[(_G + 7) * L + l], w[(_G + 8) * L + l],
            A, I_n, B_n, V01n, V02n, Ps, Pr, kt_n, beta_n, gmin,
        )  # fmt: skip
        ua = min(max(uc, -umax), umax)
        w[_V * L + l] = w[_V * L + l] - w[(_G + 4) * L + l] * sgn(s2) * ts
        e = th - thd
        w[_SE2 * L + l] += wk * (e * e)
        w[_EMAX * L + l] = max(w[_EMAX * L + l], wk * abs(e))
        du = ua - w[_U * L + l]
        w[_SDU2 * L + l] += wk * (du * du)
        w[_NSAT * L + l] += wk * (1.0 if abs(uc) > umax else 0.0)
        w[_PEAK * L + l] = max(w[_PEAK * L + l], wk * abs(uc))
        w[_U * L + l] = ua
        w[_UC * L + l] = uc
        w[_S1 * L + l] = s1
        w[_S2 * L + l] = s2
        # δ_f of the interval that starts at t. A blend of the two (finite) values, exact for
        # a 0/1 weight: a select between two loads becomes a load from a selected address,
        # which the vectoriser cannot analyse.
        before = 1.0 if t < w[(_SC + 4) * L + l] else 0.0
        w[_OPDF * L + l] = 1.0 + (
            before * w[(_SC + 2) * L + l] + (1.0 - before) * w[(_SC + 3) * L + l]
        )


@nb.njit(cache=True, error_model="numpy", boundscheck=False)
def _plant_lanes(w: np.ndarray, h: float, substeps: int, nom: np.ndarray) -> None:
    """``substeps`` RK4 steps of length ``h`` [s] of every lane's true plant, u held."""
    A, Ps, Pr, c1, c2, c3 = nom[0], nom[5], nom[6], nom[9], nom[10], nom[11]
    L = LANES
    for _ in range(substeps):
        for l in range(L):
            u = w[_U * L + l]
            th, om, p1, p2 = rk4_step(
                w[_TH * L + l], w[_OM * L + l], w[_P1 * L + l], w[_P2 * L + l], h, u, u, u,
                w[_OPDF * L + l], w[_SC * L + l], w[(_SC + 1) * L + l], A, w[_TP * L + l],
                w[(_TP + 1) * L + l], w[(_TP + 2) * L + l], w[(_TP + 3) * L + l], Ps, Pr,
                w[(_TP + 4) * L + l], w[(_TP + 5) * L + l], c1, c2, c3,
            )  # fmt: skip
            w[_TH * L + l] = th
            w[_OM * L + l] = om
            w[_P1 * L + l] = p1
            w[_P2 * L + l] = p2


@nb.njit(cache=True, error_model="numpy", boundscheck=False)
def _check_lanes(w: np.ndarray, pm: float) -> int:
    """Divergence rule (SPEC §1): mark and freeze diverged lanes; returns how many are dead."""
    L = LANES
    n_dead = 0
    for l in range(L):
        th = w[_TH * L + l]
        x = th + w[_OM * L + l] + w[_P1 * L + l] + w[_P2 * L + l]
        bad = (x - x != 0.0) | (abs(th) >= w[_LIM * L + l]) | (w[_DEAD * L + l] > 0.0)
        w[_DEAD * L + l] = 1.0 if bad else 0.0
        n_dead += 1 if bad else 0
        w[_TH * L + l] = 0.0 if bad else th  # a harmless state for the rest of the block
        w[_OM * L + l] = 0.0 if bad else w[_OM * L + l]
        w[_P1 * L + l] = pm if bad else w[_P1 * L + l]
        w[_P2 * L + l] = pm if bad else w[_P2 * L + l]
        w[_V * L + l] = 0.0 if bad else w[_V * L + l]
    return n_dead


@nb.njit(cache=True, parallel=True, nogil=True, error_model="numpy", boundscheck=False)
def _batch(
    nom: np.ndarray,
    gmin: float,
    true_p: np.ndarray,
    scen: np.ndarray,
    gains: np.ndarray,
    amp: float,
    w_ref: float,
    ts: float,
    n_steps: int,
    substeps: int,
    k_skip: int,
    theta_lim: np.ndarray,
    rec: np.ndarray,
    decim: int,
    trace: np.ndarray,
    out: np.ndarray,
) -> None:
    n_s = scen.shape[0]
    n_runs = n_s * gains.shape[0]
    L = LANES
    n_blocks = (n_runs + L - 1) // L
    A, Ps, Pr = nom[0], nom[5], nom[6]
    pm = 0.5 * (Ps + Pr)
    h = ts / substeps
    for blk in nb.prange(n_blocks):
        w = np.zeros(_NW * L)
        slot = np.full(L, -1, np.int64)
        any_rec = False
        for l in range(L):
            r = blk * L + l
            r0 = r if r < n_runs else blk * L  # padding lanes repeat the block's first run
            i_g, i_s = r0 // n_s, r0 % n_s
            for j in range(9):
                w[(_G + j) * L + l] = gains[i_g, j]
            for j in range(6):
                w[(_TP + j) * L + l] = true_p[i_s, j]
            for j in range(5):
                w[(_SC + j) * L + l] = scen[i_s, j]
            w[_LIM * L + l] = theta_lim[i_s]
            w[_P1 * L + l] = pm
            w[_P2 * L + l] = pm
            w[_OPDF * L + l] = 1.0
            if r < n_runs and rec[r] >= 0:
                slot[l] = rec[r]
                any_rec = True
        for k in range(n_steps):
            t = k * ts
            thd, thd1, thd2, thd3 = reference_sine(t, amp, w_ref)
            wk = 1.0 if k >= k_skip else 0.0
            _control_lanes(w, t, thd, thd1, thd2, thd3, wk, ts, nom, gmin)
            if any_rec and k % decim == 0:
                for l in range(L):
                    if slot[l] >= 0 and w[_DEAD * L + l] == 0.0:  # a diverged run's trace stops
                        row = trace[slot[l], k // decim]
                        th = w[_TH * L + l]
                        row[0], row[1], row[2] = t, th, thd
                        row[3], row[4], row[5] = th - thd, w[_UC * L + l], w[_U * L + l]
                        row[6] = A * (w[_P1 * L + l] - w[_P2 * L + l])
                        row[7], row[8] = w[_S1 * L + l], w[_S2 * L + l]
            _plant_lanes(w, h, substeps, nom)
            if _check_lanes(w, pm) == L:
                break
        n_m = max(n_steps - k_skip, 1)
        for l in range(L):
            r = blk * L + l
            if r >= n_runs:
                continue
            if w[_DEAD * L + l] > 0.0:
                for j in range(5):
                    out[r, j] = math.inf
                out[r, 5] = 1.0
            else:
                out[r, 0] = math.degrees(math.sqrt(w[_SE2 * L + l] / n_m))
                out[r, 1] = math.degrees(w[_EMAX * L + l])
                out[r, 2] = w[_SDU2 * L + l] / n_m
                out[r, 3] = w[_NSAT * L + l] / n_m
                out[r, 4] = w[_PEAK * L + l]
                out[r, 5] = 0.0


@nb.njit(cache=True)
def integrate_open_loop(
    nom: np.ndarray,
    true_p: np.ndarray,
    scen: np.ndarray,
    u_amp: float,
    u_w: float,
    h: float,
    n_steps: int,
) -> np.ndarray:
    """Integrate one true plant under the smooth command u(t) = u_amp·sin(u_w·t) [V].

    Uses the kernel's own :func:`rk4_step`, the command evaluated at the RK4 stage times.
    ``true_p`` shape (6,) and ``scen`` shape (5,) as one row of the batch arrays. Returns the
    states at t = 0, h, …, n_steps·h; shape (n_steps + 1, 4).
    """
    A, Ps, Pr, c1, c2, c3 = nom[0], nom[5], nom[6], nom[9], nom[10], nom[11]
    x = np.empty((n_steps + 1, 4))
    th, om, p1, p2 = 0.0, 0.0, 0.5 * (Ps + Pr), 0.5 * (Ps + Pr)
    x[0] = (th, om, p1, p2)
    for k in range(n_steps):
        t = k * h
        opdf = 1.0 + (scen[2] if t < scen[4] else scen[3])
        th, om, p1, p2 = rk4_step(
            th,
            om,
            p1,
            p2,
            h,
            u_amp * math.sin(u_w * t),
            u_amp * math.sin(u_w * (t + 0.5 * h)),
            u_amp * math.sin(u_w * (t + h)),
            opdf,
            scen[0],
            scen[1],
            A,
            true_p[0],
            true_p[1],
            true_p[2],
            true_p[3],
            Ps,
            Pr,
            true_p[4],
            true_p[5],
            c1,
            c2,
            c3,
        )
        x[k + 1] = (th, om, p1, p2)
    return x
