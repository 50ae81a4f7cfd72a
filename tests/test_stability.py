"""Stability checks of SPEC §6: the paper's inequality, the LMI certificate, the constraints."""

from __future__ import annotations

import math
import statistics
import time

import cvxpy as cp
import numpy as np
import pytest

from ehstune.analysis import stability
from ehstune.analysis.bounds import PerturbationBounds
from ehstune.analysis.stability import (
    FAILED_CONSTRAINT,
    assess,
    check_all,
    check_lmi,
    check_outer,
    check_paper_inequality,
    constraint_names,
    constraint_values,
    lmi_normalise,
    paper_bound,
    solve_lmi,
)
from ehstune.controllers import make_gains, paper_gains

AUTO = {"delta0": "auto", "delta1": "auto", "delta2": "auto", "D2": "auto"}


def bounds(delta0: float = 75.0, delta1: float = 0.0, delta2: float = 2.4e7,
           D2: float = 2.3e6) -> PerturbationBounds:  # fmt: skip
    return PerturbationBounds(delta0, delta1, delta2, D2, 1.5, dict(AUTO))


def stabc(eta2: float, eta3: float, lam: float = 1.0, eta1: float = 80.0) -> object:
    return make_gains(
        "stabc", {"c": 200, "k1": 200, "eta1": eta1, "eta2": eta2, "eta3": eta3, "lambda": lam},
        {"cross_term": "none"},
    )  # fmt: skip


# --- the paper's inequality, exactly as printed --------------------------------------------
# bound = [δ1(λ+4ε²) − ε(4δ2+1)]/λ + [2εδ1 − 2δ2 − λ − 4ε²]²/(12ελ), ε = η3/(2η2); worked by hand:
HAND = [
    # η2, η3 (ε), λ, δ1, δ2, bound
    # ε = 0.5: (0 − 0.5·1)/1 + (0 − 0 − 1 − 1)²/6 = −1/2 + 4/6 = 1/6
    (1.0, 1.0, 1.0, 0.0, 0.0, 1.0 / 6.0),
    # ε = 0.25: (1·2.25 − 0.25·5)/2 + (0.5 − 2 − 2 − 0.25)²/6 = 0.5 + 14.0625/6 = 2.84375
    (2.0, 1.0, 2.0, 1.0, 1.0, 2.84375),
    # ε = 0.1: (2·0.54 − 0.1·3)/0.5 + (0.4 − 1 − 0.5 − 0.04)²/0.6 = 1.56 + 1.2996/0.6 = 3.726
    (5.0, 1.0, 0.5, 2.0, 0.5, 3.726),
    # ε = 1: (0 − 1·5)/1 + (0 − 2 − 1 − 4)²/12 = −5 + 49/12 = −11/12 (holds for any η2 > 0)
    (0.5, 1.0, 1.0, 0.0, 1.0, -11.0 / 12.0),
    # the paper's gains at δ2 = 1.6e7 (SPEC §6): ε = 0.025, 12ελ = 0.31425
    (1e9, 5e7, 1.0475, 0.0, 1.6e7, -1600000.025 / 1.0475 + 32000001.05**2 / 0.31425),
]


@pytest.mark.parametrize(("eta2", "eta3", "lam", "d1", "d2", "expected"), HAND)
def test_paper_inequality_by_hand(
    eta2: float, eta3: float, lam: float, d1: float, d2: float, expected: float
) -> None:
    g = stabc(eta2, eta3, lam)
    b = bounds(delta1=d1, delta2=d2)
    assert paper_bound(eta3 / (2 * eta2), lam, d1, d2) == pytest.approx(expected, rel=1e-12)
    res = check_paper_inequality(g, b)  # type: ignore[arg-type]
    assert res.ok == (eta2 > expected)
    if expected > 0:
        assert res.margin == pytest.approx(math.log(eta2 / expected), rel=1e-10)
    else:
        assert res.margin == math.inf
    assert (res.margin > 0) == res.ok


def test_paper_inequality_demands_1e15_for_the_paper_case() -> None:
    """SPEC §6: with δ2 = 1.6e7 the printed inequality demands η2 of order 1e15."""
    assert 1e15 < paper_bound(0.025, 1.0475, 0.0, 1.6e7) < 1e16


