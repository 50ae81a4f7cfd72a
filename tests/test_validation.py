"""Validation of candidates on scenarios the tuner never saw (ehstune.decide.validation):
the set, the statistics against direct simulations, untrackable scenarios, the cache."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from synthetic_results import MODERATE

from ehstune.analysis.flowbudget import flow_ratios
from ehstune.controllers import make_gains
from ehstune.decide.validation import (
    rail_reversal_rate,
    search_seed,
    validate,
    validation_digest,
    validation_scenarios,
)
from ehstune.decide.validationfile import VALIDATION_FILE, read_cache
from ehstune.decide.valset import (
    MAX_CORNERS,
    SEED_TAG,
    n_corners,
    scenario_from_record,
    validation_seed,
    validation_summary,
)
from ehstune.report.decision import rail_rates
from ehstune.sim.metrics import METRIC_NAMES, aggregate
from ehstune.sim.simulation import run_batch, trace_frame
from ehstune.study import Study, parse_study

CONTROLLERS = ("bsmc", "stabc")


def make_study(validation: dict[str, Any] | None = None, **uncertainty: Any) -> Study:
    unc = {"scenarios": 6, "delta_f": [-0.3, 0.3], **uncertainty}
    return parse_study(
        {
            "study": {"name": "val-test", "seed": 3, "controllers": list(CONTROLLERS)},
            "simulation": {"duration": 0.2, "t_skip": 0.05},
            "uncertainty": unc,
            "validation": {"scenarios": 8, "top": 1, "worst_popsize": 1, "worst_maxiter": 2,
                           **(validation or {})},
        }
    )  # fmt: skip


def candidates(study: Study) -> pd.DataFrame:
    rows = []
    for c in CONTROLLERS:
        for i, g in enumerate(MODERATE[c]):
            rows.append({"controller": c, "trial": i, "replicate": 0, **g})
    return pd.DataFrame(rows)


def direct(study: Study, scen: Any) -> dict[tuple[str, int], tuple[np.ndarray, np.ndarray]]:
    """(metrics (S, M), diverged (S,)) of every candidate, one run_batch per controller."""
    out = {}
    for c in CONTROLLERS:
        gains = [make_gains(c, v) for v in MODERATE[c]]
        b = run_batch(study.plant, gains, scen, study.simulation, study.reference)
        for i in range(len(gains)):
            out[(c, i)] = (b.metrics[i], b.diverged[i])
    return out


def test_the_set_has_its_size_corners_and_its_own_seed() -> None:
    study = make_study(fixed=[{"leakage_scale": 1.0, "friction": 20.0, "delta_f_before": 0.1}])
    cfg = study.validation
    scen = validation_scenarios(study, cfg)
    assert len(scen) == 1 + 8 + 8  # fixed row, 2^3 corners, 8 draws
    assert scen.source == ("fixed",) + ("corner",) * 8 + ("sobol",) * 8
    want = int(np.random.SeedSequence([3, SEED_TAG]).generate_state(1, dtype=np.uint32)[0])
    assert validation_seed(study, cfg) == want == scen.seed
    corners = np.column_stack([scen.leakage_scale, scen.friction, scen.delta_f_before])[1:9]
    assert {tuple(r) for r in corners} == {
        (a, b, c) for a in (0.0, 2.0) for b in (0.0, 50.0) for c in (-0.3, 0.3)
    }
    tuning = study.scenario_set()  # the draws are not the tuning set's
    draws = np.column_stack([scen.leakage_scale, scen.friction, scen.delta_f_before])[9:]
    tune = np.column_stack([tuning.leakage_scale, tuning.friction, tuning.delta_f_before])
    assert not np.isin(draws[:, 0], tune[:, 0]).any()
    assert not np.isin(scen.keys, tuning.keys).any()  # nor its noise streams
    again = validation_scenarios(study, cfg)
    assert again.digest() == scen.digest() and np.array_equal(again.keys, scen.keys)
    other = validation_scenarios(study.with_meta(seed=4), cfg)
    assert other.digest() != scen.digest()
    fixed_seed = validation_scenarios(study, cfg.model_copy(update={"seed": 7}))
    assert fixed_seed.seed == 7 and fixed_seed.digest() != scen.digest()
    no_corners = validation_scenarios(study, cfg.model_copy(update={"corners": False}))
    assert len(no_corners) == 9
    assert n_corners(study) == 8
    summary = validation_summary(study, cfg, scen)
    assert summary == {"scenarios": 8, "corners": 8, "fixed": 1, "size": 17, "seed": want,
                       "untrackable": int((flow_ratios(study, scen) > 1.0).sum())}  # fmt: skip


def test_more_than_eight_ranged_factors_keep_256_distinct_corners() -> None:
    rel = {"beta": 0.1, "kt": 0.1, "I": 0.1, "B": 0.1, "V0": 0.1}
    study = make_study(relative=rel, valve_damping=[0.5, 0.9])  # 3 + 5 + 1 = 9 factors
    scen = validation_scenarios(study, study.validation)
    c = [i for i, s in enumerate(scen.source) if s == "corner"]
    assert len(c) == MAX_CORNERS == 256
    pts = np.column_stack([scen.leakage_scale, scen.friction, scen.delta_f_before,
                           scen.relative, scen.effect("valve_damping")])[c]  # fmt: skip
    assert len({tuple(p) for p in pts}) == 256
    lows = np.array([0.0, 0.0, -0.3, -0.1, -0.1, -0.1, -0.1, -0.1, 0.5])
    highs = np.array([2.0, 50.0, 0.3, 0.1, 0.1, 0.1, 0.1, 0.1, 0.9])
    order = [0, 1, 2, 3, 4, 5, 6, 7, 8]
    assert any(np.allclose(p[order], lows) for p in pts)
    assert any(np.allclose(p[order], highs) for p in pts)
    assert np.all(np.isclose(pts, lows) | np.isclose(pts, highs))


def test_validated_numbers_equal_a_direct_simulation() -> None:
    study = make_study()
    cfg = study.validation
    scen = validation_scenarios(study, cfg)
    req = study.requirements.model_copy(update={"untrackable": "include"})
    out = validate(study, candidates(study), scen, cfg, req, None)
    assert len(out) == 4 and list(out["trial"]) == [0, 1, 0, 1]
    assert out.groupby("controller")["searched"].sum().tolist() == [1, 1]  # top = 1
    ref = direct(study, scen)
    for _, r in out.iterrows():
        met, div = ref[(r["controller"], int(r["trial"]))]
        if not r["searched"]:
            assert r["n_validation"] == len(scen)
            for j, m in enumerate(METRIC_NAMES):
                assert r[f"val_{m}"] == float(aggregate(met[:, j], "max"))
                assert r[f"val_{m}_median"] == float(np.median(met[:, j]))
                assert r[f"worst_{m}"] == float(met[:, j].max())
        else:  # the searches' points join the set: never better than the set alone
            assert r["n_validation"] >= len(scen)
            for j, m in enumerate(METRIC_NAMES):
                assert r[f"worst_{m}"] >= float(met[:, j].max())
        assert r["diverged"] == bool(div.any())
        # the worst scenario, simulated again, gives the worst value
        for m in ("rms_error_deg", "saturation"):
            one = scenario_from_record(json.loads(r[f"worst_{m}_scenario"]))
            g = make_gains(r["controller"], MODERATE[r["controller"]][int(r["trial"])])
            b = run_batch(study.plant, [g], one, study.simulation, study.reference)
            assert b.metrics[0, 0, METRIC_NAMES.index(m)] == pytest.approx(r[f"worst_{m}"], 1e-12)
        # the rail-reversal rate: a full-rate run on the worst-saturation scenario
        one = scenario_from_record(json.loads(r["worst_rail_reversal_hz_scenario"]))
        b = run_batch(study.plant, [g], one, study.simulation, study.reference, [(0, 0)], 1)
        f = trace_frame(b.traces[0])
        u = f["u"].to_numpy()[f["t"].to_numpy() >= study.simulation.t_skip - 1e-12]
        want = rail_reversal_rate(u, study.simulation.sample_time, study.plant.u_max)
        assert r["val_rail_reversal_hz"] == want
    assert out.attrs["simulated"] >= 4 * len(scen)
    again = validate(study, candidates(study), scen, cfg, req, None)
    pd.testing.assert_frame_equal(out, again)  # deterministic


def test_rail_reversal_rate_counts_as_the_report() -> None:
    rng = np.random.default_rng(0)
    u = np.clip(rng.normal(0.0, 8.0, 500), -10.0, 10.0)
    got = rail_reversal_rate(u, 1e-4, 10.0)
    assert got == rail_rates(u, 1e-4, 10.0)[0] and got > 0.0
    assert rail_reversal_rate(np.array([10.0, -8.0, 10.0]), 0.5, 10.0) == 2.0


def test_untrackable_scenarios_are_left_out_and_counted() -> None:
    study = make_study(delta_f=[-0.3, 2.5])
    cfg = study.validation.model_copy(update={"corners": False, "scenarios": 16})
    scen = validation_scenarios(study, cfg)
    bad = flow_ratios(study, scen) > 1.0
    assert 0 < bad.sum() < len(scen)
    cands = candidates(study)
    out = validate(study, cands, scen, cfg, study.requirements, None)
    ref = direct(study, scen)
    j = METRIC_NAMES.index("rms_error_deg")
    for _, r in out[~out["searched"]].iterrows():
        met, _ = ref[(r["controller"], int(r["trial"]))]
        assert r["n_untrackable"] == bad.sum()
        assert r["n_validation"] == len(scen) - bad.sum()
        assert r["val_rms_error_deg"] == met[~bad, j].max()
        assert r["val_rms_error_deg"] < met[:, j].max()  # the excluded ones were the worst
    for _, r in out[out["searched"]].iterrows():  # a searched point is never untrackable
        rec = json.loads(r["worst_rms_error_deg_scenario"])
        assert flow_ratios(study, scenario_from_record(rec))[0] <= 1.0
    inc = validate(study, cands, scen, cfg, study.requirements.model_copy(
        update={"untrackable": "include"}), None)  # fmt: skip
    for _, r in inc[~inc["searched"]].iterrows():
        met, _ = ref[(r["controller"], int(r["trial"]))]
        assert r["n_validation"] == len(scen) and r["n_untrackable"] == bad.sum()
        assert r["val_rms_error_deg"] == met[:, j].max()


def test_the_cache_is_reused_and_invalidated(tmp_path: Path) -> None:
    study = make_study()
    cfg = study.validation
    scen = validation_scenarios(study, cfg)
    req = study.requirements
    cands = candidates(study)
    first = validate(study, cands, scen, cfg, req, tmp_path)
    assert first.attrs["simulated"] > 0 and (tmp_path / VALIDATION_FILE).is_file()
    second = validate(study, cands, scen, cfg, req, tmp_path)
    assert second.attrs["simulated"] == 0 and second.attrs["notes"] == []
    pd.testing.assert_frame_equal(first, second)
    # the searched candidates alone, in another order: nothing simulated, the same rows
    top = list(np.flatnonzero(first["searched"].to_numpy()))[::-1]
    sub = validate(study, cands.iloc[top], scen, cfg, req, tmp_path)
    assert sub.attrs["simulated"] == 0
    want = first.iloc[top].reset_index(drop=True)
    pd.testing.assert_frame_equal(sub, want, check_like=True)
    # an unsearched one alone becomes its controller's top: only its searches run
    rest = int(np.flatnonzero(~first["searched"].to_numpy())[0])
    before, _ = read_cache(tmp_path / VALIDATION_FILE, first.attrs["digest"])
    alone = validate(study, cands.iloc[[rest]], scen, cfg, req, tmp_path)
    after, _ = read_cache(tmp_path / VALIDATION_FILE, first.attrs["digest"])
    assert before is not None and after is not None
    assert alone.attrs["simulated"] > 0 and bool(alone["searched"].iloc[0])
    assert after["source"].eq("set").sum() == before["source"].eq("set").sum()
    assert after["source"].ne("set").sum() == before["source"].ne("set").sum() + 2
    # a changed search budget changes the digest: everything is simulated again
    cfg2 = cfg.model_copy(update={"worst_maxiter": 3})
    assert validation_digest(study, scen, cfg2, req) != validation_digest(study, scen, cfg, req)
    third = validate(study, cands, scen, cfg2, req, tmp_path)
    assert third.attrs["simulated"] >= 4 * len(scen)
    assert "other settings" in third.attrs["notes"][0]
    # a damaged file: a one-line note, recomputed, the same numbers
    (tmp_path / VALIDATION_FILE).write_bytes(b"PAR1 not a parquet file")
    fourth = validate(study, cands, scen, cfg2, req, tmp_path)
    assert len(fourth.attrs["notes"]) == 1 and "\n" not in fourth.attrs["notes"][0]
    assert "damaged" in fourth.attrs["notes"][0]
    pd.testing.assert_frame_equal(third, fourth)
    frame, note = read_cache(tmp_path / VALIDATION_FILE, fourth.attrs["digest"])
    assert note is None and frame is not None and len(frame) >= 4 * len(scen)


def test_without_searches_the_numbers_are_over_the_set_whatever_the_cache(
    tmp_path: Path,
) -> None:
    study = make_study()
    cfg, req = study.validation, study.requirements
    scen = validation_scenarios(study, cfg)
    cands = candidates(study)
    n = len(scen)
    plain = validate(study, cands, scen, cfg, req, None, searches=False)
    assert not plain["searched"].any() and (plain["n_validation"] <= n).all()
    # equal to the direct simulation's worst case over the set (no search ever ran)
    sims = direct(study, scen)
    j = METRIC_NAMES.index("rms_error_deg")
    for i, r in plain.iterrows():
        m, _ = sims[(str(r["controller"]), int(r["trial"]))]
        inc = ~(flow_ratios(study, scen) > 1.0)
        assert r["val_rms_error_deg"] == pytest.approx(float(np.max(m[inc, j])), rel=1e-12), i
    # with searches into a cache, then without: the set rows are reused and the searched
    # rows held by the cache are not counted
    full = validate(study, cands, scen, cfg, req, tmp_path)
    assert full["searched"].sum() == len(CONTROLLERS)  # top = 1 per controller
    again = validate(study, cands, scen, cfg, req, tmp_path, searches=False)
    assert again.attrs["simulated"] <= len(cands)  # at most a rail run each, no set, no search
    pd.testing.assert_frame_equal(again, plain)
    # and the other way: a cache written without searches gets them when they are asked for
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    validate(study, cands, scen, cfg, req, fresh, searches=False)
    later = validate(study, cands, scen, cfg, req, fresh)
    assert later.attrs["simulated"] > 0
    pd.testing.assert_frame_equal(later, full)


def test_search_seeds_depend_on_candidate_and_metric() -> None:
    k = ("bsmc", 0, 5, "0123456789abcdef")
    s = search_seed(11, k, "saturation")
    assert s == search_seed(11, k, "saturation")
    assert s != search_seed(11, k, "rms_error_deg")
    assert s != search_seed(12, k, "saturation")
    assert s != search_seed(11, ("bsmc", 0, 6, k[3]), "saturation")


def test_a_trials_governor_is_simulated_and_keys_the_cache(tmp_path: Path) -> None:
    base = make_study()
    d = base.model_dump(mode="json", by_alias=True)
    d["governor"] = {"kind": "rate"}
    d["study"]["controllers"] = ["bsmc"]
    study = parse_study(d)
    cfg = study.validation.model_copy(update={"corners": False})
    scen = validation_scenarios(study, cfg)
    g = MODERATE["bsmc"][0]
    cands = pd.DataFrame(
        [{"controller": "bsmc", "trial": t, "replicate": 0, **g, "governor_usage": u}
         for t, u in ((0, 1.0), (1, 0.6), (2, 0.6))]
    )  # fmt: skip
    out = validate(study, cands, scen, cfg, study.requirements.model_copy(
        update={"untrackable": "include"}), tmp_path)  # fmt: skip
    gains = make_gains("bsmc", g)
    for _, r in out[~out["searched"]].iterrows():
        gov = study.governor.with_params({"usage": float(cands["governor_usage"][r.name])})
        b = run_batch(study.plant, [gains], scen, study.simulation, study.reference, governor=gov)
        assert r["val_rms_error_deg"] == b.metrics[0, :, 0].max()
    assert out["val_rms_error_deg"].nunique() >= 2  # the governor changes the numbers
    frame, _ = read_cache(tmp_path / VALIDATION_FILE, out.attrs["digest"])
    assert frame is not None and frame["gains_key"].nunique() == 2  # trials 1, 2: same usage
    empty = validate(study, cands.iloc[:0], scen, cfg, study.requirements, None)
    assert len(empty) == 0 and "val_saturation" in empty and empty.attrs["simulated"] == 0


def test_an_interrupted_validation_resumes(tmp_path: Path) -> None:
    study = make_study()
    cfg = study.validation
    scen = validation_scenarios(study, cfg)
    cands = candidates(study)
    part = validate(study, cands[cands["controller"] == "bsmc"], scen, cfg, study.requirements,
                    tmp_path)  # fmt: skip
    done, _ = read_cache(tmp_path / VALIDATION_FILE, part.attrs["digest"])
    assert done is not None and set(done["controller"]) == {"bsmc"}
    full = validate(study, cands, scen, cfg, study.requirements, tmp_path)
    fresh = validate(study, cands, scen, cfg, study.requirements, None)
    # only the other controller was simulated, and the frame is the one from scratch
    assert full.attrs["simulated"] < fresh.attrs["simulated"]
    assert full.attrs["simulated"] >= 2 * len(scen)
    pd.testing.assert_frame_equal(full, fresh)


@pytest.mark.parametrize("cut", [0, 4, 100, -200, -9, -1])
def test_a_damaged_cache_is_a_note_never_an_error(tmp_path: Path, cut: int) -> None:
    study = make_study()
    cfg = study.validation
    scen = validation_scenarios(study, cfg)
    req = study.requirements.model_copy(update={"untrackable": "include"})
    c = candidates(study).iloc[[0]]
    out = validate(study, c, scen, cfg, req, tmp_path)
    path = tmp_path / VALIDATION_FILE
    data = path.read_bytes()
    path.write_bytes(data[:cut] if cut else b"")
    frame, note = read_cache(path, out.attrs["digest"])
    assert frame is None and note is not None and "\n" not in note
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(flipped))
    frame, note = read_cache(path, out.attrs["digest"])  # either still valid, or a note
    assert (frame is None) == (note is not None)
    if frame is not None:
        assert len(frame) == len(read_cache_rows(data, tmp_path, out.attrs["digest"]))


def read_cache_rows(data: bytes, d: Path, digest: str) -> pd.DataFrame:
    p = d / "copy.parquet"
    p.write_bytes(data)
    frame, _ = read_cache(p, digest)
    assert frame is not None
    return frame


def test_the_ideal_loop_has_no_deployment_corners() -> None:
    study = make_study(valve_bandwidth=[80.0, 150.0])
    assert n_corners(study) == 16
    twin = study.without_effects()
    scen = validation_scenarios(twin, twin.validation)
    assert n_corners(twin) == 8 and scen.source.count("corner") == 8
    assert not scen.has_effects
