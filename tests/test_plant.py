"""The true plant (SPEC §1) against an independent right-hand side and integrator."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from spec_oracle import NOM, nominal_true, spec_rhs

from ehstune.sim import kernel
from ehstune.sim.plant import PLANT_FIELDS, PlantParams, initial_state, plant_rhs
from ehstune.sim.scenarios import ScenarioSet
from ehstune.sim.simulation import scenario_array, true_plant


def _kernel_rhs(x: tuple[float, ...], u: float, df: float, leak: float, fric: float) -> np.ndarray:
    p = NOM
    out = plant_rhs(*x, u, 1.0 + df, leak, fric, p.A, p.I, p.B, p.V01, p.V02, p.Ps, p.Pr, p.kt,
                    p.beta, p.c1, p.c2, p.c3)  # type: ignore[call-arg]  # fmt: skip
    return np.array(list(out))


def test_defaults_are_the_spec_table() -> None:
    expected = {
        "A": 1.2e-4, "I": 0.327, "B": 40.0, "V01": 1.15e-4, "V02": 1.15e-4, "Ps": 100e5,
        "Pr": 3e5, "kt": 2.16e-8, "beta": 1.25e9, "c1": -7.6952e-20, "c2": 2.7594e-12,
        "c3": -0.2e-5, "u_max": 10.0,
    }  # fmt: skip
    assert NOM.model_dump() == expected
    assert tuple(expected) == PLANT_FIELDS
    assert NOM.to_array().tolist() == list(expected.values())
    # SPEC §1: the corrected A gives the ~156 Hz hydraulic frequency of the rig.
    assert NOM.hydraulic_frequency_hz() == pytest.approx(155.7, abs=0.1)
    assert NOM.theta_limit == pytest.approx(0.8625)
    assert initial_state(NOM).tolist() == [0.0, 0.0, 5.15e6, 5.15e6]


def test_params_are_frozen_and_validated() -> None:
    with pytest.raises(Exception, match="frozen"):
        NOM.A = 1.0  # type: ignore[misc]
    for bad in ({"Pr": 2e7}, {"A": -1.0}, {"beta": math.nan}, {"Ps": "1e7"}, {"Ad": 1.0}):
        with pytest.raises(ValueError):
            PlantParams.model_validate(bad)


STATES = [
    # theta, omega, P1, P2, u, delta_f, leak, friction: both valve branches, both signs of omega,
    # omega = 0 (sgn(0) = 0), a chamber at a pressure limit (max(., 0) active), leakage off/on.
    (0.1, 0.3, 5.3e6, 4.9e6, 2.5, 0.5, 1.0, 50.0),
    (-0.2, -1.1, 6.1e6, 3.2e6, -7.0, -0.5, 1.0, 50.0),
    (0.0, 0.0, 5.15e6, 5.15e6, 0.0, 0.0, 2.0, 50.0),
    (0.4, 2.0, 1e7, 3e5, 10.0, 0.2, 0.0, 10.0),
    (-0.6, -3.0, 3e5, 1e7, -10.0, -0.3, 1.5, 0.0),
    (0.3, 0.0, 7e6, 4e6, -1.0, 0.0, 1.0, 50.0),
]


@pytest.mark.parametrize("state", STATES)
def test_rhs_matches_spec(state: tuple[float, ...]) -> None:
    th, om, p1, p2, u, df, leak, fric = state
    want = spec_rhs((th, om, p1, p2), u, nominal_true(), leak, fric, df)
    got = _kernel_rhs((th, om, p1, p2), u, df, leak, fric)
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(
    th=st.floats(-0.8, 0.8),
    om=st.floats(-20.0, 20.0),
    p1=st.floats(3e5, 1e7),
    p2=st.floats(3e5, 1e7),
    u=st.floats(-10.0, 10.0),
    df=st.floats(-0.5, 0.5),
    leak=st.floats(0.0, 2.0),
    fric=st.floats(0.0, 50.0),
)
def test_rhs_matches_spec_property(
    th: float, om: float, p1: float, p2: float, u: float, df: float, leak: float, fric: float
) -> None:
    want = spec_rhs((th, om, p1, p2), u, nominal_true(), leak, fric, df)
    got = _kernel_rhs((th, om, p1, p2), u, df, leak, fric)
    scale = np.array([20.0, 1e4, 1e11, 1e11])  # magnitudes of the terms: a relative check
    np.testing.assert_allclose(got / scale, np.array(want) / scale, rtol=0, atol=1e-13)


def test_friction_opposes_motion_and_delta_f_scales_displacement() -> None:
    base = _kernel_rhs((0.1, 0.5, 5.2e6, 5.0e6), 1.0, 0.0, 0.0, 0.0)
    fwd = _kernel_rhs((0.1, 0.5, 5.2e6, 5.0e6), 1.0, 0.0, 0.0, 50.0)
    assert fwd[1] == pytest.approx(base[1] - 50.0, rel=1e-12)
    back = _kernel_rhs((0.1, -0.5, 5.2e6, 5.0e6), 1.0, 0.0, 0.0, 50.0)
    back0 = _kernel_rhs((0.1, -0.5, 5.2e6, 5.0e6), 1.0, 0.0, 0.0, 0.0)
    assert back[1] == pytest.approx(back0[1] + 50.0, rel=1e-12)
    still = _kernel_rhs((0.1, 0.0, 5.2e6, 5.0e6), 1.0, 0.0, 0.0, 50.0)
    assert still[1] == _kernel_rhs((0.1, 0.0, 5.2e6, 5.0e6), 1.0, 0.0, 0.0, 0.0)[1]
    # Δf = +0.5 adds half the displacement flow A·ω to each chamber balance.
    dfp = _kernel_rhs((0.1, 0.5, 5.2e6, 5.0e6), 1.0, 0.5, 0.0, 0.0)
    v1 = NOM.V01 + NOM.A * 0.1
    assert dfp[2] - base[2] == pytest.approx(-NOM.beta / v1 * 0.5 * NOM.A * 0.5, rel=1e-9)


def test_pressures_are_clamped_after_a_step() -> None:
    # Chamber 1 compressed fast: an unclamped RK4 step would overshoot Ps (and P2 undershoot Pr).
    p = NOM
    th, om, p1, p2 = kernel.rk4_step(
        0.0, -50.0, p.Ps - 1e5, p.Pr + 1e5, 1e-4, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0,
        p.A, p.I, p.B, p.V01, p.V02, p.Ps, p.Pr, p.kt, p.beta, p.c1, p.c2, p.c3,
    )  # fmt: skip
    assert (p1, p2) == (p.Ps, p.Pr)
    assert th < 0.0 and math.isfinite(om)


def _ivp_reference(
    true: dict[str, float],
    scen: dict[str, float],
    u_amp: float,
    u_w: float,
    t_grid: np.ndarray,
) -> np.ndarray:
    """θ on ``t_grid`` from DOP853 (rtol 1e-10), restarted at every kink of the right-hand
    side: the zero crossings of u (valve branch) and the δ_f switch."""
    t_end = float(t_grid[-1])
    breaks = {0.0, t_end, scen["switch_time"]}
    breaks |= {k * math.pi / u_w for k in range(1, int(t_end * u_w / math.pi) + 1)}
    edges = sorted(b for b in breaks if 0.0 <= b <= t_end)
    pm = 0.5 * (NOM.Ps + NOM.Pr)
    x = np.array([0.0, 0.0, pm, pm])
    theta = np.full(t_grid.shape, np.nan)
    for a, b in itertools.pairwise(edges):
        df = scen["delta_f_before"] if a < scen["switch_time"] else scen["delta_f_after"]

        def f(t: float, y: np.ndarray, df: float = df) -> list[float]:
            u = u_amp * math.sin(u_w * t)
            return spec_rhs(y, u, true, scen["leakage_scale"], scen["friction"], df)

        sol = solve_ivp(
            f, (a, b), x, method="DOP853", rtol=1e-10, atol=[1e-13, 1e-11, 1e-4, 1e-4],
            dense_output=True,
        )  # fmt: skip
        assert sol.success, sol.message
        inside = (t_grid >= a) & (t_grid <= b)
        theta[inside] = sol.sol(t_grid[inside])[0]
        x = sol.y[:, -1]
    return theta


# Open loop under u = 3·sin(7t) V has no position feedback, so leakage and Δf make θ drift.
# κ_L = 0.5 and δ_f −0.5 → +0.5 at 5 s keep θ within ±0.65 rad and both pressures inside
# (Pr, Ps) for the whole 10 s, so the clamp never acts and the comparison is of the ODE itself.
OPEN_LOOP = {
    "leakage_scale": 0.5,
    "friction": 0.0,
    "delta_f_before": -0.5,
    "delta_f_after": 0.5,
    "switch_time": 5.0,
}


@pytest.mark.parametrize(
    "relative",
    [{}, {"beta": 0.2, "kt": -0.1, "I": 0.3, "B": -0.2, "V0": 0.1}],
    ids=["nominal", "parametric-errors"],
)
def test_open_loop_matches_solve_ivp(
    relative: dict[str, float], fixed_set: Callable[..., ScenarioSet]
) -> None:
    scen_set = fixed_set({**OPEN_LOOP, "relative": relative})
    true_rows, _ = true_plant(NOM, scen_set)
    scen_row = scenario_array(scen_set)[0]
    # The true plant of the test is built here from the SPEC definition x·(1 + r).
    true = nominal_true()
    for k, r in relative.items():
        for name in ("V01", "V02") if k == "V0" else (k,):
            true[name] *= 1.0 + r
    h, n = 1e-4, 100_000
    xk = kernel.integrate_open_loop(NOM.to_array(), true_rows[0], scen_row, 3.0, 7.0, h, n)
    t_grid = np.arange(0, n + 1, 20) * h
    theta_ref = _ivp_reference(true, OPEN_LOOP, 3.0, 7.0, t_grid)
    theta_k = xk[::20, 0]
    assert np.all(np.abs(theta_k) < 0.7)
    assert np.all((xk[:, 2:] > NOM.Pr) & (xk[:, 2:] < NOM.Ps))
    assert np.abs(theta_k - theta_ref).max() <= 1e-6
    # The tolerance is discriminating: without leakage the trajectory is far off.
    no_leak = scen_row.copy()
    no_leak[0] = 0.0
    xl = kernel.integrate_open_loop(NOM.to_array(), true_rows[0], no_leak, 3.0, 7.0, h, n)
    assert np.abs(xl[::20, 0] - theta_ref).max() > 1e-3


def test_rk4_convergence_order() -> None:
    """Step halving on a smooth case: 0.4 s of u = 3·sin(7t) V (no zero crossing of u, no
    friction, constant δ_f, pressures inside the clamp), max-norm error of θ on the common
    grid against h/64."""
    true_row = np.array([NOM.I, NOM.B, NOM.V01, NOM.V02, NOM.kt, NOM.beta])
    scen_row = np.array([1.0, 0.0, 0.5, 0.5, math.inf])
    t_end, steps = 0.4, [8e-4, 4e-4, 2e-4, 1e-4, 5e-5]
    h_ref = steps[-1] / 64

    def theta(h: float) -> np.ndarray:
        x = kernel.integrate_open_loop(
            NOM.to_array(), true_row, scen_row, 3.0, 7.0, h, round(t_end / h)
        )
        return x[:, 0]

    ref = theta(h_ref)
    errors = [np.abs(theta(h) - ref[:: round(h / h_ref)]).max() for h in steps]
    slope = np.polyfit(np.log(steps), np.log(errors), 1)[0]
    assert 3.5 < slope < 4.5, (slope, errors)
    assert errors[-1] < 1e-9
