"""The compiled batch simulator's controller-independent parts: RK4, lane steps, metrics.

The time loops that call a controller's law (the batch kernel and the recorder) are built per
controller by :mod:`ehstune.sim.lawloops` from these pieces.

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

from .plant import PLANT_FIELDS, plant_rhs
from .reference import reference_eval

LANES = 16  # runs per block: 4 ymm registers of float64 per quantity

#: Columns of the metrics array returned by :func:`run_batch`.
METRIC_COLUMNS: tuple[str, ...] = (
    "rms_error_deg",
    "max_error_deg",
    "chattering",
    "saturation",
    "peak_command_V",
    "hf_power",
    "travel",
    "diverged",
)

_M_RMS, _M_MAX, _M_CHAT, _M_SAT, _M_PEAK, _M_HF, _M_TRAV, _M_DIV = (
    METRIC_COLUMNS.index(n) for n in METRIC_COLUMNS
)
assert METRIC_COLUMNS[-1] == "diverged"  # the metrics proper come first
#: Width of a run's row of metrics; the per-phase columns of ehstune.sim.phases follow it.
N_METRIC_COLUMNS = len(METRIC_COLUMNS)

#: Channels of a trace row: t, θ, θd, e [rad], u_cmd, u [V], τL = A·PL [N·m], s1, s2.
TRACE_CHANNELS: tuple[str, ...] = ("t", "theta", "theta_d", "e", "u_cmd", "u", "tau_L", "s1", "s2")

#: Positions of the trace channels (the batch kernel writes them by these names).
TRACE_INDEX: dict[str, int] = {n: j for j, n in enumerate(TRACE_CHANNELS)}
T_T, T_TH, T_THD, T_E, T_UC, T_U, T_TAU, T_S1, T_S2 = (TRACE_INDEX[n] for n in TRACE_CHANNELS)

#: Columns of a recorded closed-loop trace (SI units): time, measurements (θ, ω, P1, P2) at t_k,
#: reference and its three derivatives, u_cmd and the applied u; then the controller's state
#: used at t_k (its spec's ``state`` names).
RECORD_BASE: tuple[str, ...] = (
    "t", "theta", "omega", "p1", "p2", "theta_d", "theta_d1", "theta_d2", "theta_d3",
    "u_cmd", "u",
)  # fmt: skip
R_T, R_X, R_REF = RECORD_BASE.index("t"), RECORD_BASE.index("theta"), RECORD_BASE.index("theta_d")
R_UCMD, R_U = RECORD_BASE.index("u_cmd"), RECORD_BASE.index("u")
R_STATE = len(RECORD_BASE)
#: Columns after the controller state: the true θ [rad], the command acting during
#: [t_k, t_{k+1}) [V] (u delayed, SPEC §10), the spool position x_v at t_k [V], the true
#: ω [rad/s], P1 and P2 [Pa] at t_k (the plant's state, whatever the sensors report), and the
#: reference the law received, θr and its three derivatives (θd's without a governor).
RECORD_PLANT: tuple[str, ...] = (
    "theta_true", "u_act", "x_v", "omega_true", "p1_true", "p2_true", "theta_r", "theta_r1",
    "theta_r2", "theta_r3",
)  # fmt: skip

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


# Workspace of a block: one flat float64 array, row j of lane l at w[j * L + l] (L = LANES in
# the kernel, 1 in the recorder and the limit replay). One base pointer with constant row
# offsets lets LLVM prove that the rows do not alias, which it needs to vectorise the lane
# loops (separate small arrays defeat its alias analysis). The controller's rows (its state,
# then its kernel gain row) follow the fixed rows; their layout is in ehstune.sim.lawloops.

#: Fixed rows of a lane: plant state, applied and unclipped command, 1 + δ_f of the current
#: interval, the law's two diagnostics, the online metric accumulators and the dead flag.
LANE_ROWS: tuple[str, ...] = (
    "theta", "omega", "p1", "p2", "u", "u_cmd", "one_plus_df", "s1", "s2",
    "se2", "emax", "sdu2", "nsat", "peak", "dead", "hf_y", "hf_sum", "travel", "xv_prev",
    "xv", "vv", "omega_v", "zeta", "load", "load_acc", "load_time", "delay",
    "theta_m", "omega_m", "p1_m", "p2_m", "xv_max", "vv_max",
)  # fmt: skip
_TH, _OM, _P1, _P2, _U, _UC, _OPDF, _S1, _S2 = (LANE_ROWS.index(n) for n in LANE_ROWS[:9])
_SE2, _EMAX, _SDU2, _NSAT, _PEAK, _DEAD = (LANE_ROWS.index(n) for n in LANE_ROWS[9:15])
_HFY, _HFS, _TRAV, _XVP = (LANE_ROWS.index(n) for n in LANE_ROWS[15:19])
# Deployment effects (SPEC §10, ehstune.sim.effects): valve states x_v [V], ẋ_v [V/s], ω_v
# [rad/s], ζ; T_L/I of the current interval, T_L/I, t_L [s], delay d; the measurements.
_XV, _VV, _WV, _ZETA, _LOAD, _LACC, _LTIME, _DELAY = (LANE_ROWS.index(n) for n in LANE_ROWS[19:27])
_THM = LANE_ROWS.index("theta_m")  # θm, ωm, P1m, P2m follow in the order of the state rows
# the valve's stops |x_v| ≤ xv_max [V] and rate limit |ẋ_v| ≤ vv_max [V/s] (+inf: none)
_XVMAX, _VVMAX = LANE_ROWS.index("xv_max"), LANE_ROWS.index("vv_max")
assert LANE_ROWS[:4] == RECORD_BASE[R_X : R_X + 4]  # the recorder copies them as a block
_TP = len(LANE_ROWS)  # TRUE_COLUMNS rows
_SC = _TP + len(TRUE_COLUMNS)  # SCEN_COLUMNS rows
_LIM = _SC + len(SCEN_COLUMNS)  # divergence limit on |θ|
CTRL_ROW = _LIM + 1  # first row of the controller (state, then gains)
# Columns of the plant array (PLANT_FIELDS) and of the true-plant and scenario rows.
_NA, _NPS, _NPR, _NC1, _NC2, _NC3 = (
    PLANT_FIELDS.index(n) for n in ("A", "Ps", "Pr", "c1", "c2", "c3")
)
_TI, _TB, _TV1, _TV2, _TKT, _TBETA = (TRUE_COLUMNS.index(n) for n in TRUE_COLUMNS)
_SLEAK, _SFRIC, _SDFB, _SDFA, _SSW = (SCEN_COLUMNS.index(n) for n in SCEN_COLUMNS)

# Lane loops are separate functions: inlined into the time loop, Python's scoping keeps the
# loop's last values alive after it, and LLVM refuses to vectorise such loops. They compile
# without fastmath, so the vector code computes exactly the bits of the scalar code
# (recorder, runtime); error_model="numpy" drops the division-by-zero branches.


@nb.njit(cache=True, inline="always")
def init_lane(
    w: np.ndarray, l: int, L: int, tp: np.ndarray, sc: np.ndarray, lim: float, pm: float
) -> None:
    """Initial state of one lane (SPEC §1): θ = ω = 0, P1 = P2 = ``pm``, controller state 0.

    ``w`` must be zero on entry; ``tp``, ``sc`` are the lane's true-plant and scenario rows.
    """
    for j in range(tp.shape[0]):
        w[(_TP + j) * L + l] = tp[j]
    for j in range(sc.shape[0]):
        w[(_SC + j) * L + l] = sc[j]
    w[_LIM * L + l] = lim
    w[_P1 * L + l] = pm
    w[_P2 * L + l] = pm
    w[_OPDF * L + l] = 1.0


@nb.njit(cache=True, inline="always")
def set_interval(w: np.ndarray, l: int, L: int, t: float) -> None:
    """1 + δ_f of the sample interval that starts at ``t`` [s] (SPEC §1)."""
    # A blend of the two (finite) values, exact for a 0/1 weight: a select between two loads
    # becomes a load from a selected address, which the vectoriser cannot analyse.
    before = 1.0 if t < w[(_SC + _SSW) * L + l] else 0.0
    w[_OPDF * L + l] = 1.0 + (
        before * w[(_SC + _SDFB) * L + l] + (1.0 - before) * w[(_SC + _SDFA) * L + l]
    )


@nb.njit(cache=True, inline="always")
def plant_consts(nom: np.ndarray) -> tuple[float, float, float, float, float, float]:
    """(A, Ps, Pr, c1, c2, c3) of the plant array: the parameters no scenario perturbs.

    Read once per call, outside the lane loops: loads from a second array inside them would
    make LLVM doubt that ``w`` and ``nom`` do not alias, and it would not vectorise."""
    return nom[_NA], nom[_NPS], nom[_NPR], nom[_NC1], nom[_NC2], nom[_NC3]


@nb.njit(cache=True, inline="always")
def plant_lane(
    w: np.ndarray, l: int, L: int, h: float, pc: tuple[float, float, float, float, float, float]
) -> tuple[float, float, float, float]:
    """One RK4 step of length ``h`` [s] of one lane's true plant, the command u held; returns
    the new (θ, ω, P1, P2) for :func:`set_plant`. ``pc`` from :func:`plant_consts`.

    Computing and storing are two inlined functions: with the stores inside the computing
    one, LLVM does not vectorise the lane loop (checked with inspect_asm)."""
    A, Ps, Pr, c1, c2, c3 = pc
    u = w[_U * L + l]
    th, om, p1, p2 = rk4_step(
        w[_TH * L + l], w[_OM * L + l], w[_P1 * L + l], w[_P2 * L + l], h, u, u, u,
        w[_OPDF * L + l], w[(_SC + _SLEAK) * L + l], w[(_SC + _SFRIC) * L + l], A,
        w[(_TP + _TI) * L + l], w[(_TP + _TB) * L + l], w[(_TP + _TV1) * L + l],
        w[(_TP + _TV2) * L + l], Ps, Pr, w[(_TP + _TKT) * L + l],
        w[(_TP + _TBETA) * L + l], c1, c2, c3,
    )  # fmt: skip
    return th, om, p1, p2


@nb.njit(cache=True, inline="always")
def set_plant(w: np.ndarray, l: int, L: int, x: tuple[float, float, float, float]) -> None:
    """Store a lane's plant state (θ, ω, P1, P2)."""
    w[_TH * L + l] = x[0]
    w[_OM * L + l] = x[1]
    w[_P1 * L + l] = x[2]
    w[_P2 * L + l] = x[3]


