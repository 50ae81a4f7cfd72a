"""Stability checks of SPEC §6 and the optimizer's constraint values built from them.

Every check returns a margin that is positive exactly when its condition holds. What each
one guarantees, in plain words (continuous time, unsaturated valve; the Ts sampling and the
±u_max clip are *not* covered, and with the paper's gains the valve saturates most of the
time — SPEC §9 — so a passed check is not a tracking guarantee):

- ``outer`` (η1 > δ0): with the corrected virtual control of SPEC §3.1,
  ṡ1 = s2 − k1·s1 − η1·sgn(s1) + d1, so V1 = s1²/2 decreases whenever s2 = 0: s1 reaches zero
  in finite time and then e → 0 at rate c. Every backstepping controller needs it.
- ``bsmc_inner`` (η2 > D2): with V = (s1² + s2²)/2 the BSMC gives
  V̇ ≤ −k1·s1² − k2·s2² − (η1 − δ0)·|s1| − (η2 − D2)·|s2| < 0, so (with ``outer``) both
  surfaces reach zero in finite time.
- ``paper``: the STABC condition printed in the paper, evaluated exactly as printed with
  ε = η3/(2η2). It is derived at one sign vertex of the perturbation only and is the boundary
  of Q + εI > 0, so it is not a proof by itself. It is also not homogeneous in the gains (its
  "+1" and λ terms do not scale), so it depends on the time unit.
- ``lmi``: a common P ≻ 0 with AᵢᵀP + PAᵢ ⪯ −t·I (t > 0) at the four vertices of
  A(ϱ) = [[−(η2 − ϱ1)/2, 1/2], [−(η3 − ϱ2), 0]], |ϱ1| ≤ δ1, |ϱ2| ≤ δ2, is a quadratic
  Lyapunov function V = ζᵀPζ of ζ = (|s2|^½·sgn s2, v + d22) (Moreno–Osorio): s2 and the
  integrator reach zero in finite time for every admissible perturbation. The cross term
  X = s1·|s2|/(λ+4ε²−2ε) is not part of it (exact for ``cross_term = "none"``; otherwise X
  must be covered by δ1). A failed LMI does not prove instability: quadratic Lyapunov
  functions are conservative and the bounds are only sufficient. For δ1 = 0 the LMI is
  feasible exactly when η2' > √2·(√(η3'+1) − √(η3'−1)) with η3' > 1 (normalised values; the
  Shorten–Narendra condition for two vertices that differ by a rank-one matrix).

The LMI is solved with cvxpy (Clarabel, SCS as fallback) after the homogeneity scaling
(η2, η3, δ1, δ2) → (η2/√δ2, η3/δ2, δ1/√δ2, 1) (for δ2 = 0: η3 → 1 instead), with
trace P = 1 and t maximised; the returned P is verified with numpy.
"""

from __future__ import annotations

import math
import threading
import warnings
from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np

from ..controllers import Gains, get
from .bounds import BoundEvent, PerturbationBounds, estimate_bounds, estimate_study_bounds

__all__ = [
    "CHECK_FUNCTIONS",
    "FAILED_CONSTRAINT",
    "MODES",
    "SIMULATION_ONLY",
    "Assessment",
    "BoundEvent",
    "CheckResult",
    "LmiResult",
    "PerturbationBounds",
    "assess",
    "certificate_of",
    "check_all",
    "check_bsmc_inner",
    "check_lmi",
    "check_outer",
    "check_paper_inequality",
    "checks_of",
    "constraint_names",
    "constraint_values",
    "estimate_bounds",
    "estimate_study_bounds",
    "lmi_normalise",
    "lmi_vertices",
    "paper_bound",
    "solve_lmi",
]

#: Words used where a controller has no analytic check (its spec lists none).
SIMULATION_ONLY = "no analytic stability certificate: simulation only"
#: Constraint value used when a check cannot be evaluated (solver failure): infeasible.
FAILED_CONSTRAINT = 100.0
_CAP = 100.0  # constraint values are clipped to [−_CAP, _CAP]
_T_REF = 1e-3  # LMI constraint −asinh(t/_T_REF): ≈ −t/1e-3 near 0, logarithmic beyond
_KEY_DIGITS = 12  # significant digits of the normalised values that key the LMI cache


