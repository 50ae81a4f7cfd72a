"""Gains files and export directories: round trip, rejection, picking trials from results."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from ehstune.analysis.stability import check_all, estimate_study_bounds
from ehstune.cli import main
from ehstune.controllers import get, make_gains
from ehstune.deploy.codegen import C_FILES
from ehstune.deploy.exportdir import (
    EXPORT_FILES,
    ExportError,
    export_from_gains,
    export_from_results,
    parse_pick,
)
from ehstune.deploy.gainsfile import (
    GainsFileError,
    canonical_json,
    load_gains_file,
    parse_gains_file,
    write_gains_file,
)
from ehstune.deploy.pick import split_replicate
from ehstune.errors import ConfigError
from ehstune.sim.metrics import METRIC_NAMES, aggregate
from ehstune.sim.simulation import run_batch
from ehstune.study import Study, parse_study
from ehstune.tune.results import build_meta, gain_columns, write_results

#: A short study (0.3 s, 2 fixed scenarios) so that every export re-simulates in well under 1 s.
SMALL = {
    "study": {"name": "small", "seed": 3, "controllers": ["bsmc", "stabc"]},
    "simulation": {"duration": 0.3, "t_skip": 0.05},
    "uncertainty": {
        "scenarios": 0,
        "fixed": [
            {"leakage_scale": 1.0, "friction": 20.0, "delta_f_before": 0.2, "delta_f_after": 0.2},
            {"leakage_scale": 0.5, "friction": 0.0, "delta_f_before": -0.3, "delta_f_after": 0.1,
             "switch_time": 0.15},
        ],
    },
    "objectives": {"names": ["rms_error_deg", "chattering"]},
}  # fmt: skip

TRIAL_GAINS: dict[str, list[dict[str, float]]] = {
    "stabc": [
        {"c": 200.0, "k1": 200.0, "eta1": 80.0, "eta2": 1e5, "eta3": 1e7, "lambda": 1.0475},
        {"c": 150.0, "k1": 250.0, "eta1": 90.0, "eta2": 3e4, "eta3": 2e6, "lambda": 2.0},
        {"c": 300.0, "k1": 100.0, "eta1": 60.0, "eta2": 1e6, "eta3": 1e8, "lambda": 1.5},
    ],
    "bsmc": [
        {"c": 200.0, "k1": 200.0, "eta1": 80.0, "eta2": 1e6, "k2": 0.0},
        {"c": 100.0, "k1": 300.0, "eta1": 90.0, "eta2": 3e5, "k2": 10.0},
    ],
}


def _trials(study: Study, bounds: Any) -> pd.DataFrame:
    """A trials table per the results contract, with metrics from a real simulation."""
    scen = study.scenario_set()
    rows = []
    for ctl, sets in TRIAL_GAINS.items():
        gains = [make_gains(ctl, g, study.options(ctl)) for g in sets]  # type: ignore[arg-type]
        res = run_batch(study.plant, gains, scen, study.simulation, study.reference)
        agg = aggregate(np.moveaxis(res.metrics, 2, 1), study.objectives.aggregate)
        for i, g in enumerate(gains):
            row: dict[str, Any] = {
                "controller": ctl, "trial": i, "state": "COMPLETE", "feasible": i != 1,
                "diverged": bool(res.diverged[i].any()), "reason": "" if i != 1 else "lmi",
                "is_paper": False, "duration_s": 0.01,
            }  # fmt: skip
            d = g.to_dict()
            row.update({c: d.get(c, math.nan) for c in gain_columns()})
            row.update({m: float(agg[i, j]) for j, m in enumerate(METRIC_NAMES)})
            for k, c in check_all(ctl, g, bounds).items():  # type: ignore[arg-type]
                row[f"margin_{k}"] = c.margin
            rows.append(row)
    return pd.DataFrame(rows)


@pytest.fixture(scope="module")
def results_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic results directory (study.json, trials.parquet, scenarios.parquet)."""
    study = parse_study(SMALL)
    bounds = estimate_study_bounds(study)
    out = tmp_path_factory.mktemp("results") / "small"
    scen = study.scenario_set()
    write_results(out, study, _trials(study, bounds), scen, build_meta(study, "none", scen, bounds))
    return out


