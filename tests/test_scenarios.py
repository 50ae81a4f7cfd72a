"""Scenario sets (SPEC §5): seeded, reproducible, with the requested parts and ranges."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from pydantic import ValidationError

from ehstune.sim.plant import RELATIVE_FIELDS
from ehstune.sim.scenarios import (
    PAPER_CASE,
    FixedScenario,
    ScenarioSet,
    Uncertainty,
    sample_scenarios,
)

RANGES = {"leakage_scale": [0.5, 1.5], "friction": [10.0, 40.0], "delta_f": [-0.3, 0.2]}


def _columns(s: ScenarioSet) -> np.ndarray:
    return np.column_stack(
        [s.leakage_scale, s.friction, s.delta_f_before, s.delta_f_after, s.switch_time, s.relative]
    )


@pytest.mark.parametrize("sampling", ["sobol", "lhs"])
def test_same_seed_same_set_different_seed_different(sampling: str) -> None:
    u = Uncertainty(scenarios=32, sampling=sampling, relative={"beta": 0.2}, corners=True)  # type: ignore[arg-type]
    a, b, c = sample_scenarios(u, 11), sample_scenarios(u, 11), sample_scenarios(u, 12)
    np.testing.assert_array_equal(_columns(a), _columns(b))
    assert a.digest() == b.digest() and a.source == b.source and a.seed == 11
    random = [i for i, s in enumerate(a.source) if s == sampling]
    assert len(random) == 32
    # A different seed changes every random scenario (and only those).
    assert np.all(_columns(a)[random, :3] != _columns(c)[random, :3])
    fixed = [i for i, s in enumerate(a.source) if s != sampling]
    np.testing.assert_array_equal(_columns(a)[fixed], _columns(c)[fixed])
    assert a.digest() != c.digest()


def test_generator_seed_is_accepted() -> None:
    u = Uncertainty(scenarios=8)
    a = sample_scenarios(u, np.random.default_rng(5))
    b = sample_scenarios(u, np.random.default_rng(5))
    np.testing.assert_array_equal(_columns(a), _columns(b))
    assert a.seed == -1


def test_parts_counts_and_order() -> None:
    fixed = [
        FixedScenario(leakage_scale=0.3, friction=5.0),
        FixedScenario(delta_f_before=0.1, delta_f_after=-0.2, switch_time=2.5,
                      relative={"kt": -0.05}),
    ]  # fmt: skip
    u = Uncertainty(
        scenarios=10, fixed=fixed, corners=True, paper_case=True, relative={"I": 0.1, "V0": 0.05},
        **RANGES,  # type: ignore[arg-type]
    )  # fmt: skip
    s = sample_scenarios(u, 0)
    n_corners = 2 ** (3 + 2)  # leakage, friction, δ_f and two relative errors
    assert len(s) == 2 + 1 + n_corners + 10
    assert s.source == ("fixed",) * 2 + ("paper",) + ("corner",) * n_corners + ("sobol",) * 10
    assert s.relative.shape == (len(s), len(RELATIVE_FIELDS))
    # Fixed entries keep their values; a constant δ_f has switch_time = inf.
    assert (s.leakage_scale[0], s.friction[0], s.switch_time[0]) == (0.3, 5.0, math.inf)
    assert (s.delta_f_before[1], s.delta_f_after[1], s.switch_time[1]) == (0.1, -0.2, 2.5)
    assert s.relative[1].tolist() == [0.0, -0.05, 0.0, 0.0, 0.0]
    # The paper's case (SPEC §1, §5).
    assert s.record(2) == {
        "leakage_scale": 1.0, "friction": 50.0, "delta_f_before": 0.5, "delta_f_after": -0.5,
        "switch_time": 5.0, "relative": {}, "source": "paper",
    }  # fmt: skip
    assert PAPER_CASE.switch_time == 5.0
    # The corners are exactly the 2^5 vertices of the box.
    lows = [0.5, 10.0, -0.3, -0.1, -0.05]
    highs = [1.5, 40.0, 0.2, 0.1, 0.05]
    i_i, i_v0 = RELATIVE_FIELDS.index("I"), RELATIVE_FIELDS.index("V0")
    got = {
        (s.leakage_scale[i], s.friction[i], s.delta_f_before[i], s.relative[i, i_i],
         s.relative[i, i_v0])
        for i in range(3, 3 + n_corners)
    }  # fmt: skip
    assert got == set(itertools.product(*zip(lows, highs, strict=True)))
    corner = slice(3, 3 + n_corners)
    np.testing.assert_array_equal(s.delta_f_before[corner], s.delta_f_after[corner])


@pytest.mark.parametrize(("sampling", "n"), [("sobol", 64), ("lhs", 50)])
def test_random_sample_in_range_and_stratified(sampling: str, n: int) -> None:
    u = Uncertainty(scenarios=n, sampling=sampling, relative={"beta": 0.3}, **RANGES)  # type: ignore[arg-type]
    s = sample_scenarios(u, 4)
    assert len(s) == n and set(s.source) == {sampling}
    b = RELATIVE_FIELDS.index("beta")
    cols = {
        "leakage_scale": s.leakage_scale,
        "friction": s.friction,
        "delta_f": s.delta_f_before,
        "beta": s.relative[:, b],
    }
    bounds = {**RANGES, "beta": [-0.3, 0.3]}
    for name, x in cols.items():
        lo, hi = bounds[name]
        assert np.all((x >= lo) & (x <= hi)), name
        # LHS (any n) and scrambled Sobol (n = 2^m) put exactly one point in each of the n
        # equal strata of every coordinate: a plain uniform sample almost never does.
        strata = np.floor((x - lo) / (hi - lo) * n).astype(int)
        assert sorted(strata.tolist()) == list(range(n)), name
    np.testing.assert_array_equal(s.delta_f_before, s.delta_f_after)
    assert np.all(np.isinf(s.switch_time))
    others = [j for j in range(len(RELATIVE_FIELDS)) if j != b]
    assert np.all(s.relative[:, others] == 0.0)


def test_sobol_and_lhs_differ() -> None:
    a = sample_scenarios(Uncertainty(scenarios=16, sampling="sobol"), 1)
    b = sample_scenarios(Uncertainty(scenarios=16, sampling="lhs"), 1)
    assert not np.array_equal(a.friction, b.friction)


def test_frame_round_trip_and_subset() -> None:
    u = Uncertainty(scenarios=5, paper_case=True, relative={"B": 0.2})
    s = sample_scenarios(u, 9)
    back = ScenarioSet.from_frame(s.to_frame(), seed=9)
    np.testing.assert_array_equal(_columns(back), _columns(s))
    assert back.source == s.source and back.digest() == s.digest()
    sub = s.subset([4, 0])
    assert len(sub) == 2 and sub.source == (s.source[4], "paper")
    assert sub.friction.tolist() == [s.friction[4], 50.0]
    assert s.record(1)["switch_time"] is None


@pytest.mark.parametrize(
    "bad",
    [
        {"scenarios": 0},  # empty set
        {"scenarios": -1},
        {"leakage_scale": [2.0, 1.0]},
        {"friction": [-1.0, 5.0]},
        {"delta_f": [-1.5, 0.5]},
        {"delta_f": [0.0]},
        {"relative": {"beta": 0.95}},
        {"relative": {"gamma": 0.1}},
        {"sampling": "halton"},
        {"fixed": [{"delta_f_before": -1.0}]},
        {"fixed": [{"relative": {"kt": -0.95}}]},
        {"fixed": [{"switch_time": -1.0}]},
        {"scenarios": 4.0},  # strict: no float for a count
    ],
)
def test_invalid_uncertainty_is_rejected(bad: dict[str, object]) -> None:
    with pytest.raises(ValidationError):
        Uncertainty.model_validate(bad)
