"""Report data with known answers: fronts, hypervolume, dominance, decision rules, paired test."""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest

from ehstune.errors import ConfigError
from ehstune.study import ReportConfig
from ehstune.tune import pareto


def _trials(F: np.ndarray, **cols: object) -> pd.DataFrame:
    n = len(F)
    df = pd.DataFrame({"a": F[:, 0], "b": F[:, 1]})
    df["trial"] = np.arange(n) + 100
    df["state"] = "COMPLETE"
    df["feasible"] = True
    df["diverged"] = False
    for k, v in cols.items():
        df[k] = v
    return df


def test_non_dominated_known_set() -> None:
    F = np.array([[1, 4], [2, 2], [3, 3], [4, 1], [2, 2], [5, 5]], dtype=float)
    # (3,3) is dominated by (2,2), (5,5) by everything; the duplicate (2,2) is kept.
    assert pareto.non_dominated(F).tolist() == [0, 1, 3, 4]


def test_strictly_dominating_front_gives_full_share_and_larger_hypervolume() -> None:
    x = np.linspace(0.0, 1.0, 11)
    worse = np.column_stack([x + 0.2, (1.0 - x) ** 2 + 0.3])
    better = worse - 0.1  # every point strictly better in both objectives
    norm = pareto.Normalisation.of(better, worse)
    assert pareto.dominated_share(better, worse) == 1.0
    assert pareto.dominated_share(worse, better) == 0.0
    assert pareto.hypervolume(better, norm) > pareto.hypervolume(worse, norm)


def test_dominated_share_counts_points_not_pairs() -> None:
    a = np.array([[1.0, 1.0]])
    b = np.array([[2.0, 2.0], [0.5, 3.0], [1.0, 1.0], [1.0, 1.5]])
    # (2,2) and (1,1.5) are dominated; (0.5,3) is not; an equal point is not dominated.
    assert pareto.dominated_share(a, b) == pytest.approx(0.5)
    assert np.isnan(pareto.dominated_share(a, np.zeros((0, 2))))
    assert pareto.dominated_share(np.zeros((0, 2)), b) == 0.0


def test_hypervolume_matches_inclusion_exclusion() -> None:
    norm = pareto.Normalisation(np.zeros(2), np.ones(2))
    two = np.array([[0.0, 1.0], [1.0, 0.0]])
    # boxes 1.1×0.1 + 0.1×1.1 − 0.1×0.1 against reference (1.1, 1.1)
    assert pareto.hypervolume(two, norm) == pytest.approx(0.21, abs=1e-12)
    three = np.vstack([two, [[0.5, 0.5]]])
    # the middle point adds 0.6² − 2·(0.6·0.1) + 0.1² = 0.25
    assert pareto.hypervolume(three, norm) == pytest.approx(0.46, abs=1e-12)
    assert pareto.hypervolume(np.zeros((0, 2)), norm) == 0.0


def test_normalisation_maps_constant_objective_to_zero() -> None:
    F = np.array([[1.0, 5.0], [3.0, 5.0]])
    n = pareto.Normalisation.of(F)
    assert n.apply(F).tolist() == [[0.0, 0.0], [1.0, 0.0]]


def test_knee_is_the_point_nearest_the_ideal() -> None:
    x = np.linspace(0.0, 1.0, 21)
    F = np.column_stack([x, (1.0 - x) ** 2])  # already normalised: ideal (0, 0), nadir (1, 1)
    # d² = x² + (1 − x)⁴ has its minimum at x ≈ 0.41; on the 0.05 grid x = 0.40 (index 8)
    assert pareto.knee_index(F) == 8
    # scaling an objective does not move the knee (normalisation over the front)
    assert pareto.knee_index(F * np.array([1e3, 1e-2]) + np.array([5.0, 0.0])) == 8


def test_knee_avoids_the_extreme_point_of_a_skewed_3d_front() -> None:
    # the shape of a real front: the minimum-error point also has the largest chattering and
    # saturation; a compromise point is nearly as accurate with 1/20 of the chattering
    F = np.array(
        [
            [0.10, 135.0, 0.99],
            [0.28, 2.0, 0.28],
            [1.0, 0.5, 0.27],
            [4.2, 0.07, 0.55],
            [1.2, 0.09, 0.25],
        ]
    )
    assert pareto.knee_index(F) == 1


@pytest.mark.parametrize("decision", ["knee", "high_tradeoff", "pseudo_weights"])
def test_every_rule_picks_the_obvious_knee(decision: str) -> None:
    F = np.array([[0.0, 1.0], [0.05, 0.9], [0.1, 0.1], [0.9, 0.05], [1.0, 0.0]])
    idx, note = pareto.choose(F, ReportConfig(decision=decision))  # type: ignore[arg-type]
    assert idx == 2, note


