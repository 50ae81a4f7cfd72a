"""STABC and BSMC laws (SPEC §3) against values worked out from the SPEC formulas."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError
from spec_oracle import NOM as P
from spec_oracle import g_hat, sgn
from spec_oracle import spec_law as hand_law

from ehstune.controllers import g_floor, get, law_plant, make_gains, paper_gains

A, I, B, V01, V02 = P.A, P.I, P.B, P.V01, P.V02
PS, PR, KT, BETA = P.Ps, P.Pr, P.kt, P.beta


def kernel_law(
    kind: str,
    g: dict[str, float],
    x: tuple[float, float, float, float],
    ref: tuple[float, float, float, float],
    v: float = 0.0,
    cross: bool = True,
) -> tuple[float, float, float]:
    """(u_cmd, s1, s2) of the spec's numba law (the one the kernel inlines)."""
    gains = make_gains(kind, g, {"cross_term": "paper" if cross else "none"})
    z = (v,) if get(kind).state else ()
    uc, s1, s2, _ = get(kind).law(x, ref, gains.row(), z, law_plant(P, 1e-4))
    return uc, s1, s2


REF = (math.radians(17) * math.sin(1.3), 2.9 * math.cos(1.3), -29.7 * math.sin(1.3), -297 * 0.26)
STABC = {"c": 200.0, "k1": 150.0, "eta1": 70.0, "eta2": 2e4, "eta3": 1e3, "lambda": 1.0475}
BSMC = {"c": 200.0, "k1": 150.0, "eta1": 70.0, "eta2": 2e5, "k2": 40.0}

# (controller, state (θ, ω, P1, P2), STABC integrator v, sign of N). Both signs of N occur
# for each law, at unequal chamber pressures where the two branches of ĝ differ by 19-60 %.
CASES = [
    ("stabc", (0.2, 0.0, 3.0e6, 6.5e6), -350.0, 1),
    ("stabc", (0.3, 1.0, 7.0e6, 3.5e6), -350.0, -1),
    ("stabc", (-0.3, -1.5, 6.5e6, 4.0e6), 0.0, 1),
    ("stabc", (0.6, 3.0, 7.0e6, 3.0e6), -3e6, -1),
    ("bsmc", (0.2, 0.0, 3.0e6, 6.5e6), 0.0, 1),
    ("bsmc", (-0.1, -2.0, 4.2e6, 5.9e6), 0.0, -1),
    ("bsmc", (-0.3, -1.5, 6.5e6, 4.0e6), 0.0, -1),
    ("bsmc", (0.6, 3.0, 7.0e6, 3.0e6), 0.0, 1),
]
PARAMS = [
    pytest.param(kind, x, v, sign, cross, id=f"{kind}-{i}-{'paper' if cross else 'none'}")
    for i, (kind, x, v, sign) in enumerate(CASES)
    for cross in ((True, False) if kind == "stabc" else (True,))
]


@pytest.mark.parametrize(("kind", "x", "v", "sign", "cross"), PARAMS)
def test_law_matches_hand_values(
    kind: str, x: tuple[float, float, float, float], v: float, sign: int, cross: bool
) -> None:
    g = STABC if kind == "stabc" else BSMC
    u, s1, s2, n = hand_law(kind, g, x, REF, v, cross)
    got = kernel_law(kind, g, x, REF, v, cross)
    assert got == pytest.approx((u, s1, s2), rel=1e-12, abs=1e-12)
    # The case is on the intended branch, and the branches differ clearly, so evaluating
    # ĝ on the wrong side (or at the wrong sign convention) would fail the comparison above.
    assert sgn(n) == sign
    g_pos, g_neg = g_hat(1.0, x[0], x[2], x[3]), g_hat(-1.0, x[0], x[2], x[3])
    assert abs(g_pos - g_neg) > 0.15 * min(g_pos, g_neg)
    wrong = n / g_hat(-sgn(n), x[0], x[2], x[3])
    assert abs(got[0] - wrong) > 0.1 * abs(wrong)


@pytest.mark.parametrize("case", [0, 2, 3])
def test_cross_term_changes_the_law(case: int) -> None:
    _, x, v, _ = CASES[case]
    u_paper = kernel_law("stabc", STABC, x, REF, v, cross=True)[0]
    u_none = kernel_law("stabc", STABC, x, REF, v, cross=False)[0]
    assert abs(u_paper - u_none) > 0.03 * abs(u_none)
    # The difference is exactly the cross term X = s1·|s2|/(λ + 4ε² − 2ε) over ĝ.
    _, s1, s2, _ = hand_law("stabc", STABC, x, REF, v)
    eps = STABC["eta3"] / (2 * STABC["eta2"])
    big_x = s1 * abs(s2) / (STABC["lambda"] + 4 * eps**2 - 2 * eps)
    n_none = hand_law("stabc", STABC, x, REF, v, cross=False)[3]
    assert sgn(n_none) == sgn(n_none - big_x)  # same ĝ branch with and without X
    gh = max(g_hat(sgn(n_none), x[0], x[2], x[3]), g_floor(P))
    assert u_none - u_paper == pytest.approx(big_x / gh, rel=1e-9)


