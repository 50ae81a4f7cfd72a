"""An independent plain-Python model of SPEC §1-§4, the oracle of the kernel tests.

Written from the SPEC formulas term by term, sharing no code with ``ehstune`` (only the
parameter values of ``PlantParams``), scalar and unvectorised so that it is easy to read.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ehstune.sim.plant import PlantParams

NOM = PlantParams()


def sgn(x: float) -> float:
    """sgn with sgn(0) = 0."""
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


def nominal_true(p: PlantParams = NOM) -> dict[str, float]:
    """The true-plant parameters that a scenario may perturb, at their nominal values."""
    return {k: getattr(p, k) for k in ("I", "B", "V01", "V02", "kt", "beta")}


def spec_rhs(
    x: np.ndarray | tuple[float, ...],
    u: float,
    true: dict[str, float],
    leak: float,
    friction: float,
    delta_f: float,
    p: PlantParams = NOM,
) -> list[float]:
    """SPEC §1: (θ̇, ω̇, Ṗ1, Ṗ2) of the true plant under the applied command ``u`` [V]."""
    theta, omega, p1, p2 = (float(v) for v in x)
    A, Ps, Pr = p.A, p.Ps, p.Pr
    if u >= 0.0:
        q1 = true["kt"] * u * math.sqrt(max(Ps - p1, 0.0))
        q2 = true["kt"] * u * math.sqrt(max(p2 - Pr, 0.0))
    else:
        q1 = true["kt"] * u * math.sqrt(max(p1 - Pr, 0.0))
        q2 = true["kt"] * u * math.sqrt(max(Ps - p2, 0.0))
    pl = p1 - p2
    q_li = leak * (p.c1 * pl**2 + p.c2 * p2 + p.c3)
    v1 = true["V01"] + A * theta
    v2 = true["V02"] - A * theta
    d1 = -friction * sgn(omega)
    domega = (A * pl - true["B"] * omega) / true["I"] + d1
    flow = (1.0 + delta_f) * A * omega
    dp1 = true["beta"] / v1 * (q1 - flow - q_li)
    dp2 = true["beta"] / v2 * (-q2 + flow + q_li)
    return [omega, domega, dp1, dp2]


def g_hat(sigma: float, theta: float, p1: float, p2: float, p: PlantParams = NOM) -> float:
    """SPEC §3.1 ĝ(σ) with nominal parameters, not floored."""
    if sigma >= 0:
        dp1, dp2 = p.Ps - p1, p2 - p.Pr
    else:
        dp1, dp2 = p1 - p.Pr, p.Ps - p2
    v1, v2 = p.V01 + p.A * theta, p.V02 - p.A * theta
    return (
        p.beta * p.A / p.I * p.kt * (math.sqrt(max(dp1, 0.0)) / v1 + math.sqrt(max(dp2, 0.0)) / v2)
    )


def g_hat_floor(p: PlantParams = NOM) -> float:
    """1 % of ĝ at θ = 0, P1 = P2 = (Ps + Pr)/2."""
    pm = 0.5 * (p.Ps + p.Pr)
    return 0.01 * g_hat(1.0, 0.0, pm, pm, p)


def spec_law(
    kind: str,
    g: dict[str, float],
    x: tuple[float, float, float, float],
    ref: tuple[float, float, float, float],
    v: float = 0.0,
    cross: bool = True,
    p: PlantParams = NOM,
) -> tuple[float, float, float, float]:
    """SPEC §3.1-§3.3 for measurements ``x`` and reference (θd, θ̇d, θ̈d, θd⁽³⁾):
    (u_cmd [V], s1, s2, N)."""
    theta, omega, p1, p2 = x
    thd, thd1, thd2, thd3 = ref
    A, I, B = p.A, p.I, p.B
    c, k1, eta1, eta2 = g["c"], g["k1"], g["eta1"], g["eta2"]
    e = theta - thd
    de = omega - thd1
    s1 = de + c * e
    x3 = A * (p1 - p2) / I
    x3d = (B / I) * omega + thd2 - c * de - k1 * s1 - eta1 * sgn(s1)
    s2 = x3 - x3d
    a = x3 - (B / I) * omega
    dx3d = (B / I) * a + thd3 - c * (a - thd2) - k1 * (a - thd2 + c * de)
    v1, v2 = p.V01 + A * theta, p.V02 - A * theta
    f_hat = -omega * p.beta * A**2 / I * (1 / v1 + 1 / v2)
    if kind == "stabc":
        eps = g["eta3"] / (2 * g["eta2"])
        big_x = s1 * abs(s2) / (g["lambda"] + 4 * eps**2 - 2 * eps) if cross else 0.0
        n = -big_x - f_hat + dx3d - eta2 * math.sqrt(abs(s2)) * sgn(s2) + v
    else:
        n = -s1 - f_hat + dx3d - g.get("k2", 0.0) * s2 - eta2 * sgn(s2)
    return n / max(g_hat(sgn(n), theta, p1, p2, p), g_hat_floor(p)), s1, s2, n


class LoopResult(NamedTuple):
    trace: np.ndarray  # (n_steps, 9): t, θ, θd, e, u_cmd, u, A·PL, s1, s2 at every sample
    metrics: tuple[float, ...]  # SPEC §4 and §11 (hf_cutoff_hz 50), METRIC_NAMES order
    diverged: bool


def closed_loop(
    kind: str,
    g: dict[str, float],
    scen: dict[str, float],
    n_steps: int,
    ts: float = 1e-4,
    substeps: int = 1,
    k_skip: int = 0,
    amp_deg: float = 17.0,
    w: float = 10.0,
    true: dict[str, float] | None = None,
    cross: bool = True,
    p: PlantParams = NOM,
) -> LoopResult:
    """SPEC §1-§4 closed loop: ZOH controller at ``ts``, RK4 with ``substeps`` per sample,
    pressure clamp, δ_f switch, valve clipping, online metrics over k ≥ ``k_skip``."""
    true = nominal_true(p) if true is None else true
    amp = math.radians(amp_deg)
    pm = 0.5 * (p.Ps + p.Pr)
    x = np.array([0.0, 0.0, pm, pm])
    v, u_prev = 0.0, 0.0
    rows: list[list[float]] = []
    errs, dus, sat, peak, ys = [], [], 0, 0.0, []
    y, a_hf = 0.0, 1.0 / (1.0 + 2.0 * math.pi * 50.0 * ts)
    theta_lim = 0.9 * true["V01"] / p.A
    for k in range(n_steps):
        t = k * ts
        ref = (
            amp * math.sin(w * t),
            amp * w * math.cos(w * t),
            -amp * w**2 * math.sin(w * t),
            -amp * w**3 * math.cos(w * t),
        )
        u_cmd, s1, s2, _ = spec_law(kind, g, (x[0], x[1], x[2], x[3]), ref, v, cross, p)
        u = min(max(u_cmd, -p.u_max), p.u_max)
        if kind == "stabc":
            v -= g["eta3"] * sgn(s2) * ts
        e = x[0] - ref[0]
        rows.append([t, x[0], ref[0], e, u_cmd, u, p.A * (x[2] - x[3]), s1, s2])
        y = a_hf * (y + u - u_prev) if k > 0 else 0.0
        if k >= k_skip:
            ys.append(y)
            errs.append(e)
            dus.append(u - u_prev)
            sat += abs(u_cmd) > p.u_max
            peak = max(peak, abs(u_cmd))
        u_prev = u
        df = scen["delta_f_before"] if t < scen["switch_time"] else scen["delta_f_after"]
        h = ts / substeps
        for _ in range(substeps):

            def f(y: np.ndarray, u: float = u, df: float = df) -> np.ndarray:
                return np.array(
                    spec_rhs(y, u, true, scen["leakage_scale"], scen["friction"], df, p)
                )

            k1 = f(x)
            k2 = f(x + 0.5 * h * k1)
            k3 = f(x + 0.5 * h * k2)
            k4 = f(x + h * k3)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            x[2:] = np.clip(x[2:], p.Pr, p.Ps)
        if not np.all(np.isfinite(x)) or abs(x[0]) >= theta_lim:
            inf = math.inf
            return LoopResult(np.array(rows), (inf,) * 7, True)
    ea = np.array(errs)
    metrics = (
        math.degrees(math.sqrt(float(np.mean(ea**2)))),
        math.degrees(float(np.max(np.abs(ea)))),
        float(np.mean(np.square(dus))),
        sat / len(errs),
        peak,
        float(np.mean(np.square(ys))),
        float(np.sum(np.abs(dus))) / (len(errs) * ts),  # travel: x_v = u, ideal valve
    )
    return LoopResult(np.array(rows), metrics, False)


def limited_valve_ivp(
    order: int,
    f_v: float,
    zeta: float,
    spool_limit: float,
    rate_limit: float,
    u_hold: np.ndarray,
    t_hold: float,
    leak: float = 1.0,
    p: PlantParams = NOM,
) -> np.ndarray:
    """SPEC §10's servo valve with spool stops ±S and a rate limit R as the hybrid system it
    describes, integrated by scipy's DOP853 (rtol 1e-11) from mode switch to mode switch,
    found as events; the plant of :func:`spec_rhs` at nominal values, no friction, no Δf.

    Modes: free (the linear valve), rate-limited (ẋ_v = ±R; order 2: the velocity state
    held at ±R while the free ẍ_v would push it further), at a stop (x_v = ±S, ẋ_v = 0
    while the free derivative does not pull it inward). Order 2: reaching a stop sets ẋ_v = 0
    (an inelastic stop). ``u_hold[i]`` is held for ``t_hold`` s; returns (θ, ω, P1, P2, x_v,
    ẋ_v) at the end of every hold, shape (len(u_hold), 6)."""
    from scipy.integrate import solve_ivp

    true = nominal_true(p)
    wv, big_s, big_r = 2.0 * math.pi * f_v, spool_limit, rate_limit

    def free(x: float, v: float, u: float) -> float:
        """The free valve's derivative of its outermost state (order 1 ẋ_v, order 2 ẍ_v)."""
        return wv * (u - x) if order == 1 else wv * wv * (u - x) - 2.0 * zeta * wv * v

    def rhs(_t: float, y: np.ndarray, u: float, mode: int) -> list[float]:
        d = spec_rhs(y[:4], y[4], true, leak, 0.0, 0.0, p)
        if abs(mode) == 2:
            return [*d, 0.0, 0.0]
        if abs(mode) == 1:
            return [*d, mode * big_r, 0.0]
        return [*d, *([free(y[4], 0.0, u), 0.0] if order == 1 else [y[5], free(y[4], y[5], u)])]

    def event(fn: object, direction: float) -> object:
        fn.terminal = True  # type: ignore[attr-defined]
        fn.direction = direction  # type: ignore[attr-defined]
        return fn

    pm = 0.5 * (p.Ps + p.Pr)
    y = np.array([0.0, 0.0, pm, pm, 0.0, 0.0])
    mode = 0
    out = []
    for u in (float(v) for v in u_hold):
        x = y[4]
        if abs(mode) == 2 and free(x, 0.0, u) * np.sign(mode) < 0.0:
            mode = 0  # the command pulls the spool off its stop
        if order == 1 and abs(mode) != 2:
            r = free(x, 0.0, u)
            mode = 1 if r > big_r else (-1 if r < -big_r else 0)
        if order == 2 and abs(mode) == 1 and free(x, mode * big_r, u) * mode <= 0.0:
            mode = 0
        t, n_events = 0.0, 0
        while t < t_hold:
            n_events += 1
            if n_events > 1000:
                raise RuntimeError("more than 1000 mode switches in one hold")
            evs: list[tuple[object, str]] = [
                (event(lambda _t, yy, *_a: yy[4] - big_s, 1.0), "stop+"),
                (event(lambda _t, yy, *_a: yy[4] + big_s, -1.0), "stop-"),
            ]
            if mode == 0 and order == 2:
                tol = 1e-9 * big_r  # just left the limit: it is not reached again at once
                evs += [
                    (event(lambda _t, yy, *_a, e=tol: yy[5] - big_r - e, 1.0), "rate+"),
                    (event(lambda _t, yy, *_a, e=tol: yy[5] + big_r + e, -1.0), "rate-"),
                ]
            if abs(mode) == 1:
                s = float(mode)
                vs = s * big_r
                off = s * big_r if order == 1 else 0.0  # order 1: ω_v(u − x_v) back at ±R

                def leave(_t: float, yy: np.ndarray, uu: float, *_a: object,
                          vs: float = vs, off: float = off) -> float:  # fmt: skip
                    return free(yy[4], vs, uu) - off

                evs.append((event(leave, -s), "free"))
            if abs(mode) == 2:
                evs = []
            sol = solve_ivp(
                rhs, (t, t_hold), y, args=(u, mode), method="DOP853", rtol=1e-11, atol=1e-12,
                events=[e for e, _ in evs] or None,
            )  # fmt: skip
            hit = [j for j, te in enumerate(sol.t_events or []) if te.size]
            if not hit:
                y, t = sol.y[:, -1], t_hold
                continue
            j = min(hit, key=lambda i: sol.t_events[i][0])
            t, y = float(sol.t_events[j][0]), sol.y_events[j][0].copy()
            name = evs[j][1]
            if name.startswith("stop"):
                s = 1.0 if name == "stop+" else -1.0
                y[4], y[5] = s * big_s, 0.0
                mode = int(2 * s) if free(y[4], 0.0, u) * s >= 0.0 else 0
            elif name.startswith("rate"):
                s = 1.0 if name == "rate+" else -1.0
                y[5] = s * big_r
                mode = int(s)
            else:
                mode = 0
                if order == 1:
                    y[5] = 0.0
        out.append(y.copy())
    return np.array(out)