class CheckResult(NamedTuple):
    """One condition: ``margin`` > 0 exactly when ``ok``; ``detail`` is one readable line."""

    margin: float
    ok: bool
    detail: str


class LmiResult(NamedTuple):
    """The four-vertex LMI of SPEC §6 in normalised coordinates.

    ``t``: min over vertices of λmin(−(AᵢᵀP + PAᵢ)) for the returned P (trace 1), computed
    with numpy; ``margin`` = t − tolerance (positive iff certified, NaN if the solver failed);
    ``t_solver``: the solver's optimum; ``status``: cvxpy status or ``"solver_error"``;
    ``P``: (2, 2) read-only, or None; ``vertices``: (4, 2, 2) normalised Aᵢ;
    ``normalised``: (η2', η3', δ1', δ2').
    """

    margin: float
    ok: bool
    detail: str
    t: float
    t_solver: float
    status: str
    solver: str
    P: np.ndarray | None
    vertices: np.ndarray
    normalised: tuple[float, float, float, float]

    def as_check(self) -> CheckResult:
        return CheckResult(self.margin, self.ok, self.detail)


def _log_margin(value: float, bound: float) -> float:
    """log(value/bound); +inf when the bound is 0 (the condition holds for any value > 0),
    −inf when it is +inf or NaN (an overflowing bound holds for no value). Taken as a
    difference of logs so that value/bound cannot underflow to 0."""
    if not bound < math.inf:
        return -math.inf
    return math.inf if bound <= 0.0 else math.log(value) - math.log(bound)


def check_outer(gains: Gains, bounds: PerturbationBounds) -> CheckResult:
    """Outer loop η1 > δ0 [rad/s²]; margin log(η1/δ0)."""
    eta1 = gains["eta1"]
    m = _log_margin(eta1, bounds.delta0)
    ok = m > 0.0
    return CheckResult(
        m, ok, f"eta1 = {eta1:.4g} {'>' if ok else '<='} delta0 = {bounds.delta0:.4g} rad/s^2"
    )


def check_bsmc_inner(gains: Gains, bounds: PerturbationBounds) -> CheckResult:
    """First-order sliding inner loop η2 > D2 [rad/s³] (SPEC §6); margin log(η2/D2)."""
    eta2 = gains["eta2"]
    m = _log_margin(eta2, bounds.D2)
    ok = m > 0.0
    return CheckResult(
        m, ok, f"eta2 = {eta2:.4g} {'>' if ok else '<='} D2 = {bounds.D2:.4g} rad/s^3"
    )


def paper_bound(eps: float, lambda_: float, delta1: float, delta2: float) -> float:
    """Right-hand side of the paper's STABC inequality, exactly as printed:

    [δ1(λ+4ε²) − ε(4δ2+1)]/λ + [2εδ1 − 2δ2 − λ − 4ε²]²/(12ελ).

    A result beyond the float range (the square overflows, 12ελ underflows to 0, or ∞ − ∞)
    is +inf: the inequality then holds for no finite η2.
    """
    e, lam = eps, lambda_
    try:
        first = (delta1 * (lam + 4.0 * e * e) - e * (4.0 * delta2 + 1.0)) / lam
        second = (2.0 * e * delta1 - 2.0 * delta2 - lam - 4.0 * e * e) ** 2 / (12.0 * e * lam)
    except (OverflowError, ZeroDivisionError):
        return math.inf
    total = first + second
    return total if math.isfinite(total) or total == -math.inf else math.inf


def check_paper_inequality(gains: Gains, bounds: PerturbationBounds) -> CheckResult:
    """The paper's η2 > bound(ε, λ, δ1, δ2) with ε = η3/(2η2); margin log(η2/bound).

    Not a proof by itself (see the module docstring); reported because users ask for it.
    """
    eta2, eps, lam = gains["eta2"], gains["eps"], gains["lambda"]
    bound = paper_bound(eps, lam, bounds.delta1, bounds.delta2)
    m = _log_margin(eta2, bound)
    ok = m > 0.0
    return CheckResult(
        m,
        ok,
        f"eta2 = {eta2:.4g} {'>' if ok else '<='} printed bound {bound:.4g} "
        f"(eps = {eps:.4g}, lambda = {lam:.4g})",
    )


