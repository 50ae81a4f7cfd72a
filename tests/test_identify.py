"""``ehstune identify`` and ``excite`` (SPEC §12): logs, estimates, intervals, outputs."""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ehstune.identify.identification import IdentifyOptions, identify
from ehstune.identify.logs import LogError, RigLog, read_log
from ehstune.identify.model import PlantModel
from ehstune.identify.simlogs import simulate_log
from ehstune.identify.study_out import identified_toml
from ehstune.identify.tomlwrite import dumps
from ehstune.study import load_study, parse_study

ROOT = Path(__file__).resolve().parents[1]

STUDY = """
[study]
name = "rig"
seed = 3
trials = 2
population = 2
controllers = ["stabc"]

[simulation]
duration = 0.5
sample_time = 1e-4
t_skip = 0.05

[sensors]
encoder_resolution = 4.848e-5
pressure_noise = 1e5

[uncertainty]
scenarios = 2
leakage_scale = [0.0, 2.0]
friction = [0.0, 50.0]
delta_f = [-0.2, 0.2]
"""

#: The plant the logs come from (differs from the paper's: β −20 %, kt +11 %, B +38 %).
TRUTH = {"beta": 1.0e9, "kt": 2.4e-8, "B": 55.0, "friction": 30.0, "leakage_scale": 1.5}


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "ehstune", *args], cwd=cwd, capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip


def _as_log(df: pd.DataFrame, ts: float = 1e-4) -> RigLog:
    return RigLog(
        "sim", df.t.to_numpy(), df.u.to_numpy(), df.theta.to_numpy(), None,
        df.p1.to_numpy(), df.p2.to_numpy(), ts,
    )  # fmt: skip


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A study file, two simulated logs (estimation, validation) and an identify run."""
    d = tmp_path_factory.mktemp("rig")
    (d / "rig.toml").write_text(STUDY)
    st = load_study(d / "rig.toml")
    simulate_log(st, TRUTH, seed=0).to_csv(d / "run0.csv", index=False, float_format="%.17g")
    simulate_log(st, TRUTH, seed=1).to_parquet(d / "run1.parquet", index=False)
    res = _cli(
        "identify", "rig.toml", "run0.csv", "--validate", "run1.parquet", "--out", "id", cwd=d
    )
    assert res.returncode == 0, res.stderr
    return d


def test_identify_writes_the_spec_files(rig: Path) -> None:
    out = rig / "id"
    names = {p.name for p in out.iterdir()}
    assert {
        "identification.json",
        "identified.toml",
        "identification.html",
        "identification.md",
    } <= names
    rec = json.loads((out / "identification.json").read_text())
    assert list(rec)[:4] == ["parameters", "fit_percent", "logs", "validation"]
    assert set(rec["parameters"]) == set(TRUTH)  # valve_order 0: no valve parameters
    for n, e in rec["parameters"].items():
        assert set(e) >= {"estimate", "ci95", "unit"}
        lo, hi = e["ci95"]
        assert lo < e["estimate"] < hi
        # 0.5 s of a 10 kHz log pins each parameter to well under 1 %
        assert e["estimate"] == pytest.approx(TRUTH[n], rel=0.01), n
        assert (hi - lo) / e["estimate"] < 0.05, n
    assert rec["fit_on"] == "validation logs"
    assert rec["validation"][0]["file"].endswith("run1.parquet")
    assert rec["fit_percent"]["theta"] > 99.0
    assert 60.0 < rec["fit_percent"]["p1"] < 100.0  # bounded by the 1 bar noise
    c = np.array(rec["correlation"]["matrix"])
    assert np.allclose(np.diag(c), 1.0) and np.allclose(c, c.T)
    md = (out / "identification.md").read_text()
    assert "95 % interval" in md and "leakage_scale" in md and "Correlations" in md
    html = (out / "identification.html").read_text()
    assert html.count("data:image/png;base64,") == 1  # one validation log, one figure


def test_identified_toml_loads_and_carries_the_estimates(rig: Path) -> None:
    rec = json.loads((rig / "id" / "identification.json").read_text())
    st = load_study(rig / "id" / "identified.toml")
    p = rec["parameters"]
    assert st.name == "rig-identified"
    assert st.plant.beta == p["beta"]["estimate"] and st.plant.kt == p["kt"]["estimate"]
    for n in ("friction", "leakage_scale"):  # the rule: estimate ± 2 × the 95 % half-width
        lo, hi = p[n]["ci95"]
        e = p[n]["estimate"]
        assert getattr(st.uncertainty, n) == pytest.approx([e - (hi - lo), e + (hi - lo)])
    lo, hi = p["B"]["ci95"]
    assert st.uncertainty.relative["B"] == pytest.approx((hi - lo) / p["B"]["estimate"])
    assert "Identified from rig logs run0.csv" in st.study.description
    assert st.uncertainty.fixed == [] and st.sensors == load_study(rig / "rig.toml").sensors


def test_identified_study_is_taken_by_tune_and_limit(rig: Path) -> None:
    res = _cli(
        "tune", "id/identified.toml", "--results", "res", "--quiet", "--trials", "2", cwd=rig
    )
    assert res.returncode == 0, res.stderr
    assert (rig / "res" / "rig-identified" / "trials.parquet").exists()
    res = _cli(
        "limit", "id/identified.toml", "--t-end", "0.1", "--results", "res", "--json", cwd=rig
    )
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["rms_error_deg"] >= 0.0


def test_identified_toml_round_trips(rig: Path) -> None:
    """The TOML writer reads back as the same study, for every committed study file."""
    for f in sorted((ROOT / "studies").glob("*.toml")):
        st = load_study(f)
        again = parse_study(read_toml_text(dumps(st.model_dump(mode="json", by_alias=True))))
        assert again.model_dump() == st.model_dump(), f.name
    st = load_study(rig / "rig.toml")
    res = identify(st, [read_log(rig / "run0.csv")], options=IdentifyOptions(max_iter=3))
    text, study = identified_toml(res)
    assert parse_study(read_toml_text(text)).model_dump() == study.model_dump()


def read_toml_text(text: str) -> dict[str, object]:
    import tomllib

    return tomllib.loads(text)


def _write(tmp: Path, name: str, df: pd.DataFrame) -> Path:
    p = tmp / name
    df.to_csv(p, index=False)
    return p


def _good(n: int = 3000, ts: float = 1e-4) -> pd.DataFrame:
    t = np.arange(n) * ts
    return pd.DataFrame({"t": t, "u": np.sin(t), "theta": 0.1 * np.sin(t), "p1": 5e6, "p2": 5e6})


@pytest.mark.parametrize(
    ("case", "column", "words"),
    [
        ("missing_u", "u", "required column is missing"),
        ("nan", "theta", "not finite"),
        ("nonuniform", "t", "not uniformly sampled"),
        ("decreasing", "t", "does not increase"),
        ("short", "t", "at least 0.2 s"),
        ("degrees", "theta", "degrees?"),
        ("bar", "p1", "bar or MPa?"),
        ("other_ts", "t", "differs from the study's"),
        ("text", "u", "not a number"),
    ],
)
def test_bad_logs_are_one_line_errors(tmp_path: Path, case: str, column: str, words: str) -> None:
    df = _good()
    if case == "missing_u":
        df = df.drop(columns="u")
    elif case == "nan":
        df.loc[17, "theta"] = math.nan
    elif case == "nonuniform":
        df.loc[100:, "t"] += 5e-5
    elif case == "decreasing":
        df.loc[200, "t"] = df.loc[198, "t"]
    elif case == "short":
        df = df.iloc[:1000]
    elif case == "degrees":
        df["theta"] = np.degrees(df["theta"]) * 10.0
    elif case == "bar":
        df["p1"] = 50.0
    elif case == "other_ts":
        df["t"] *= 2.0
    elif case == "text":
        df["u"] = df["u"].astype(object)
        df.loc[5, "u"] = "x"
    p = _write(tmp_path, f"{case}.csv", df)
    with pytest.raises(LogError) as err:
        read_log(p, 1e-4, theta_limit=0.86, supply_pressure=1e7)
    msg = str(err.value)
    assert msg.startswith(f"{p}: {column}: ") and words in msg and "\n" not in msg
    (tmp_path / "rig.toml").write_text(STUDY)
    res = _cli("identify", "rig.toml", p.name, "--out", "out", cwd=tmp_path)
    assert res.returncode == 2 and res.stderr.count("\n") == 1, res.stderr
    assert f"{p.name}: {column}: " in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "out").exists()


def test_unexcited_parameters_are_held_not_estimated(rig: Path) -> None:
    """A log in which the valve stays shut (u = 0, the actuator at rest where the leakage
    vanishes) says nothing of the flow gain: kt is reported as not identifiable and kept at
    the study's value instead of an estimate of noise."""
    st = load_study(rig / "rig.toml")
    n = 3000
    model = PlantModel.of(st.plant, 1e-4)
    p0 = -st.plant.c3 / st.plant.c2  # Q_LI = 0 with P1 = P2 = p0
    x0 = np.array([[0.0, 0.0, p0, p0, 0.0, 0.0]])
    vals = {**TRUTH, "valve_bandwidth": 150.0, "valve_damping": 0.7}
    y = model.simulate(vals, np.zeros(n), np.array([0, n]), x0)
    assert np.ptp(y, axis=0).max() == 0.0
    rng = np.random.default_rng(0)
    log = RigLog(
        "still", np.arange(n) * 1e-4, np.zeros(n), y[:, 0] + 1e-5 * rng.standard_normal(n), None,
        y[:, 2] + 1e5 * rng.standard_normal(n), y[:, 3] + 1e5 * rng.standard_normal(n), 1e-4,
    )  # fmt: skip
    res = identify(st, [log])
    assert res.held["kt"].startswith("not identifiable")
    assert res.values["kt"] == st.plant.kt and "kt" not in res.intervals.names
    assert any("kt is not identifiable" in w for w in res.warnings)
    assert any("θ fit" in w for w in res.warnings)  # nothing moves: no θ fit to speak of