@nb.njit(cache=True, inline="always")
def lane_bad(w: np.ndarray, l: int, L: int) -> bool:
    """Divergence rule (SPEC §1): a non-finite state or |θ| at the limit."""
    th = w[_TH * L + l]
    x = th + w[_OM * L + l] + w[_P1 * L + l] + w[_P2 * L + l]
    return (x - x != 0.0) | (abs(th) >= w[_LIM * L + l])


@nb.njit(cache=True, inline="always")
def accumulate(
    w: np.ndarray, l: int, L: int, e: float, uc: float, ua: float, xv: float, wk: float,
    umax: float, hf_a: float,
) -> None:  # fmt: skip
    """Online metrics of one sample (SPEC §4, §11) with weight ``wk`` (1 inside the window).

    ``ua`` is the command acting during [t_k, t_{k+1}), ``xv`` the spool position at t_k and
    ``hf_a`` the high-pass coefficient a of SPEC §11 (pass 0 at k = 0: y_0 = 0)."""
    # Running maxima as selects: the builtin max() of an inlined function stays a branch
    # that LLVM's vectoriser cannot turn into a blend (checked with inspect_asm).
    w[_SE2 * L + l] += wk * (e * e)
    m = wk * abs(e)
    w[_EMAX * L + l] = m if m > w[_EMAX * L + l] else w[_EMAX * L + l]
    du = ua - w[_U * L + l]
    w[_SDU2 * L + l] += wk * (du * du)
    w[_NSAT * L + l] += wk * (1.0 if abs(uc) > umax else 0.0)
    m = wk * abs(uc)
    w[_PEAK * L + l] = m if m > w[_PEAK * L + l] else w[_PEAK * L + l]
    y = hf_a * (w[_HFY * L + l] + du)
    w[_HFY * L + l] = y
    w[_HFS * L + l] += wk * (y * y)
    w[_TRAV * L + l] += wk * abs(xv - w[_XVP * L + l])
    w[_XVP * L + l] = xv