def test_paper_inequality_delta2_threshold_of_the_paper_gains() -> None:
    """Bisect δ2 where the paper's gains stop satisfying the printed inequality (δ1 = 0).

    With u = 2δ2 + λ + 4ε² the bound equals η2 where u² − 24ε²u + 12ε²(2λ + 8ε² − 1)
    − 12ελη2 = 0, so δ2* = (u − λ − 4ε²)/2 with u = 12ε² + √(144ε⁴ − 12ε²(2λ+8ε²−1) + 12ελη2).
    """
    g = paper_gains("stabc")
    lo, hi = 0.0, 1.6e7
    assert check_paper_inequality(g, bounds(delta2=lo)).ok
    assert not check_paper_inequality(g, bounds(delta2=hi)).ok
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if check_paper_inequality(g, bounds(delta2=mid)).ok else (lo, mid)
    e, lam, eta2 = 0.025, 1.0475, 1e9
    u = 12 * e**2 + math.sqrt(
        144 * e**4 - 12 * e**2 * (2 * lam + 8 * e**2 - 1) + 12 * e * lam * eta2
    )
    closed = (u - lam - 4 * e**2) / 2
    assert lo == pytest.approx(closed, rel=1e-9)
    assert closed == pytest.approx(8862.99, rel=1e-5)  # vs δ2 ≈ 2.4e7 estimated: far off


# --- the LMI certificate ----------------------------------------------------------------------
def sn_critical(eta3n: float) -> float:
    """δ1 = 0, δ2 = 1: a common quadratic Lyapunov function of the two vertices (which differ
    by a rank-one matrix) exists iff A1·A2 has no negative real eigenvalue (Shorten–Narendra),
    i.e. η2' > √2·(√(η3'+1) − √(η3'−1)) for η3' > 1."""
    return math.sqrt(2.0) * (math.sqrt(eta3n + 1.0) - math.sqrt(eta3n - 1.0))


@pytest.mark.parametrize("eta3n", [1.05, 1.5, 3.0, 10.0, 100.0])
def test_lmi_both_sides_of_the_boundary(eta3n: float) -> None:
    crit = sn_critical(eta3n)
    above = solve_lmi(1.02 * crit, eta3n, 0.0, 1.0, cache=False)
    below = solve_lmi(0.98 * crit, eta3n, 0.0, 1.0, cache=False)
    assert above.ok and above.t > 0 and above.margin > 0
    assert not below.ok and below.t < 0 and below.margin < 0
    assert above.status == "optimal" and below.status == "optimal"


def test_lmi_not_certified_when_a_vertex_is_not_hurwitz() -> None:
    # η3' = 0.8 < δ2' = 1: the vertex ϱ2 = +1 has det = (η3' − 1)/2 < 0, a positive eigenvalue
    r = solve_lmi(50.0, 0.8, 0.0, 1.0, cache=False)
    assert max(np.linalg.eigvals(r.vertices[1]).real) > 0
    assert not r.ok and r.margin < 0


def test_lmi_with_delta1_needs_both_vertex_pairs() -> None:
    """δ1' = 0.5, η3' = 1.5: the pair at ϱ1 = +δ1 has effective η2' − 0.5, so it must exceed
    the Shorten–Narendra value 1.236 (necessary); η2' = 3 passes (certified by the solver)."""
    assert not solve_lmi(1.5, 1.5, 0.5, 1.0, cache=False).ok  # 1.0 < 1.236: necessary fails
    r = solve_lmi(3.0, 1.5, 0.5, 1.0, cache=False)
    assert r.ok and r.t > 1e-3


@pytest.mark.parametrize("s", [1e-3, 0.1, 7.0, 1e3])
def test_lmi_homogeneity_invariance(s: float) -> None:
    """(η2, η3, δ2) and (s·η2, s²·η3, s²·δ2) give the same normalised problem and margin."""
    base = lmi_normalise(1e9, 5e7, 0.0, 2.4e7)
    scaled = lmi_normalise(s * 1e9, s * s * 5e7, 0.0, s * s * 2.4e7)
    assert scaled == pytest.approx(base, rel=1e-12)
    r0 = solve_lmi(*base, cache=False)
    r1 = solve_lmi(*scaled, cache=False)
    assert r0.ok and r1.ok
    # the normalised inputs differ in the last bits only; Clarabel's tolerances (1e-8) bound
    # how much the optimum moves (t ≈ 5.9e-6 here, measured spread ≈ 1e-10)
    assert r1.margin == pytest.approx(r0.margin, rel=1e-6, abs=1e-9)
    g0 = stabc(1.0e4, 3.0e7, eta1=80.0)
    g1 = stabc(s * 1.0e4, s * s * 3.0e7, eta1=80.0)
    m0 = check_lmi(g0, bounds(delta1=20.0, delta2=2.4e7))  # type: ignore[arg-type]
    m1 = check_lmi(g1, bounds(delta1=s * 20.0, delta2=s * s * 2.4e7))  # type: ignore[arg-type]
    assert m1.margin == pytest.approx(m0.margin, rel=1e-6, abs=1e-12)
    assert m1.ok == m0.ok