def lmi_normalise(
    eta2: float, eta3: float, delta1: float, delta2: float
) -> tuple[float, float, float, float]:
    """Homogeneity scaling (η2·s, η3·s², δ1·s, δ2·s²) with s = 1/√δ2, or s = 1/√η3 if δ2 = 0."""
    s = 1.0 / math.sqrt(delta2 if delta2 > 0.0 else eta3)
    return eta2 * s, eta3 * s * s, delta1 * s, delta2 * s * s


def lmi_vertices(eta2: float, eta3: float, delta1: float, delta2: float) -> np.ndarray:
    """A(ϱ) = [[−(η2 − ϱ1)/2, 1/2], [−(η3 − ϱ2), 0]] at ϱ1 = ∓δ1, ϱ2 = ∓δ2; shape (4, 2, 2)."""
    out = np.zeros((4, 2, 2))
    for i, (r1, r2) in enumerate(
        ((-delta1, -delta2), (-delta1, delta2), (delta1, -delta2), (delta1, delta2))
    ):
        out[i] = [[-(eta2 - r1) / 2.0, 0.5], [-(eta3 - r2), 0.0]]
    return out


class _LmiProblem:
    """The parametrised cvxpy problem (built once, DPP) and a lock for its parameters."""

    def __init__(self) -> None:
        import cvxpy as cp

        self.P = cp.Variable((2, 2), symmetric=True)
        self.t = cp.Variable()
        self.A = [cp.Parameter((2, 2)) for _ in range(4)]
        cons = [self.P >> 0, cp.trace(self.P) == 1]
        cons += [-(a.T @ self.P + self.P @ a) - self.t * np.eye(2) >> 0 for a in self.A]
        self.problem = cp.Problem(cp.Maximize(self.t), cons)
        self.lock = threading.Lock()

    def solve(self, vertices: np.ndarray) -> tuple[str, str, float, np.ndarray | None]:
        """(status, solver, t, P) for the four vertices; never raises for solver failures."""
        status, solver = "solver_error", ""
        with self.lock:
            for a, v in zip(self.A, vertices, strict=True):
                a.value = v
            for name, opts in (("CLARABEL", {}), ("SCS", {"eps": 1e-9, "max_iters": 20000})):
                solver = name
                try:
                    with warnings.catch_warnings():  # "inaccurate" is reported in the status
                        warnings.simplefilter("ignore", UserWarning)
                        self.problem.solve(solver=name, warm_start=False, **opts)
                except Exception as err:  # any solver/interface failure becomes a status
                    status = f"solver_error ({err.__class__.__name__}: {str(err)[:80]})"
                    continue
                status = str(self.problem.status)
                if status in ("optimal", "optimal_inaccurate") and self.P.value is not None:
                    return status, name, float(self.t.value), np.array(self.P.value)  # type: ignore[arg-type]
        return status, solver, math.nan, None


@lru_cache(maxsize=1)
def _problem() -> _LmiProblem:
    return _LmiProblem()


def _verify(p: np.ndarray, vertices: np.ndarray) -> tuple[float, float, np.ndarray]:
    """(t, λmin(P), P) for P symmetrised and scaled to trace 1, by numpy eigenvalues."""
    p = 0.5 * (p + p.T)
    p = p / np.trace(p)
    t = min(float(np.linalg.eigvalsh(-(a.T @ p + p @ a))[0]) for a in vertices)
    return t, float(np.linalg.eigvalsh(p)[0]), p


def _uncached_lmi(eta2n: float, eta3n: float, delta1n: float, delta2n: float) -> LmiResult:
    verts = lmi_vertices(eta2n, eta3n, delta1n, delta2n)
    verts.flags.writeable = False  # results are shared by the cache
    norm = (eta2n, eta3n, delta1n, delta2n)
    status, solver, t_solver, p = _problem().solve(verts)
    if p is None or not (np.all(np.isfinite(p)) and np.trace(p) > 0.0):
        detail = f"LMI not evaluated: {solver or 'no solver'} status {status}"
        return LmiResult(math.nan, False, detail, math.nan, t_solver, status, solver, None,
                         verts, norm)  # fmt: skip
    t, p_min, p = _verify(p, verts)
    tol = 1e-14 * max(1.0, float(np.abs(verts).max()))  # ≈ 45 eps·‖A‖: rounding of the check
    ok = t > tol and p_min > 1e-12
    margin = t - tol if p_min > 1e-12 else min(t - tol, p_min - 1e-12)
    p.flags.writeable = False
    detail = (
        f"{'certified' if ok else 'not certified'}: t = {t:.3g} (trace P = 1, normalised "
        f"eta2' = {eta2n:.4g}, eta3' = {eta3n:.4g}, delta1' = {delta1n:.4g}; {solver} {status})"
    )
    return LmiResult(margin, ok, detail, t, t_solver, status, solver, p, verts, norm)