@nb.njit(cache=True, error_model="numpy", boundscheck=False)
def _plant_lanes(w: np.ndarray, h: float, substeps: int, nom: np.ndarray) -> None:
    """``substeps`` RK4 steps of length ``h`` [s] of every lane's true plant, u held."""
    pc = plant_consts(nom)
    for _ in range(substeps):
        for l in range(LANES):
            set_plant(w, l, LANES, plant_lane(w, l, LANES, h, pc))


@nb.njit(cache=True, error_model="numpy", boundscheck=False)
def _check_lanes(w: np.ndarray, pm: float, z0: int, nz: int) -> int:
    """Mark and freeze diverged lanes; returns how many are dead. ``z0``, ``nz``: the rows
    of the controller state, reset to 0 in a dead lane (a harmless state for the block)."""
    L = LANES
    n_dead = 0
    for l in range(L):
        bad = lane_bad(w, l, L) | (w[_DEAD * L + l] > 0.0)
        w[_DEAD * L + l] = 1.0 if bad else 0.0
        n_dead += 1 if bad else 0
        w[_TH * L + l] = 0.0 if bad else w[_TH * L + l]
        w[_OM * L + l] = 0.0 if bad else w[_OM * L + l]
        w[_P1 * L + l] = pm if bad else w[_P1 * L + l]
        w[_P2 * L + l] = pm if bad else w[_P2 * L + l]
    for j in range(nz):
        for l in range(L):
            w[(z0 + j) * L + l] = 0.0 if w[_DEAD * L + l] > 0.0 else w[(z0 + j) * L + l]
    return n_dead


