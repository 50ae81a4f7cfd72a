"""Sobol sensitivity: analytic indices of a linear model, and the real kernel on a 0.3 s run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from synthetic_results import MODERATE, make_results_dir

import ehstune.analysis.sensitivity as sens_mod
from ehstune.analysis.sensitivity import COLUMNS, SensitivityError, sobol_indices, sobol_sensitivity
from ehstune.cli import main
from ehstune.controllers import make_gains
from ehstune.sim.factors import FactorBox, factor_box
from ehstune.sim.scenarios import Uncertainty
from ehstune.study import Study, parse_study

GAINS = make_gains("stabc", MODERATE["stabc"][0])


def test_linear_model_has_its_analytic_indices() -> None:
    # y = 4·x1 + x2 + 0·x3 with x ~ U[0, 1]: Var = (16 + 1)/12, S1 = ST = (16/17, 1/17, 0)
    box = FactorBox(("x1", "x2", "x3"), ((0.0, 1.0),) * 3, ())
    df = sobol_indices(box, lambda x: 4 * x[:, 0] + x[:, 1], ["y"], 1024, seed=3)
    s1 = df.set_index("factor")["S1"]
    st = df.set_index("factor")["ST"]
    assert s1["x1"] == pytest.approx(16 / 17, abs=0.03)
    assert s1["x2"] == pytest.approx(1 / 17, abs=0.02)
    assert st["x1"] == pytest.approx(16 / 17, abs=0.03)
    assert abs(s1["x3"]) < 1e-12 and abs(st["x3"]) < 1e-12  # no effect at all: exactly zero


def study_without_leakage_effect() -> Study:
    # c1 = c2 = c3 = 0: the leakage scale multiplies zero, so it cannot change any metric
    return parse_study(
        {
            "study": {"name": "sens"},
            "simulation": {"duration": 0.3},
            "plant": {"c1": 0.0, "c2": 0.0, "c3": 0.0},
            "uncertainty": {
                "scenarios": 4,
                "leakage_scale": [0.0, 2.0],
                "friction": [0.0, 5.0],
                "delta_f": [-0.5, 0.5],
                "relative": {"beta": 0.2},
            },
            "objectives": {"names": ["rms_error_deg", "chattering", "saturation"]},
        }
    )


@pytest.fixture(scope="module")
def kernel_indices() -> pd.DataFrame:
    return sobol_sensitivity(study_without_leakage_effect(), "stabc", GAINS, n=128, seed=1).table


def test_a_factor_without_effect_gets_zero_and_the_dominant_one_the_largest(
    kernel_indices: pd.DataFrame,
) -> None:
    df = kernel_indices
    assert list(df.columns) == list(COLUMNS)
    rms = df[df["objective"] == "rms_error_deg"].set_index("factor")
    assert set(rms.index) == {"leakage_scale", "friction", "delta_f", "rel_beta"}
    assert abs(rms.loc["leakage_scale", "S1"]) < 1e-12  # identical outputs: exactly zero
    assert abs(rms.loc["leakage_scale", "ST"]) < 1e-12
    # δf ∈ [−0.5, 0.5] moves the flow demand by ±50 %; friction ≤ 5 rad/s² is a small torque
    assert rms["ST"].idxmax() == "delta_f"
    assert rms.loc["delta_f", "ST"] > 0.5
    assert rms.loc["delta_f", "ST"] > 5 * rms.loc["friction", "ST"]


def test_all_samples_run_in_one_batch(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    real = sens_mod.run_batch

    def counting(*args: Any, **kw: Any) -> Any:
        calls.append(len(args[2]))
        return real(*args, **kw)

    monkeypatch.setattr(sens_mod, "run_batch", counting)
    res = sobol_sensitivity(study_without_leakage_effect(), "stabc", GAINS, n=8, seed=0)
    assert calls == [8 * (4 + 2)]  # Saltelli, first and total order: N·(D + 2), one call
    assert res.n_runs == 48


def test_a_constant_objective_has_undefined_indices() -> None:
    box = FactorBox(("a", "b"), ((0.0, 1.0), (0.0, 1.0)), ())
    df = sobol_indices(box, lambda x: np.column_stack([x[:, 0], np.zeros(len(x))]), ["y", "z"],
                       64, seed=0)  # fmt: skip
    assert df[df["objective"] == "z"][["S1", "ST"]].isna().all().all()
    assert df[df["objective"] == "y"]["ST"].notna().all()


def test_bad_sample_sizes_and_empty_boxes_are_rejected() -> None:
    box = factor_box(Uncertainty())
    with pytest.raises(SensitivityError, match="power of two"):
        sobol_indices(box, lambda x: x[:, :1], ["y"], 100, seed=0)
    point = factor_box(
        Uncertainty(leakage_scale=[1.0, 1.0], friction=[5.0, 5.0], delta_f=[0.1, 0.1])
    )
    assert len(point) == 0 and dict(point.held)["friction"] == 5.0
    with pytest.raises(SensitivityError, match="no free factor"):
        sobol_indices(point, lambda x: x, ["y"], 8, seed=0)


def test_divergence_gets_its_own_indices() -> None:
    # these BSMC gains run away to the end stop when δf < −0.35 (less true displacement flow
    # than the model's f̂): the metrics are then infinite, their indices undefined
    study = parse_study(
        {"study": {"name": "div"}, "simulation": {"duration": 0.2}, "uncertainty": {"scenarios": 2}}
    )
    res = sobol_sensitivity(study, "bsmc", make_gains("bsmc", MODERATE["bsmc"][0]), n=64, seed=2)
    assert 0 < res.n_diverged < res.n_runs
    df = res.table
    assert df[df["objective"] == "rms_error_deg"][["S1", "ST"]].isna().all().all()
    div = df[df["objective"] == "diverged"].set_index("factor")
    assert div["ST"].idxmax() == "delta_f"
    assert div.loc["delta_f", "ST"] > 0.8
    assert "diverged" in res.to_text()


def test_cli_writes_the_csv_of_the_recommended_gains(tmp_path: Path) -> None:
    path, _ = make_results_dir(
        tmp_path / "r",
        {
            "study": {"name": "r", "controllers": ["stabc"]},
            "simulation": {"duration": 0.2},
            "uncertainty": {"scenarios": 4},
        },
    )
    assert main(["sensitivity", str(path), "-n", "16"]) == 0
    df = pd.read_csv(path / "sensitivity_stabc.csv")
    assert list(df.columns) == list(COLUMNS)
    assert set(df["factor"]) == {"leakage_scale", "friction", "delta_f"}
    assert len(df) == 3 * 3  # three default objectives × three factors
    assert df[["S1", "ST"]].notna().all().all()
    assert main(["sensitivity", str(path), "--controller", "bsmc"]) == 2  # not in the study


def test_confidence_intervals_are_reproducible_with_seed_zero() -> None:
    """SALib seeds its bootstrap only for a truthy seed; seed 0 (the CLI default) must still
    give the same confidence half-widths on every run."""
    box = FactorBox(("x1", "x2"), ((0.0, 1.0),) * 2, ())

    def run() -> pd.DataFrame:
        return sobol_indices(box, lambda x: 4 * x[:, 0] + x[:, 1] ** 2, ["y"], 256, seed=0)

    a, b = run(), run()
    pd.testing.assert_frame_equal(a, b)
    assert np.isfinite(a["ST_conf"]).all() and (a["ST_conf"] > 0).all()