def test_lmi_unnormalised_problem_agrees() -> None:
    """Solving the raw vertices (δ2 = 4) gives the same verdict as the normalised problem."""
    for eta2n in (0.9, 1.2):  # critical value at η3' = 2 is 1.0353
        raw = solve_lmi(2.0 * eta2n, 4.0 * 2.0, 0.0, 4.0, cache=False)
        norm = solve_lmi(eta2n, 2.0, 0.0, 1.0, cache=False)
        assert raw.ok == norm.ok == (eta2n > sn_critical(2.0))


@pytest.mark.parametrize(
    "values", [(2.05e5, 2.105, 0.0, 1.0), (3.0, 1.5, 0.5, 1.0), (1.3, 2.0, 0.1, 1.0)]
)
def test_lmi_p_is_verified_by_numpy(values: tuple[float, float, float, float]) -> None:
    """For the returned P: eigenvalues of AᵢᵀP + PAᵢ, with Aᵢ written out here, are ≤ −t."""
    r = solve_lmi(*values, cache=False)
    assert r.ok and r.P is not None
    e2, e3, d1, d2 = values
    assert np.trace(r.P) == pytest.approx(1.0, abs=1e-12)
    assert np.linalg.eigvalsh(r.P).min() > 0
    worst = -math.inf
    for r1 in (-d1, d1):
        for r2 in (-d2, d2):
            a = np.array([[-(e2 - r1) / 2.0, 0.5], [-(e3 - r2), 0.0]])
            worst = max(worst, float(np.linalg.eigvalsh(a.T @ r.P + r.P @ a).max()))
    assert worst == pytest.approx(-r.t, rel=1e-9)
    assert worst < 0
    assert r.t == pytest.approx(r.t_solver, rel=1e-3, abs=1e-8)


def test_lmi_delta2_zero_is_the_nominal_super_twisting() -> None:
    g = paper_gains("stabc")
    r = check_lmi(g, bounds(delta2=0.0))
    assert r.normalised == pytest.approx((1e9 / math.sqrt(5e7), 1.0, 0.0, 0.0))
    assert r.ok  # η2, η3 > 0: the unperturbed super-twisting always has a quadratic V


def test_lmi_is_fast_and_cached() -> None:
    """Well under 50 ms per uncached solve (measured ≈ 3 ms); a cached call costs microseconds."""
    times = []
    for i in range(20):
        t0 = time.perf_counter()
        solve_lmi(2.0 + 0.01 * i, 3.0, 0.2, 1.0, cache=False)
        times.append(time.perf_counter() - t0)
    assert statistics.median(times) < 0.05
    g = stabc(2.5e4, 4e7)
    b = bounds()
    check_lmi(g, b)  # type: ignore[arg-type]
    t0 = time.perf_counter()
    for _ in range(100):
        check_lmi(g, b)  # type: ignore[arg-type]
    assert (time.perf_counter() - t0) / 100 < 1e-3


def test_lmi_solver_failure_is_reported_not_raised(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: object, **kwargs: object) -> None:
        raise cp.error.SolverError("boom")

    monkeypatch.setattr(stability._problem().problem, "solve", broken)
    g = stabc(1234.5678, 9876.54321)
    b = bounds(delta2=1e3)
    try:
        r = check_lmi(g, b)  # type: ignore[arg-type]
        assert not r.ok and math.isnan(r.margin) and r.P is None
        assert r.status.startswith("solver_error") and "not evaluated" in r.detail
        vals = constraint_values("stabc", g, b, "lmi")  # type: ignore[arg-type]
        assert vals[1] == FAILED_CONSTRAINT and not any(math.isnan(v) for v in vals)
    finally:
        stability._cached_lmi.cache_clear()