def test_estimate_names_are_checked(rig: Path) -> None:
    res = _cli(
        "identify", "rig.toml", "run0.csv", "--estimate", "valve_bandwidth", "--out", "x", cwd=rig
    )
    assert res.returncode == 2 and "valve_order = 0" in res.stderr, res.stderr
    res = _cli("identify", "rig.toml", "run0.csv", "--estimate", "mass", "--out", "x", cwd=rig)
    assert res.returncode == 2 and "unknown parameter 'mass'" in res.stderr
    assert not (rig / "x").exists()


def test_excite_writes_a_checked_experiment(rig: Path) -> None:
    res = _cli(
        "excite", "rig.toml", "--kind", "prbs", "--duration", "0.4", "--out", "ex.csv", cwd=rig
    )
    assert res.returncode == 0, res.stderr
    df = pd.read_csv(rig / "ex.csv")
    assert list(df.columns) == ["t", "theta_ref", "omega_ref", "u_dither"]
    assert len(df) == 4001 and df.t.iloc[-1] == pytest.approx(0.4)
    assert np.abs(df.u_dither).max() == pytest.approx(1.0)  # 10 % of u_max, binary
    assert set(np.round(np.abs(df.u_dither), 9)) == {1.0}
    st = load_study(rig / "rig.toml")
    assert np.abs(df.theta_ref).max() < 0.5 * st.plant.theta_limit
    assert "max_theta_share_of_stroke" in res.stdout


def _check_coverage(
    study: str, truth: dict[str, float], seeds: int = 40, duration: float | None = None
) -> None:
    """``seeds`` noise seeds of a closed-loop log of ``study``'s actuator with the plant
    ``truth``: each parameter's 95 % interval covers the truth in 85–100 % of the seeds, and
    the mean estimate is within 3 standard errors of the truth (no bias beyond the scatter)."""
    st = parse_study(read_toml_text(study))
    est, hit = [], []
    for seed in range(seeds):
        g = _as_log(simulate_log(st, truth, seed=seed, duration=duration))
        iv = identify(st, [g]).intervals  # fit on the same log: no second solve
        est.append(iv.estimate)
        hit.append([lo <= truth[n] <= hi for n, (lo, hi) in zip(iv.names, iv.ci95, strict=True)])
    e, h = np.array(est), np.array(hit)
    assert iv.names == tuple(truth)
    for j, n in enumerate(iv.names):
        assert 0.85 <= h[:, j].mean() <= 1.0, (n, h[:, j].mean())
        se = e[:, j].std(ddof=1) / math.sqrt(len(e))
        assert abs(e[:, j].mean() - truth[n]) < 3.0 * se, (n, (e[:, j].mean() - truth[n]) / se)