@pytest.fixture(scope="module")
def exported(results_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("exp") / "stabc"
    export_from_results(results_dir, "stabc", out, pick="trial:0")
    return out


def test_pick_parsing() -> None:
    assert parse_pick("recommended") == ("recommended", None)
    assert parse_pick("trial:12") == ("trial", 12)
    assert parse_pick("best:chattering") == ("best", "chattering")
    assert parse_pick("trial:12@r2") == ("trial", 12) and split_replicate("trial:12@r2")[1] == 2
    assert parse_pick("best:saturation@r0") == ("best", "saturation")
    assert split_replicate("trial:12") == ("trial:12", None)
    bad_picks = ("trial:x", "best:speed", "first", "trial:-1", "trial:3@r", "trial:3@rx",
                 "trial:3@1", "decided@r1", "trial:3@r1@r2")  # fmt: skip
    for bad in bad_picks:
        with pytest.raises(ConfigError, match=r"^pick: expected"):
            parse_pick(bad)


@pytest.fixture(scope="module")
def replicated(results_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``results_dir`` with a second replicate: stabc trials 0..2 again, each with the gains
    and stored metrics of trial (i + 1) % 3 of replicate 0 (real simulations, so an export
    reproduces them)."""
    out = tmp_path_factory.mktemp("rep") / "small"
    shutil.copytree(results_dir, out)
    t = pd.read_parquet(out / "trials.parquet").assign(replicate=0)
    r1 = t[t["controller"] == "stabc"].copy()
    r1["trial"] = (r1["trial"] - 1) % 3
    r1["replicate"] = 1
    pd.concat([t, r1], ignore_index=True).to_parquet(out / "trials.parquet", index=False)
    return out


def test_a_trial_number_names_its_replicate(replicated: Path, tmp_path: Path, capsys: Any) -> None:
    t = pd.read_parquet(replicated / "trials.parquet")
    assert sorted(set(t["replicate"])) == [0, 1]
    # trial:1 is in both replicates: refused with one line naming them, nothing written
    with pytest.raises(ExportError, match=r"--pick trial:1 is ambiguous: stabc has a trial 1 "
                       r"in replicates 0, 1; name one, e\.g\. --pick trial:1@r0$"):  # fmt: skip
        export_from_results(replicated, "stabc", tmp_path / "x", pick="trial:1")
    assert not (tmp_path / "x").exists()
    rc = main(["export", str(replicated), "--controller", "stabc", "--pick", "trial:1",
               "--out", str(tmp_path / "y")])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "is ambiguous" in err
    # @r1 takes replicate 1's trial 1: the gains of replicate 0's trial 2
    s = export_from_results(replicated, "stabc", tmp_path / "r1", pick="trial:1@r1")
    want = t[(t["controller"] == "stabc") & (t["replicate"] == 0) & (t["trial"] == 2)].iloc[0]
    assert s.gains_file.provenance.trial == 1
    assert s.gains_file.provenance.controller_study == "small/stabc/r1"
    got = dict(s.gains_file.gains)
    assert got["c"] == want["c"] and got["eta2"] == want["eta2"]
    s0 = export_from_results(replicated, "stabc", tmp_path / "r0", pick="trial:1@r0")
    assert s0.gains_file.provenance.controller_study == "small/stabc"
    assert dict(s0.gains_file.gains)["c"] != got["c"]
    # bsmc has one replicate: trial:1 is not ambiguous; a replicate it lacks is named
    export_from_results(replicated, "bsmc", tmp_path / "b", pick="trial:1")
    with pytest.raises(ExportError, match=r"bsmc has no replicate 1 \(r0\)$"):
        export_from_results(replicated, "bsmc", tmp_path / "b1", pick="trial:1@r1")
    with pytest.raises(ExportError, match=r"stabc has no trial 7 \(replicate 1\)$"):
        export_from_results(replicated, "stabc", tmp_path / "s7", pick="trial:7@r1")


def test_export_from_results_records_trial_and_objectives(
    exported: Path, results_dir: Path
) -> None:
    assert sorted(p.name for p in exported.iterdir()) == sorted(EXPORT_FILES)
    gf = load_gains_file(exported / "gains.json")
    trials = pd.read_parquet(results_dir / "trials.parquet")
    row = trials[(trials.controller == "stabc") & (trials.trial == 0)].iloc[0]
    assert gf.provenance.study == "small"
    assert gf.provenance.controller_study == "small/stabc"
    assert gf.provenance.trial == 0 and gf.provenance.seed == 3
    assert gf.gains == {**TRIAL_GAINS["stabc"][0], "eps": 1e7 / (2 * 1e5)}
    for m in METRIC_NAMES:  # re-simulated at export, equal to the tuner's numbers
        assert gf.objectives.values[m] == pytest.approx(row[m], rel=1e-12)
    assert gf.objectives.names == ["rms_error_deg", "chattering"]
    assert gf.stability.margins is not None
    assert set(gf.stability.margins) == {"outer", "paper", "lmi"}
    for k, m in gf.stability.margins.items():
        assert m.margin == pytest.approx(row[f"margin_{k}"], rel=1e-6)
        assert m.ok == (m.margin is not None and m.margin > 0)
    meta = json.loads((results_dir / "study.json").read_text())
    assert gf.stability.bounds == meta["bounds"]
    assert gf.provenance.scenario_digest == meta["scenario_digest"]


def test_pick_best_and_recommended(results_dir: Path, tmp_path: Path) -> None:
    trials = pd.read_parquet(results_dir / "trials.parquet")
    feas = trials[(trials.controller == "stabc") & trials.feasible]
    want = int(feas.sort_values("chattering").iloc[0]["trial"])
    s = export_from_results(results_dir, "stabc", tmp_path / "best", pick="best:chattering")
    assert s.gains_file.provenance.trial == want
    s = export_from_results(results_dir, "bsmc", tmp_path / "rec", pick="recommended")
    assert s.gains_file.provenance.trial == 0  # the only feasible bsmc trial
    assert s.gains_file.options == {} and s.gains_file.gains["k2"] == 0.0


def test_stale_results_are_refused(results_dir: Path, tmp_path: Path) -> None:
    bad = tmp_path / "stale"
    bad.mkdir()
    for f in ("study.json", "scenarios.parquet"):
        (bad / f).write_bytes((results_dir / f).read_bytes())
    trials = pd.read_parquet(results_dir / "trials.parquet")
    trials.loc[(trials.controller == "bsmc") & (trials.trial == 0), "rms_error_deg"] *= 1.001
    trials.to_parquet(bad / "trials.parquet")
    with pytest.raises(ExportError, match="rms_error_deg re-simulates"):
        export_from_results(bad, "bsmc", tmp_path / "out", pick="trial:0")
    with pytest.raises(ExportError, match="no trial 7"):
        export_from_results(results_dir, "bsmc", tmp_path / "out", pick="trial:7")
    assert not (tmp_path / "out").exists()


def test_round_trip_is_byte_identical(exported: Path, tmp_path: Path) -> None:
    text = (exported / "gains.json").read_text()
    gf = load_gains_file(exported)
    write_gains_file(gf, tmp_path / "again.json")
    assert (tmp_path / "again.json").read_text() == text
    # export --gains <exported gains.json> keeps the content: same file, same code
    s = export_from_gains(exported / "gains.json", "stabc", tmp_path / "re")
    assert (tmp_path / "re" / "gains.json").read_text() == text
    for n in C_FILES:
        assert (tmp_path / "re" / n).read_text() == (exported / n).read_text()
    assert s.gains_file == gf


def test_export_twice_differs_only_in_timestamp(
    results_dir: Path, exported: Path, tmp_path: Path
) -> None:
    export_from_results(results_dir, "stabc", tmp_path / "b", pick="trial:0")
    a = json.loads((exported / "gains.json").read_text())
    b = json.loads((tmp_path / "b" / "gains.json").read_text())
    for d in (a, b):
        del d["provenance"]["created_utc"], d["sha256"]
    assert a == b


def test_canonical_form_ignores_layout(exported: Path, tmp_path: Path) -> None:
    data = json.loads((exported / "gains.json").read_text())
    p = tmp_path / "compact.json"
    p.write_text(json.dumps(dict(reversed(list(data.items()))), separators=(",", ":")))
    assert load_gains_file(p).sha256 == data["sha256"]
    body = {k: v for k, v in data.items() if k != "sha256"}
    assert canonical_json(body) == load_gains_file(p).canonical_bytes()


def _tampered(exported: Path, edit: Any) -> str:
    data = json.loads((exported / "gains.json").read_text())
    edit(data)
    return json.dumps(data, indent=2)


def _set(path: list[str], value: Any) -> Any:
    def edit(d: dict[str, Any]) -> None:
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value

    return edit


def _delete(path: list[str]) -> Any:
    def edit(d: dict[str, Any]) -> None:
        for k in path[:-1]:
            d = d[k]
        del d[path[-1]]

    return edit


REJECTIONS = [
    ("tampered value", _set(["gains", "c"], 201.0), r"sha256: checksum mismatch"),
    ("removed field", _delete(["provenance", "seed"]), r"provenance\.seed: required key"),
    ("removed gain", _delete(["gains", "eta3"]), r"gains\.eta3: required key is missing"),
    ("extra field", _set(["plant", "mass"], 1.0), r"plant\.mass: unknown key"),
    ("NaN", _set(["gains", "eta2"], math.nan), r"gains\.eta2: Input should be a finite number"),
    ("infinity", _set(["plant", "beta"], math.inf), r"plant\.beta: Input should be a finite"),
    ("out of range", _set(["gains", "k1"], -5.0), r"gains\.k1: Input should be greater than 0"),
    ("schema version", _set(["schema_version"], 1), r"unsupported schema version 1"),
    ("float schema version", _set(["schema_version"], 2.0), r"unsupported schema version 2\.0 "),
    ("unknown option", _set(["options", "cross_term"], "x"), r"options\.cross_term: must be one"),
    ("derived eps", _set(["gains", "eps"], 0.3), r"gains\.eps: derived value"),
]  # fmt: skip


@pytest.mark.parametrize(("what", "edit", "message"), REJECTIONS, ids=[r[0] for r in REJECTIONS])
def test_rejections_have_their_own_message(
    exported: Path, what: str, edit: Any, message: str
) -> None:
    with pytest.raises(GainsFileError, match=message):
        parse_gains_file(_tampered(exported, edit), "g.json")


def test_rejection_messages_are_distinct(exported: Path) -> None:
    msgs = set()
    for _, edit, _ in REJECTIONS:
        with pytest.raises(GainsFileError) as err:
            parse_gains_file(_tampered(exported, edit))
        msgs.add(str(err.value))
    assert len(msgs) == len(REJECTIONS)


def test_rejected_file_writes_nothing(exported: Path, tmp_path: Path, capsys: Any) -> None:
    src = tmp_path / "src"
    src.mkdir()
    (src / "scenarios.parquet").write_bytes((exported / "scenarios.parquet").read_bytes())
    for i, (_, edit, _) in enumerate(REJECTIONS):
        (src / "gains.json").write_text(_tampered(exported, edit))
        out = tmp_path / f"out{i}"
        rc = main(
            [
                "export",
                "--gains",
                str(src / "gains.json"),
                "--controller",
                "stabc",
                "--out",
                str(out),
            ]
        )
        assert rc == 2
        assert "error:" in capsys.readouterr().err
        assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src"]  # no temporary leftovers


def test_existing_output_needs_force(exported: Path, tmp_path: Path) -> None:
    out = tmp_path / "x"
    export_from_gains(exported / "gains.json", "stabc", out)
    before = (out / "gains.json").read_bytes()
    with pytest.raises(ExportError, match="already exists"):
        export_from_gains(exported / "gains.json", "stabc", out)
    export_from_gains(exported / "gains.json", "stabc", out, force=True)  # an export: replaced
    assert sorted(p.name for p in out.iterdir()) == sorted(EXPORT_FILES)
    assert (out / "gains.json").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x"]


def test_force_never_replaces_a_directory_with_other_files(exported: Path, tmp_path: Path) -> None:
    out = tmp_path / "docs"
    out.mkdir()
    (out / "keep.txt").write_text("old")
    with pytest.raises(ExportError, match="not an ehstune export"):
        export_from_gains(exported / "gains.json", "stabc", out, force=True)
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    assert (out / "keep.txt").read_text() == "old"


def test_flat_gains_without_study(tmp_path: Path) -> None:
    flat = tmp_path / "g.json"
    flat.write_text(json.dumps(TRIAL_GAINS["bsmc"][1]))
    small = parse_study({**SMALL, "study": {"name": "ctx"}})
    s = export_from_gains(flat, "bsmc", tmp_path / "e", study=small)
    gf = s.gains_file
    assert gf.provenance.study == "ctx"
    assert gf.provenance.trial is None and gf.provenance.controller_study is None
    assert gf.evaluation.n_scenarios == 2
    assert set(gf.objectives.values) == set(METRIC_NAMES)
    assert gf.stability.margins is not None and set(gf.stability.margins) == {"outer", "bsmc_inner"}
    assert list(gf.gains) == list(get("bsmc").gain_names)
    with pytest.raises(Exception, match="holds bsmc gains"):
        export_from_gains(tmp_path / "e" / "gains.json", "stabc", tmp_path / "f")