# --- outer loop, BSMC, check_all and the constraints ------------------------------------------
def test_outer_and_bsmc_margins() -> None:
    b = bounds(delta0=75.0, D2=2.3e6)
    res = check_all("bsmc", paper_gains("bsmc"), b)
    assert list(res) == ["outer", "bsmc_inner"]
    assert res["outer"].margin == pytest.approx(math.log(70 / 75)) and not res["outer"].ok
    assert res["bsmc_inner"].margin == pytest.approx(math.log(5e10 / 2.3e6))
    assert check_outer(paper_gains("bsmc"), bounds(delta0=0.0)).margin == math.inf
    with pytest.raises(ValueError, match="gains are for stabc"):
        check_all("bsmc", paper_gains("stabc"), b)


def test_constraint_names_per_mode() -> None:
    assert constraint_names("stabc", "off") == () == constraint_names("bsmc", "off")
    assert constraint_names("stabc", "paper") == ("outer", "paper")
    assert constraint_names("stabc", "lmi") == ("outer", "lmi")
    assert constraint_names("stabc", "both") == ("outer", "paper", "lmi")
    for mode in ("paper", "lmi", "both"):
        assert constraint_names("bsmc", mode) == ("outer", "bsmc_inner")
    with pytest.raises(ValueError):
        constraint_names("stabc", "strict")


def test_constraint_values_signs_scale_and_finiteness() -> None:
    g = paper_gains("stabc")
    b = bounds(delta0=75.0, delta2=2.4e7)
    assert constraint_values("stabc", g, b, "off") == []
    outer, paper, lmi = constraint_values("stabc", g, b, "both")
    assert outer == pytest.approx(math.log(75 / 70))  # violated, O(0.1)
    assert paper == pytest.approx(math.log(paper_bound(0.025, 1.0475, 0.0, 2.4e7) / 1e9))
    assert 10 < paper < 20  # O(10) even for a 1e6-fold violation
    assert lmi < 0  # certified
    checks = check_all("stabc", g, b)
    for v, name in zip((outer, paper, lmi), ("outer", "paper", "lmi"), strict=True):
        assert (v <= 0) == checks[name].ok
    # infinite margins (δ0 = 0, bound ≤ 0) are clipped to finite values
    vals = constraint_values("stabc", stabc(0.5, 1.0), bounds(delta0=0.0, delta2=1.0), "both")
    assert all(math.isfinite(v) and v <= 0 for v in vals[:2])
    # an uncertified pair gives a positive, finite LMI constraint
    bad = constraint_values("stabc", stabc(1e3, 1e4), bounds(), "lmi")
    assert 0 < bad[1] < 100


def test_assessment_verdict() -> None:
    a = assess("stabc", paper_gains("stabc"), bounds(delta0=75.0), "lmi")
    assert not a.feasible and not a.certified
    assert a.verdict() == (
        "stabc: infeasible under constraint = 'lmi' (enforced for stabc: outer, lmi; fails: "
        "outer); certificate outer + lmi: no"
    )
    ok = assess("stabc", stabc(1e9, 5e7, 1.0475, eta1=80.0), bounds(delta0=75.0), "paper")
    assert not ok.feasible and ok.certified  # the printed inequality fails, the LMI holds
    assert ok.to_dict()["enforced"] == ["outer", "paper"]


def test_bsmc_verdict_under_lmi_uses_its_own_checks() -> None:
    """Under the STABC-only ``lmi`` mode the BSMC is judged on outer + bsmc_inner only."""
    g = make_gains("bsmc", {"c": 200.0, "k1": 200.0, "eta1": 80.0, "eta2": 5e10})
    ok = assess("bsmc", g, bounds(delta0=75.0, D2=2.3e6), "lmi")
    assert ok.feasible and ok.enforced == ("outer", "bsmc_inner")
    assert ok.verdict() == (
        "bsmc: feasible under constraint = 'lmi' (enforced for bsmc: outer, bsmc_inner; 'lmi' "
        "is not a bsmc check); certificate outer + bsmc_inner: yes"
    )
    low = make_gains("bsmc", {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 5e10})
    bad = assess("bsmc", low, bounds(delta0=75.0, D2=2.3e6), "both")
    assert not bad.feasible
    assert "'paper' is not a bsmc check; 'lmi' is not a bsmc check; fails: outer)" in bad.verdict()
    assert "lmi" not in bad.verdict().split("fails:")[1]
