"""``ehstune simulate --trace/--plot --scenario`` and ``ehstune simulate RESULTS_DIR --trial``.

Tiny studies (0.2–0.3 s at Ts = 0.1 ms) run through the CLI's ``main`` in this process (the
console script's code path); one case runs as a subprocess.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from synthetic_results import MODERATE, make_results_dir

from ehstune.cli import main
from ehstune.controllers import make_gains
from ehstune.sim.closedloop import record_closed_loop, record_columns
from ehstune.sim.metrics import METRIC_NAMES
from ehstune.study import load_study
from ehstune.tune.recommended import trial_gains
from ehstune.tune.results import TRIALS_FILE, load_results, write_results

BASE = ["t", "theta", "theta_d", "omega", "p1", "p2", "u_cmd", "u", "x_v"]
BSMC = {"c": 100.0, "k1": 100.0, "eta1": 80.0, "eta2": 1e6}

TINY = """
[study]
name = "tiny"
seed = 4
controllers = ["bsmc", "stabc"]

[simulation]
duration = 0.2
t_skip = 0.05

[uncertainty]
scenarios = 2
paper_case = true
{extra}
"""

EFFECTS = """
[sensors]
encoder_resolution = 4.848e-5
theta_noise = 2e-5
pressure_noise = 1e5
delay_samples = 2
"""


def _study(tmp: Path, extra: str = "") -> Path:
    f = tmp / "tiny.toml"
    f.write_text(TINY.format(extra=extra))
    return f


def _gains_file(tmp: Path) -> Path:
    g = tmp / "g.json"
    g.write_text(json.dumps(BSMC))
    return g


def _run(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(args)
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(code: int, out: str, err: str, fragment: str) -> None:
    assert code == 2 and out == ""
    assert err.startswith("ehstune simulate: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err and fragment in err, err


def _recorded(study_path: Path, index: int) -> tuple[np.ndarray, dict[str, int]]:
    st = load_study(study_path)
    g = make_gains("bsmc", BSMC)
    raw, div = record_closed_loop(
        st.plant, g, st.scenario_set(), index, st.simulation, st.reference, sensors=st.sensors
    )
    assert not div
    return raw, {n: j for j, n in enumerate(record_columns("bsmc"))}


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_trace_is_every_recorder_sample(
    suffix: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    study = _study(tmp_path)
    out = tmp_path / "sub" / f"trace{suffix}"
    args = ["simulate", str(study), "--controller", "bsmc", "--gains", str(_gains_file(tmp_path))]
    code, text, err = _run([*args, "--json", "--trace", str(out), "--scenario", "1"], capsys)
    assert code == 0, err
    res = json.loads(text)  # --json: stdout stays one JSON object
    tr = pd.read_csv(out) if suffix == ".csv" else pd.read_parquet(out)
    assert list(tr.columns) == BASE
    assert len(tr) == 2000  # 0.2 s / 0.1 ms, every sample
    np.testing.assert_array_equal(tr["t"].to_numpy(), np.arange(2000) * 1e-4)
    raw, c = _recorded(study, 1)
    for name, src in (("theta", "theta_true"), ("theta_d", "theta_d"), ("omega", "omega_true"),
                      ("p1", "p1_true"), ("p2", "p2_true"), ("u_cmd", "u_cmd"),
                      ("u", "u_act"), ("x_v", "x_v")):  # fmt: skip
        np.testing.assert_array_equal(tr[name].to_numpy(), raw[:, c[src]], err_msg=name)
    # no sensor model: the true state the recorder adds is what the law read
    for name in ("theta", "omega", "p1", "p2"):
        np.testing.assert_array_equal(tr[name].to_numpy(), raw[:, c[name]], err_msg=name)
    # the trace gives the kernel's metrics of scenario 1 (window t ≥ t_skip = 0.05 s)
    e = (tr["theta"] - tr["theta_d"]).to_numpy()[500:]
    sc = res["scenarios"][1]
    assert math.degrees(math.sqrt(np.mean(e**2))) == pytest.approx(sc["rms_error_deg"], rel=1e-9)
    sat = np.mean(np.abs(tr["u_cmd"].to_numpy()[500:]) > 10.0)
    assert sat == pytest.approx(sc["saturation"], abs=1e-12)
    # scenario 0 (the first of the set: fixed entries, then the paper's case) is another run
    out0 = tmp_path / f"t0{suffix}"
    assert _run([*args, "--trace", str(out0)], capsys)[0] == 0
    tr0 = pd.read_csv(out0) if suffix == ".csv" else pd.read_parquet(out0)
    raw0, _ = _recorded(study, 0)
    np.testing.assert_array_equal(tr0["theta"].to_numpy(), raw0[:, c["theta_true"]])
    assert not np.array_equal(tr0["theta"].to_numpy(), tr["theta"].to_numpy())


def test_trace_with_sensors_and_delay(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    study = _study(tmp_path, EFFECTS)
    out = tmp_path / "fx.parquet"
    args = ["simulate", str(study), "--controller", "bsmc", "--gains", str(_gains_file(tmp_path))]
    code, text, err = _run([*args, "--trace", str(out), "--scenario", "2"], capsys)
    assert code == 0, err
    assert f"trace of scenario 2 written to {out}" in text
    assert "2000 samples x 14 columns" in text
    tr = pd.read_parquet(out)
    meas = ["theta_m", "omega_m", "p1_m", "p2_m"]
    assert list(tr.columns) == [*BASE[:8], "u_law", "x_v", *meas]
    raw, c = _recorded(study, 2)
    np.testing.assert_array_equal(tr["theta"].to_numpy(), raw[:, c["theta_true"]])
    np.testing.assert_array_equal(tr["theta_m"].to_numpy(), raw[:, c["theta"]])
    np.testing.assert_array_equal(tr["p1"].to_numpy(), raw[:, c["p1_true"]])
    np.testing.assert_array_equal(tr["u_law"].to_numpy(), raw[:, c["u"]])
    # the measured pressure is the true one plus N(0, σ_P²) noise, σ_P = 1e5 Pa (SPEC §10)
    noise = (tr["p1_m"] - tr["p1"]).to_numpy()
    assert abs(noise.mean()) < 4 * 1e5 / math.sqrt(noise.size)
    assert noise.std() == pytest.approx(1e5, rel=0.06)
    # θm: quantised to the encoder step, then noise σ_θ = 2e-5 rad (one step ≈ 4.8e-5 rad)
    d = (tr["theta_m"] - tr["theta"]).to_numpy()
    assert 1.5e-5 < d.std() < 3.5e-5
    # the acting command is the clipped law output two samples late, 0 before t_2
    u, ul = tr["u"].to_numpy(), tr["u_law"].to_numpy()
    assert u[0] == u[1] == 0.0
    np.testing.assert_array_equal(u[2:], ul[:-2])
    # the speed the law read is exact (speed = "exact", no ω noise)
    np.testing.assert_array_equal(tr["omega_m"].to_numpy(), tr["omega"].to_numpy())


def test_plot_draws_the_traced_scenario(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    study = _study(tmp_path)
    png = tmp_path / "f.png"
    code, text, err = _run(
        ["simulate", str(study), "--controller", "bsmc", "--plot", str(png), "--scenario", "1"],
        capsys,
    )
    assert code == 0, err
    assert f"figure written to {png}" in text
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_bad_trace_options_write_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    study = str(_study(tmp_path))
    base = ["simulate", study, "--controller", "bsmc"]
    cases = [
        (["--trace", str(tmp_path / "t.txt")], "--trace: unsupported trace format '.txt'"),
        (["--trace", str(tmp_path / "t")], "--trace: unsupported trace format 't'"),
        (["--trace", str(tmp_path / "t.csv"), "--scenario", "3"],
         "--scenario: 3 is not a scenario index of the set (0 to 2)"),
        (["--plot", str(tmp_path / "t.png"), "--scenario", "-1"], "--scenario: -1 is not"),
        (["--scenario", "1"], "--scenario: applies to --trace and --plot only"),
        (["--trial", "3"], "--trial: applies to a results directory only"),
    ]  # fmt: skip
    for extra, fragment in cases:
        _one_line_error(*_run([*base, *extra], capsys), fragment)
    _one_line_error(
        *_run(["simulate", study, "--trace", str(tmp_path / "t.csv")], capsys),
        "--controller: required with a study file",
    )
    assert list(tmp_path.iterdir()) == [Path(study)]  # no trace, figure or temporary file


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = {
        "study": {"name": "resim", "seed": 2, "controllers": ["stabc", "bsmc"]},
        "simulation": {"duration": 0.3},
        "uncertainty": {"scenarios": 2, "paper_case": True},
    }
    path, _ = make_results_dir(tmp_path_factory.mktemp("res") / "resim", cfg)
    return path


def test_trial_is_re_simulated_over_the_stored_scenarios(
    results: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, text, err = _run(
        ["simulate", str(results), "--controller", "bsmc", "--trial", "1", "--json"], capsys
    )
    assert code == 0, err
    out = json.loads(text)
    assert list(out) == ["controller", "gains", "scenarios", "aggregate", "phases"]
    assert out["controller"] == "bsmc"
    assert {k: out["gains"][k] for k in MODERATE["bsmc"][1]} == MODERATE["bsmc"][1]
    res = load_results(results)
    row = res.trials[(res.trials["controller"] == "bsmc") & (res.trials["trial"] == 1)].iloc[0]
    assert len(out["scenarios"]) == len(res.scenarios) == 3
    for m in METRIC_NAMES:  # the stored aggregate, re-simulated
        assert out["aggregate"][m] == pytest.approx(float(row[m]), rel=1e-12), m
    # the recommended trial (as the report picks it) and its table with the origin line
    code, text, err = _run(
        ["simulate", str(results), "--controller", "stabc", "--trial", "recommended"], capsys
    )
    assert code == 0, err
    n, gains = trial_gains(res, "stabc")
    first, second = text.splitlines()[:2]
    assert first == (
        f"{results}: stabc trial {n} (recommended), re-simulated over the 3 stored scenario(s)"
    )
    assert second.startswith("controller stabc  gains c=" + f"{gains.to_dict()['c']:.6g}")


def test_trial_trace_and_plot(
    results: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, png = tmp_path / "tr.csv", tmp_path / "tr.png"
    args = ["simulate", str(results), "--controller", "stabc", "--trial", "0", "--trace", str(out)]
    r = subprocess.run(
        [sys.executable, "-m", "ehstune", *args, "--plot", str(png), "--scenario", "2"],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    tr = pd.read_csv(out)
    assert list(tr.columns) == BASE and len(tr) == 3000
    res = load_results(results)
    g = make_gains("stabc", MODERATE["stabc"][0])
    st = res.study
    raw, _ = record_closed_loop(st.plant, g, res.scenarios, 2, st.simulation, st.reference)
    np.testing.assert_array_equal(
        tr["u_cmd"].to_numpy(), raw[:, record_columns("stabc").index("u_cmd")]
    )


def _with_trial_states(src: Path, dst: Path) -> Path:
    """A copy of ``src`` where bsmc trial 0 FAILed and bsmc trial 1 diverged."""
    res = load_results(src)
    df = res.trials.copy()
    b0 = (df["controller"] == "bsmc") & (df["trial"] == 0)
    b1 = (df["controller"] == "bsmc") & (df["trial"] == 1)
    df.loc[b0, ["state", "reason", "feasible"]] = ["FAIL", "worker crashed", False]
    df.loc[b1, ["diverged", "feasible", "reason"]] = [True, False, "diverged"]
    write_results(dst, res.study, df, res.scenarios, res.meta)
    assert (dst / TRIALS_FILE).is_file()
    return dst


def test_bad_trial_requests(
    results: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = _with_trial_states(results, tmp_path / "states")
    r = str(results)
    cases = [
        (["simulate", r], "--controller: study resim tuned stabc, bsmc: name one"),
        (["simulate", r, "--trial", "1"], "(trial numbers are counted per controller)"),
        (["simulate", r, "--controller", "bsmc", "--trial", "7"],
         "--trial: bsmc has no trial 7 (it has 0 to 1)"),
        (["simulate", r, "--controller", "pidf"], "'pidf' is not a controller of study resim"),
        (["simulate", r, "--controller", "bsmc", "--set", "c=3"],
         "--gains and --set apply to a study file"),
        (["simulate", r, "--controller", "bsmc", "--trace", str(tmp_path / "x.csv"),
          "--scenario", "3"], "--scenario: 3 is not a scenario index of the set (0 to 2)"),
        (["simulate", str(bad), "--controller", "bsmc", "--trial", "0"],
         "--trial: bsmc trial 0 is FAIL: worker crashed; nothing to re-simulate"),
        (["simulate", str(bad), "--controller", "bsmc", "--trial", "1"],
         "--trial: bsmc trial 1 diverged during tuning: diverged"),
        (["simulate", str(tmp_path / "nothing"), "--controller", "bsmc", "--trial", "1"],
         "cannot read study file"),
        (["simulate", str(tmp_path), "--controller", "bsmc"], "no study.json"),
    ]  # fmt: skip
    for args, fragment in cases:
        _one_line_error(*_run(args, capsys), fragment)
    assert not (tmp_path / "x.csv").exists()