@nb.njit(cache=True)
def finish_lane(w: np.ndarray, l: int, L: int, n_m: int, ts: float, out: np.ndarray) -> None:
    """Metrics of a finished lane into ``out`` (METRIC_COLUMNS); +inf when it diverged.
    ``n_m`` samples of ``ts`` [s] in the metric window."""
    if w[_DEAD * L + l] > 0.0:
        for j in range(_M_DIV):
            out[j] = math.inf
        out[_M_DIV] = 1.0
    else:
        out[_M_RMS] = math.degrees(math.sqrt(w[_SE2 * L + l] / n_m))
        out[_M_MAX] = math.degrees(w[_EMAX * L + l])
        out[_M_CHAT] = w[_SDU2 * L + l] / n_m
        out[_M_SAT] = w[_NSAT * L + l] / n_m
        out[_M_PEAK] = w[_PEAK * L + l]
        out[_M_HF] = w[_HFS * L + l] / n_m
        out[_M_TRAV] = w[_TRAV * L + l] / (n_m * ts)
        out[_M_DIV] = 0.0


@nb.njit(cache=True)
def replay_command(
    nom: np.ndarray, tp: np.ndarray, sc: np.ndarray, u_hold: np.ndarray, hc: float,
    refp: np.ndarray, ts: float, n_steps: int, k_skip: int,
) -> float:  # fmt: skip
    """Mean squared error [rad²] of the held command ``u_hold`` (one value per ``hc`` s) on
    the exact plant of one scenario, with the kernel's own lane steps (one lane); ``refp`` the
    reference's parameters (``Reference.params()``)."""
    w = np.zeros(CTRL_ROW)
    init_lane(w, 0, 1, tp, sc, 0.0, 0.5 * (nom[_NPS] + nom[_NPR]))
    pc = plant_consts(nom)
    se2 = 0.0
    for k in range(n_steps):
        t = k * ts
        e = w[_TH] - reference_eval(t, refp)[0]
        se2 += e * e if k >= k_skip else 0.0
        w[_U] = u_hold[min(int(t / hc + 1e-9), u_hold.size - 1)]
        set_interval(w, 0, 1, t)
        set_plant(w, 0, 1, plant_lane(w, 0, 1, ts, pc))
    return se2 / max(n_steps - k_skip, 1)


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
    A, Ps, Pr = nom[_NA], nom[_NPS], nom[_NPR]
    c1, c2, c3 = nom[_NC1], nom[_NC2], nom[_NC3]
    x = np.empty((n_steps + 1, 4))
    th, om, p1, p2 = 0.0, 0.0, 0.5 * (Ps + Pr), 0.5 * (Ps + Pr)
    x[0] = (th, om, p1, p2)
    for k in range(n_steps):
        t = k * h
        opdf = 1.0 + (scen[_SDFB] if t < scen[_SSW] else scen[_SDFA])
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
            scen[_SLEAK],
            scen[_SFRIC],
            A,
            true_p[_TI],
            true_p[_TB],
            true_p[_TV1],
            true_p[_TV2],
            Ps,
            Pr,
            true_p[_TKT],
            true_p[_TBETA],
            c1,
            c2,
            c3,
        )
        x[k + 1] = (th, om, p1, p2)
    return x
