"""The compiled batch simulator: S scenarios × G gain sets of one controller in one call.

Runs are processed in blocks of :data:`LANES` independent closed loops. Inside a block the
state lives in small lane arrays and every per-step loop over lanes is branch-free, so LLVM
emits packed (SIMD) instructions; blocks are spread over threads with ``prange``. Metrics are
accumulated online (SPEC §4): memory without traces is O(S·G). The kernel does no I/O.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .controllers import control_law
from .plant import plant_rhs, sgn
from .reference import reference_sine

LANES = 8  # runs per SIMD block (one AVX-512 register of float64)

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


@nb.njit(cache=True, parallel=True)
def _batch(
    nom: np.ndarray,
    gmin: float,
    true_p: np.ndarray,
    scen: np.ndarray,
    gains: np.ndarray,
    amp: float,
    w: float,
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
    n_blocks = (n_runs + LANES - 1) // LANES
    A, I_n, B_n, V01n, V02n = nom[0], nom[1], nom[2], nom[3], nom[4]
    Ps, Pr, kt_n, beta_n = nom[5], nom[6], nom[7], nom[8]
    c1, c2, c3, umax = nom[9], nom[10], nom[11], nom[12]
    pm = 0.5 * (Ps + Pr)
    h = ts / substeps
    for blk in nb.prange(n_blocks):
        # lane parameters (padding lanes repeat the block's first run and are discarded)
        run = np.empty(LANES, np.int64)
        for l in range(LANES):
            r = blk * LANES + l
            run[l] = r if r < n_runs else blk * LANES
        g = np.empty((9, LANES))
        tp = np.empty((6, LANES))
        sc = np.empty((5, LANES))
        lim = np.empty(LANES)
        slot = np.empty(LANES, np.int64)
        for l in range(LANES):
            r = run[l]
            i_g, i_s = r // n_s, r % n_s
            for j in range(9):
                g[j, l] = gains[i_g, j]
            for j in range(6):
                tp[j, l] = true_p[i_s, j]
            for j in range(5):
                sc[j, l] = scen[i_s, j]
            lim[l] = theta_lim[i_s]
            slot[l] = rec[r] if blk * LANES + l < n_runs else -1
        any_rec = False
        for l in range(LANES):
            any_rec = any_rec or slot[l] >= 0
        th = np.zeros(LANES)
        om = np.zeros(LANES)
        p1 = np.full(LANES, pm)
        p2 = np.full(LANES, pm)
        v = np.zeros(LANES)
        u = np.zeros(LANES)
        ucmd = np.zeros(LANES)
        opdf = np.ones(LANES)
        s1a = np.zeros(LANES)
        s2a = np.zeros(LANES)
        se2 = np.zeros(LANES)
        emax = np.zeros(LANES)
        sdu2 = np.zeros(LANES)
        nsat = np.zeros(LANES)
        peak = np.zeros(LANES)
        dead = np.zeros(LANES)
        for k in range(n_steps):
            t = k * ts
            thd, thd1, thd2, thd3 = reference_sine(t, amp, w)
            wk = 1.0 if k >= k_skip else 0.0
            for l in range(LANES):  # controller, metrics (vectorised)
                uc, s1, s2 = control_law(
                    th[l],
                    om[l],
                    p1[l],
                    p2[l],
                    thd,
                    thd1,
                    thd2,
                    thd3,
                    v[l],
                    g[0, l],
                    g[1, l],
                    g[2, l],
                    g[3, l],
                    g[5, l],
                    g[6, l],
                    g[7, l],
                    g[8, l],
                    A,
                    I_n,
                    B_n,
                    V01n,
                    V02n,
                    Ps,
                    Pr,
                    kt_n,
                    beta_n,
                    gmin,
                )
                ua = min(max(uc, -umax), umax)
                v[l] = v[l] - g[4, l] * sgn(s2) * ts
                e = th[l] - thd
                se2[l] += wk * (e * e)
                emax[l] = max(emax[l], wk * abs(e))
                du = ua - u[l]
                sdu2[l] += wk * (du * du)
                nsat[l] += wk * (1.0 if abs(uc) > umax else 0.0)
                peak[l] = max(peak[l], wk * abs(uc))
                u[l] = ua
                ucmd[l] = uc
                s1a[l] = s1
                s2a[l] = s2
                opdf[l] = 1.0 + (sc[2, l] if t < sc[4, l] else sc[3, l])
            if any_rec and k % decim == 0:
                for l in range(LANES):
                    if slot[l] >= 0 and dead[l] == 0.0:  # a diverged run's trace stops (NaN)
                        row = trace[slot[l], k // decim]
                        row[0], row[1], row[2] = t, th[l], thd
                        row[3], row[4], row[5] = th[l] - thd, ucmd[l], u[l]
                        row[6], row[7], row[8] = A * (p1[l] - p2[l]), s1a[l], s2a[l]
            for _ in range(substeps):
                for l in range(LANES):  # plant (vectorised)
                    th[l], om[l], p1[l], p2[l] = rk4_step(
                        th[l],
                        om[l],
                        p1[l],
                        p2[l],
                        h,
                        u[l],
                        u[l],
                        u[l],
                        opdf[l],
                        sc[0, l],
                        sc[1, l],
                        A,
                        tp[0, l],
                        tp[1, l],
                        tp[2, l],
                        tp[3, l],
                        Ps,
                        Pr,
                        tp[4, l],
                        tp[5, l],
                        c1,
                        c2,
                        c3,
                    )
            n_dead = 0.0
            for l in range(LANES):  # divergence: freeze the lane at a harmless state
                x = th[l] + om[l] + p1[l] + p2[l]
                bad = (not (x - x == 0.0)) or abs(th[l]) >= lim[l]
                d = 1.0 if (bad or dead[l] > 0.0) else 0.0
                dead[l] = d
                n_dead += d
                th[l] = 0.0 if d > 0.0 else th[l]
                om[l] = 0.0 if d > 0.0 else om[l]
                p1[l] = pm if d > 0.0 else p1[l]
                p2[l] = pm if d > 0.0 else p2[l]
                v[l] = 0.0 if d > 0.0 else v[l]
            if n_dead == LANES:
                break
        n_m = max(n_steps - k_skip, 1)
        for l in range(LANES):
            r = blk * LANES + l
            if r >= n_runs:
                continue
            if dead[l] > 0.0:
                for j in range(5):
                    out[r, j] = math.inf
                out[r, 5] = 1.0
            else:
                out[r, 0] = math.degrees(math.sqrt(se2[l] / n_m))
                out[r, 1] = math.degrees(emax[l])
                out[r, 2] = sdu2[l] / n_m
                out[r, 3] = nsat[l] / n_m
                out[r, 4] = peak[l]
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