def test_pseudo_weights_follow_the_weights() -> None:
    x = np.linspace(0.0, 1.0, 11)
    F = np.column_stack([x, 1.0 - x])
    assert pareto.choose(F, ReportConfig(decision="pseudo_weights", weights=[1.0, 0.0]))[0] == 0
    assert pareto.choose(F, ReportConfig(decision="pseudo_weights", weights=[0.0, 3.0]))[0] == 10
    with pytest.raises(ConfigError, match=r"report\.weights"):
        pareto.choose(F, ReportConfig(decision="pseudo_weights", weights=[1.0, 1.0, 1.0]))


def test_high_tradeoff_leaves_global_warning_filters_alone() -> None:
    before = list(warnings.filters)
    F = np.column_stack([np.linspace(0, 1, 30), np.linspace(0, 1, 30)[::-1] ** 3])
    pareto.choose(F, ReportConfig(decision="high_tradeoff"))
    assert warnings.filters == before


def test_recommend_returns_trial_number_and_ignores_infeasible_rows() -> None:
    F = np.array([[0.0, 1.0], [0.1, 0.1], [1.0, 0.0], [0.0, 0.0], [-1.0, -1.0], [-2.0, -2.0]])
    df = _trials(F)
    # rows 3-5 would dominate everything but are infeasible, diverged or still running
    df.loc[3, "feasible"] = False
    df.loc[4, "diverged"] = True
    df.loc[5, "state"] = "RUNNING"
    assert pareto.recommend(df, ["a", "b"], ReportConfig()) == 101
    assert pareto.front(df, ["a", "b"])["trial"].tolist() == [100, 101, 102]


def test_recommend_without_feasible_trial_raises() -> None:
    df = _trials(np.array([[1.0, 1.0], [2.0, 0.5]]), feasible=False)
    with pytest.raises(pareto.NoFeasibleTrial):
        pareto.recommend(df, ["a", "b"], ReportConfig())
    inf = _trials(np.array([[np.inf, 1.0]]))
    with pytest.raises(pareto.NoFeasibleTrial):
        pareto.recommend(inf, ["a", "b"], ReportConfig())


def test_attainment_and_ratio_at_equal_error() -> None:
    a = np.array([[0.1, 10.0], [0.2, 4.0], [0.4, 1.0]])
    assert pareto.attainment(a, np.array([0.05, 0.1, 0.3, 1.0])).tolist() == [
        np.inf,
        10.0,
        4.0,
        1.0,
    ]
    b = a * np.array([1.0, 7.0])
    assert pareto.ratio_at_equal_x(a, b) == pytest.approx(7.0, rel=1e-12)
    assert pareto.ratio_at_equal_x(b, a) == pytest.approx(1.0 / 7.0, rel=1e-12)
    assert np.isnan(pareto.ratio_at_equal_x(a, np.zeros((0, 2))))


def test_paired_wilcoxon_exact_values() -> None:
    y = np.linspace(1.0, 2.0, 10)
    x = y + np.arange(1.0, 11.0)  # x − y = 1 … 10, all positive
    t = pareto.paired_test("chattering", x, y)
    # exact two-sided signed-rank p with every rank on one side: 2 / 2^10
    assert t.p_value == pytest.approx(2.0 / 2**10, rel=1e-9)
    assert (t.n, t.wins, t.losses, t.ties, t.n_excluded) == (10, 0, 10, 0, 0)
    assert t.median_diff == pytest.approx(5.5)


def test_paired_test_drops_non_finite_pairs_and_handles_all_equal() -> None:
    x = np.array([1.0, np.inf, 3.0, 4.0])
    t = pareto.paired_test("rms_error_deg", x, x.copy())
    assert (t.n, t.n_excluded, t.ties) == (3, 1, 3)
    assert np.isnan(t.p_value)


def test_pseudo_weights_ignore_an_objective_constant_on_the_front() -> None:
    x = np.linspace(0.0, 1.0, 11)
    F = np.column_stack([x, 1.0 - x, np.zeros_like(x)])  # saturation 0 everywhere
    cfg = ReportConfig(decision="pseudo_weights", weights=[0.8, 0.2, 1.0])
    # weights 0.8 / 0.2 on the two varying objectives: pseudo-weight (1 − x, x) closest at x = 0.2
    assert pareto.choose(F, cfg)[0] == 2
