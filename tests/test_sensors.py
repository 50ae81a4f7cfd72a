"""Counter-based noise and the sensor models (SPEC §10) against statistics and hand values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from ehstune.sim.noise import (
    fma,
    log_uniform,
    noise_key,
    normal,
    normal_block,
    normal_pair,
    sincos_turn,
    uniform,
)
from ehstune.sim.sensors import measure, quantise, round_half_away, speed_filter_alpha

N = 100_000


def test_normal_moments_within_three_standard_errors() -> None:
    x = normal_block(noise_key(0, 0), 0, N)
    se_mean = 1.0 / math.sqrt(N)
    se_std = 1.0 / math.sqrt(2.0 * N)  # standard error of the sample σ of a normal
    assert abs(x.mean()) < 3 * se_mean
    assert abs(x.std(ddof=1) - 1.0) < 3 * se_std
    # and the shape: Kolmogorov–Smirnov against N(0, 1) does not reject at 1 %
    assert stats.kstest(x, "norm").pvalue > 0.01


def test_fma_rounds_once() -> None:
    # (1 + 2^-30)(1 − 2^-30) − 1 = −2^-60 exactly; the product rounded first gives 0
    a, b = 1.0 + 2.0**-30, 1.0 - 2.0**-30
    assert a * b - 1.0 == 0.0
    assert fma(a, b, -1.0) == -(2.0**-60)
    assert fma(3.0, 0.5, 0.25) == 1.75


def test_box_muller_polynomials_match_libm() -> None:
    """The branch-free log, cos and sin (fused multiply-adds, no libm) against libm: a few ulp
    of the log of every uniform, of sin/cos over the whole turn, and of the normals."""
    key = noise_key(3, 1)
    cnt = [np.uint64(i) for i in range(20_000)]
    err_log = max(abs(log_uniform(key, c) - math.log(uniform(key, c))) for c in cnt)
    assert err_log < 4e-15
    u = np.linspace(0.0, 1.0, 20_001)
    got = np.array([sincos_turn(x) for x in u])
    assert np.abs(got[:, 0] - np.cos(2 * np.pi * u)).max() < 4e-15
    assert np.abs(got[:, 1] - np.sin(2 * np.pi * u)).max() < 4e-15
    for i in range(2_000):
        p = np.uint64(i)
        r = math.sqrt(-2.0 * math.log(uniform(key, p + p)))
        t = 2.0 * math.pi * uniform(key, p + p + np.uint64(1))
        a, b = normal_pair(key, p)
        assert abs(a - r * math.cos(t)) < 1e-13 and abs(b - r * math.sin(t)) < 1e-13


def test_uniform_is_in_the_half_open_unit_interval() -> None:
    key = noise_key(7, 3)
    u = np.array([uniform(key, np.uint64(i)) for i in range(20_000)])
    assert u.min() > 0.0 and u.max() <= 1.0
    assert abs(u.mean() - 0.5) < 3 * math.sqrt(1 / 12 / u.size)


def test_draws_depend_on_key_and_counter_only() -> None:
    key = noise_key(1, 5)
    a = normal_block(key, 0, 1000)
    b = normal_block(key, 500, 500)  # the same counters reached from another start
    assert np.array_equal(a[500:], b)
    assert normal(key, np.uint64(17)) == a[17]


def test_streams_differ_between_scenarios_and_seeds() -> None:
    base = normal_block(noise_key(0, 0), 0, 4096)
    for seed, idx in ((0, 1), (1, 0), (0, 2), (2**32 - 1, 0)):
        other = normal_block(noise_key(seed, idx), 0, 4096)
        assert not np.any(base == other)  # no shared draw, shifted or not
        assert abs(np.corrcoef(base, other)[0, 1]) < 4 / math.sqrt(4096)
    shifted = normal_block(noise_key(0, 1), 1, 4096)
    assert not np.any(base == shifted)


def test_round_half_away_from_zero_like_c99_round() -> None:
    cases = {0.5: 1.0, -0.5: -1.0, 1.5: 2.0, 2.5: 3.0, -2.5: -3.0, 0.49999999999999994: 0.0}
    for x, want in cases.items():
        assert round_half_away(x) == want


def test_quantise_hand_values() -> None:
    q = 4.848e-5  # the paper's 10″ encoder [rad]
    assert quantise(0.0, q) == 0.0
    assert quantise(1.2 * q, q) == q
    assert quantise(-1.7 * q, q) == -2 * q
    assert quantise(0.123, 0.0) == 0.123  # resolution 0: exact


def _measure_seq(theta: list[float], q: float, f_hz: float, ts: float) -> list[float]:
    alpha = speed_filter_alpha(f_hz, ts)
    th_prev, om_prev, out = math.nan, 0.0, []
    for k, th in enumerate(theta):
        thm, omm, _, _ = measure(
            th, 123.0, 5e6, 4e6, k, noise_key(0, 0), q, 0.0, 0.0, 0.0, False, True, alpha, ts,
            th_prev, om_prev,
        )  # fmt: skip
        th_prev, om_prev = thm, omm
        out.append(omm)
    return out


def test_speed_by_difference_hand_sequence() -> None:
    ts, q, f = 1e-3, 0.01, 100.0
    alpha = 1.0 - math.exp(-2.0 * math.pi * f * ts)
    theta = [0.004, 0.012, 0.031, 0.029]  # quantised: 0.00, 0.01, 0.03, 0.03
    thm = [0.0, 0.01, 0.03, 0.03]
    want, om = [], 0.0
    prev = thm[0]
    for x in thm:  # ωm_0 = 0 and θm_{-1} = θm_0, then the low-pass of the difference
        om = om + alpha * ((x - prev) / ts - om)
        prev = x
        want.append(om)
    assert want[0] == 0.0
    assert _measure_seq(theta, q, f, ts) == pytest.approx(want, rel=1e-15, abs=1e-15)


def test_noise_channels_and_exact_speed() -> None:
    key = noise_key(3, 4)
    thm, omm, p1m, p2m = measure(
        0.1, 2.0, 5e6, 4e6, 10, key, 0.0, 1e-4, 1e-2, 1e5, True, False, 0.5, 1e-4, 0.1, 0.0
    )
    n = [normal(key, np.uint64(40 + j)) for j in range(4)]  # sample 10, channels 0..3
    assert thm == 0.1 + 1e-4 * n[0]
    assert omm == 2.0 + 1e-2 * n[1]
    assert (p1m, p2m) == (5e6 + 1e5 * n[2], 4e6 + 1e5 * n[3])


def test_noise_key_in_python_is_the_compiled_one() -> None:
    """``noise_key`` is computed in Python (no compiled code to load for a scenario set): the
    same bits as the compiled SplitMix64 key, over the edges and random seeds and indexes."""
    from ehstune.sim.noise import _noise_key

    rng = np.random.default_rng(20)
    edges = [0, 1, 2**32 - 1, 2**63 - 1, 2**63, 2**64 - 1]
    pairs = [(s, i) for s in edges for i in edges]
    pairs += [(int(s), int(i)) for s, i in rng.integers(0, 2**64, (200, 2), dtype=np.uint64)]
    for s, i in pairs:
        key = noise_key(s, i)
        assert isinstance(key, np.uint64)
        assert key == _noise_key(np.uint64(s), np.uint64(i)), (s, i)