def test_bsmc_k2_enters_linearly() -> None:
    x = CASES[5][1]
    _, _, s2, _ = hand_law("bsmc", BSMC, x, REF)
    n0 = hand_law("bsmc", {**BSMC, "k2": 0.0}, x, REF)[3]
    n1 = hand_law("bsmc", BSMC, x, REF)[3]
    assert n1 - n0 == pytest.approx(-BSMC["k2"] * s2, rel=1e-12)
    u0 = kernel_law("bsmc", {**BSMC, "k2": 0.0}, x, REF)[0]
    assert u0 == pytest.approx(hand_law("bsmc", {**BSMC, "k2": 0.0}, x, REF)[0], rel=1e-12)


def test_g_floor() -> None:
    # ĝ at θ = 0, P1 = P2 = (Ps + Pr)/2 is the same on both branches; the floor is 1 % of it.
    pm = 0.5 * (PS + PR)
    assert g_floor(P) == pytest.approx(0.01 * g_hat(1.0, 0.0, pm, pm), rel=1e-14)
    assert g_floor(P) == pytest.approx(0.01 * g_hat(-1.0, 0.0, pm, pm), rel=1e-14)
    assert g_floor(P) == pytest.approx(3795.0, rel=1e-3)  # rad/s³/V
    # At P1 = Ps, P2 = Pr with N > 0 (or P1 = Pr, P2 = Ps with N < 0) both orifices have zero
    # pressure drop: ĝ = 0 and the law divides by the floor instead.
    for x, v in (((0.0, 1.0, PS, PR), 0.0), ((0.0, 0.0, PR, PS), -1e7)):
        u, s1, s2, n = hand_law("stabc", STABC, x, REF, v)
        assert g_hat(sgn(n), x[0], x[2], x[3]) == 0.0
        got = kernel_law("stabc", STABC, x, REF, v)
        assert got[0] == pytest.approx(n / g_floor(P), rel=1e-12)
        assert got == pytest.approx((u, s1, s2), rel=1e-12)


def test_stabc_gains_derive_eps() -> None:
    g = paper_gains("stabc")
    assert g.kind == "stabc" and type(g).__name__ == "StabcGains"
    assert g["eps"] == pytest.approx(0.025)  # SPEC §3.2: ε = η3/(2η2) = 5e7 / 2e9
    assert g["eta3"] == pytest.approx(2 * g["eps"] * g["eta2"])
    d = g.to_dict()
    assert list(d) == [*get("stabc").gain_names, "eps"]
    assert d["lambda"] == 1.0475
    den = 1.0475 + 4 * 0.025**2 - 2 * 0.025
    row = dict(zip(get("stabc").row_names, g.row(), strict=True))
    assert row == pytest.approx(
        {"c": 200, "k1": 200, "eta1": 70, "eta2": 1e9, "eta3": 5e7, "cross": 1 / den}
    )
    none = make_gains("stabc", get("stabc").paper or {}, {"cross_term": "none"})
    assert dict(zip(get("stabc").row_names, none.row(), strict=True))["cross"] == 0.0


def test_bsmc_gains() -> None:
    g = paper_gains("bsmc")
    assert g.kind == "bsmc" and g["k2"] == 0.0
    assert g.to_dict() == {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 5e10, "k2": 0.0}
    np.testing.assert_array_equal(g.row(), [200, 200, 70, 5e10, 0])


@pytest.mark.parametrize(
    ("kind", "values"),
    [
        ("stabc", {**STABC, "eps": 0.1}),  # derived, never given
        ("stabc", {**STABC, "k2": 1.0}),  # not a STABC gain
        ("bsmc", {**BSMC, "eta3": 1.0}),
        ("stabc", {k: v for k, v in STABC.items() if k != "eta3"}),  # missing
        ("stabc", {**STABC, "c": -1.0}),
        ("bsmc", {**BSMC, "k2": -1.0}),
        ("stabc", {**STABC, "eta1": math.inf}),
        # ε = 0.5 → λ + 4ε² − 2ε = λ: λ > 0 passes; ε = 1, λ = 0.1: 0.1 + 4 − 2 > 0 passes;
        # the denominator can only vanish for λ ≤ 1/4 (minimum of 4ε² − 2ε is −1/4 at ε = 1/4).
        ("stabc", {**STABC, "eta2": 1e4, "eta3": 5e3, "lambda": 0.2}),
    ],
)
def test_invalid_gains_are_rejected(kind: str, values: dict[str, float]) -> None:
    with pytest.raises(ValidationError):
        make_gains(kind, values)


def test_small_lambda_is_fine_without_cross_term() -> None:
    vals = {**STABC, "eta2": 1e4, "eta3": 5e3, "lambda": 0.2}
    assert make_gains("stabc", vals, {"cross_term": "none"}).row()[5] == 0.0