@lru_cache(maxsize=4096)
def _cached_lmi(key: tuple[float, float, float, float]) -> LmiResult:
    return _uncached_lmi(*key)


def solve_lmi(
    eta2n: float, eta3n: float, delta1n: float, delta2n: float, cache: bool = True
) -> LmiResult:
    """The LMI for already normalised values (see :func:`lmi_normalise`), ≈ 3 ms uncached.

    Results are cached by the values rounded to 12 significant digits.
    """
    if cache:
        key = tuple(float(f"{x:.{_KEY_DIGITS}g}") for x in (eta2n, eta3n, delta1n, delta2n))
        return _cached_lmi(key)
    return _uncached_lmi(eta2n, eta3n, delta1n, delta2n)


def check_lmi(gains: Gains, bounds: PerturbationBounds) -> LmiResult:
    """The four-vertex LMI certificate of SPEC §6 for a super-twisting pair (η2, η3)."""
    return solve_lmi(*lmi_normalise(gains["eta2"], gains["eta3"], bounds.delta1, bounds.delta2))


#: Check name → function(gains, bounds): the vocabulary a spec's ``checks`` draw from.
CHECK_FUNCTIONS: dict[str, Any] = {
    "outer": check_outer,
    "bsmc_inner": check_bsmc_inner,
    "paper": check_paper_inequality,
    "lmi": lambda g, b: check_lmi(g, b).as_check(),
}
#: The ``[stability].constraint`` modes.
MODES: tuple[str, ...] = ("paper", "lmi", "both", "off")


def checks_of(controller: str) -> tuple[str, ...]:
    """The checks that apply to ``controller`` (its spec's ``checks``; empty: simulation only)."""
    return get(controller).checks


def prepare_checks(controller: str) -> bool:
    """Build what the checks of ``controller`` need once per process (the LMI's cvxpy problem,
    which imports cvxpy); whether anything was built now. The checks build it themselves when
    needed; this lets a caller time the one-time start-up apart from the checks."""
    if "lmi" not in checks_of(controller) or _problem.cache_info().currsize:
        return False
    _problem()
    return True


def check_all(controller: str, gains: Gains, bounds: PerturbationBounds) -> dict[str, CheckResult]:
    """Every check that applies to ``controller`` (:func:`checks_of`), in that order."""
    if gains.kind != controller:
        raise ValueError(f"gains are for {gains.kind}, not {controller}")
    return {name: CHECK_FUNCTIONS[name](gains, bounds) for name in checks_of(controller)}


def constraint_names(controller: str, mode: str) -> tuple[str, ...]:
    """Checks enforced as constraints for ``mode`` (paper | lmi | both | off).

    ``off`` enforces nothing; otherwise the controller's spec says (for example the STABC
    gets ``outer`` and ``paper``, ``lmi`` or both, the BSMC ``outer`` and ``bsmc_inner`` in
    every mode, a controller without checks nothing).
    """
    if mode not in MODES:
        raise ValueError(f"unknown constraint mode {mode!r}")
    return () if mode == "off" else get(controller).enforced(mode)


#: The checks each constraint mode selects for the controllers they apply to.
_MODE_CHECKS: dict[str, tuple[str, ...]] = {
    "paper": ("paper",),
    "lmi": ("lmi",),
    "both": ("paper", "lmi"),
    "off": (),
}


def certificate_of(controller: str) -> tuple[str, ...]:
    """Checks whose conjunction is a Lyapunov certificate (continuous time, no saturation)."""
    return get(controller).certificate