@pytest.mark.slow
def test_intervals_cover_the_truth() -> None:
    """40 noise seeds of a 0.5 s closed-loop log (encoder quantisation, 1 bar pressure noise),
    ideal valve (valve_order 0): coverage and bias as in :func:`_check_coverage`.
    Measured: coverage β 0.925, kt 0.925, B 0.90, F_c 0.90, κ_L 0.925, each mean within
    0.7 standard errors of the truth (~30 s CPU with the simulations)."""
    _check_coverage(STUDY, TRUTH)


#: The study of the coverage test with a second-order valve (SPEC §10) whose bandwidth and
#: damping start at 200 Hz and 0.7, and the plant: a 180 Hz valve with ζ = 0.55.
VALVE_STUDY = STUDY.replace("[sensors]", "[plant]\nvalve_order = 2\n\n[sensors]").replace(
    "delta_f = [-0.2, 0.2]", "delta_f = [-0.2, 0.2]\nvalve_bandwidth = 200.0\nvalve_damping = 0.7"
)
VALVE_TRUTH = {**TRUTH, "valve_bandwidth": 180.0, "valve_damping": 0.55}


@pytest.mark.slow
def test_intervals_cover_the_truth_with_a_second_order_valve() -> None:
    """The coverage test with a second-order valve, every parameter estimated (the valve's
    bandwidth and damping too), on 0.3 s logs to keep it cheap. Measured: coverage β 0.925,
    kt 0.90, B 1.00, F_c 0.975, κ_L 0.925, valve_bandwidth 0.975, valve_damping 0.95, each
    mean within 1.3 standard errors of the truth (~20 s CPU with the simulations)."""
    _check_coverage(VALVE_STUDY, VALVE_TRUTH, duration=0.3)


@pytest.mark.skipif(shutil.which("chromium") is None, reason="needs headless chromium")
def test_identification_html_renders_in_chromium(rig: Path, tmp_path: Path) -> None:
    """The page loads without script errors and its figure decodes (CHECK_JS marks both)."""
    r = subprocess.run(
        [
            str(shutil.which("chromium")), "--headless", "--no-sandbox", "--disable-gpu",
            f"--user-data-dir={tmp_path / 'profile'}", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--no-first-run",
            "--virtual-time-budget=5000", "--dump-dom",
            (rig / "id" / "identification.html").as_uri(),
        ],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    body = re.search(r"<body([^>]*)>", r.stdout)
    assert body, r.stdout[:500]
    attrs = body.group(1)
    assert 'data-images="1"' in attrs and 'data-images-ok="true"' in attrs, attrs
    assert 'data-errors="0"' in attrs, attrs
    assert "Parameters" in r.stdout and "Correlations of the estimates" in r.stdout


def test_rig_example_logs_give_back_their_plant() -> None:
    """The committed example's simulated logs (valve_order 1) identify the plant they were
    made from (studies/rig_example/make_logs.py), the valve's bandwidth included."""
    d = ROOT / "studies" / "rig_example"
    st = load_study(d / "rig.toml")
    ts, lim, ps = st.simulation.sample_time, st.plant.theta_limit, st.plant.Ps
    logs = [read_log(d / "logs" / "run1.parquet", ts, lim, ps)]
    res = identify(st, logs, [read_log(d / "logs" / "run3.parquet", ts, lim, ps)])
    truth = {"beta": 0.9e9, "kt": 2.5e-8, "B": 60.0, "friction": 35.0, "leakage_scale": 1.4,
             "valve_bandwidth": 120.0}  # fmt: skip
    assert res.intervals.names == tuple(truth) and not res.held
    for n, (lo, hi) in zip(res.intervals.names, res.intervals.ci95, strict=True):
        assert res.values[n] == pytest.approx(truth[n], rel=0.01), n
        assert hi - lo < 0.05 * truth[n], n
    assert res.fit_percent()["theta"] > 99.0