class Assessment(NamedTuple):
    """Every check of one gain set, the study's enforced constraints and the verdict."""

    controller: str
    gains: Gains
    mode: str
    checks: dict[str, CheckResult]

    @property
    def enforced(self) -> tuple[str, ...]:
        return constraint_names(self.controller, self.mode)

    @property
    def feasible(self) -> bool:
        """All checks enforced by ``mode`` hold."""
        return all(self.checks[n].ok for n in self.enforced)

    @property
    def certified(self) -> bool:
        """The controller has a certificate (:func:`certificate_of`) and its checks hold."""
        cert = certificate_of(self.controller)
        return bool(cert) and all(self.checks[n].ok for n in cert)

    def verdict(self) -> str:
        """One line: feasibility under the study's constraint mode and the certificate.

        Feasibility is judged on this controller's enforced checks only: a mode's check that
        does not apply to the controller (``lmi`` for the BSMC) is named as such, not failed.
        """
        failed = [n for n in self.enforced if not self.checks[n].ok]
        if self.mode == "off":
            feas = "no constraint enforced (constraint = 'off')"
        else:
            own = set(checks_of(self.controller))
            foreign = [n for n in _MODE_CHECKS[self.mode] if n not in own]
            enforced = ", ".join(self.enforced) or "none"
            why = [f"enforced for {self.controller}: {enforced}"]
            why += [f"'{n}' is not a {self.controller} check" for n in foreign]
            why += [f"fails: {', '.join(failed)}"] if failed else []
            word = "infeasible" if failed else "feasible"
            feas = f"{word} under constraint = '{self.mode}' ({'; '.join(why)})"
        names = certificate_of(self.controller)
        if not names:
            return f"{self.controller}: {feas}; {SIMULATION_ONLY}"
        cert = " + ".join(names)
        return f"{self.controller}: {feas}; certificate {cert}: {'yes' if self.certified else 'no'}"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (non-finite margins as ``None``)."""
        return {
            "controller": self.controller,
            "gains": self.gains.to_dict(),
            "checks": {
                k: {
                    "margin": c.margin if math.isfinite(c.margin) else None,
                    "ok": c.ok,
                    "detail": c.detail,
                }
                for k, c in self.checks.items()
            },
            "constraint": self.mode,
            "enforced": list(self.enforced),
            "feasible": self.feasible,
            "certified": self.certified,
            "verdict": self.verdict(),
        }

    def to_table(self) -> str:
        lines = [
            f"{self.controller} gains "
            + ", ".join(f"{k}={v:.6g}" for k, v in self.gains.to_dict().items()),
            f"  {'check':<11} {'margin':>11}  {'holds':<5}  detail",
        ]
        for k, c in self.checks.items():
            lines.append(f"  {k:<11} {c.margin:>11.4g}  {'yes' if c.ok else 'no':<5}  {c.detail}")
        if not self.checks:
            lines.append(f"  ({SIMULATION_ONLY})")
        lines.append(f"  verdict {self.verdict()}")
        return "\n".join(lines)


def assess(controller: str, gains: Gains, bounds: PerturbationBounds, mode: str) -> Assessment:
    """:func:`check_all` plus the verdict under constraint ``mode``."""
    constraint_names(controller, mode)  # validates the mode
    return Assessment(controller, gains, mode, check_all(controller, gains, bounds))


def _value(name: str, res: CheckResult) -> float:
    if math.isnan(res.margin):
        return FAILED_CONSTRAINT
    v = -math.asinh(res.margin / _T_REF) if name == "lmi" else -res.margin
    return min(max(v, -_CAP), _CAP)


def constraint_values(
    controller: str, gains: Gains, bounds: PerturbationBounds, mode: str
) -> list[float]:
    """Optuna-style constraints (≤ 0 feasible) in the order of :func:`constraint_names`.

    ``outer``, ``bsmc_inner``, ``paper``: −log(gain/bound); ``lmi``: −asinh(margin/1e-3).
    All are finite, clipped to ±100; a failed solve gives :data:`FAILED_CONSTRAINT`.
    """
    if not constraint_names(controller, mode):
        return []
    return constraints_from_checks(controller, check_all(controller, gains, bounds), mode)


def constraints_from_checks(
    controller: str, checks: dict[str, CheckResult], mode: str
) -> list[float]:
    """:func:`constraint_values` from checks already computed by :func:`check_all`."""
    return [_value(n, checks[n]) for n in constraint_names(controller, mode)]
