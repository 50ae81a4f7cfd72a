"""``ehstune simulate`` and ``ehstune bench`` end to end, as a user runs them (subprocess)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from ehstune.cli import main
from ehstune.controllers import get, make_gains
from ehstune.sim.metrics import METRIC_NAMES
from ehstune.sim.simulation import simulate_study
from ehstune.study import load_study

ROOT = Path(__file__).resolve().parents[1]
PAPER = str(ROOT / "studies" / "paper.toml")
SCENARIO_FIELDS = (
    "leakage_scale",
    "friction",
    "delta_f_before",
    "delta_f_after",
    "switch_time",
    "relative",
    "source",
)


def ehstune(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).with_name("ehstune")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-c", "from ehstune.cli import main; "
                                           "raise SystemExit(main())"]  # fmt: skip
    return subprocess.run(
        [*cmd, *args], cwd=cwd, capture_output=True, text=True, timeout=300, check=False
    )


def test_simulate_json_is_the_spec_object() -> None:
    r = ehstune("simulate", PAPER, "--controller", "stabc", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)  # stdout is exactly one JSON object
    # the SPEC §8 keys, then the metrics by phase (docs/results-format.md)
    assert list(out) == ["controller", "gains", "scenarios", "aggregate", "phases"]
    assert out["controller"] == "stabc"
    assert list(out["gains"]) == list(get("stabc").all_gain_names)
    assert out["gains"]["eps"] == pytest.approx(0.025)
    assert len(out["scenarios"]) == 1
    sc = out["scenarios"][0]
    assert list(sc) == [*SCENARIO_FIELDS, *METRIC_NAMES, "diverged"]
    assert (sc["friction"], sc["delta_f_before"], sc["delta_f_after"], sc["switch_time"]) == (
        50.0,
        0.5,
        -0.5,
        5.0,
    )
    assert sc["diverged"] is False
    assert list(out["aggregate"]) == list(METRIC_NAMES)
    # the paper's case by phase: +50 % Δf on [0.1, 5) s, −50 % on [5, 10) s
    ph = out["phases"]
    assert ph["names"] == ["df_before", "df_after"]
    before, after = ph["scenarios"][0]["df_before"], ph["scenarios"][0]["df_after"]
    assert (before["samples"], after["samples"]) == (49_000, 50_000)
    assert (before["t_start"], before["t_end"], after["t_end"]) == pytest.approx((0.1, 5.0, 10.0))
    n = 99_000
    rms2 = (before["samples"] * before["rms_error_deg"] ** 2
            + after["samples"] * after["rms_error_deg"] ** 2) / n  # fmt: skip
    assert math.sqrt(rms2) == pytest.approx(sc["rms_error_deg"], rel=1e-12)
    assert max(before["max_error_deg"], after["max_error_deg"]) == sc["max_error_deg"]
    assert ph["aggregate"]["df_after"] == {"scenarios": 1, **{m: after[m] for m in METRIC_NAMES}}
    # The numbers are those of the library call (SPEC §9: the paper's gains saturate).
    study = load_study(PAPER)
    given = {k: v for k, v in out["gains"].items() if k != "eps"}
    res = simulate_study(study, "stabc", make_gains("stabc", given))
    assert [sc[m] for m in METRIC_NAMES] == res.metrics[0].tolist()
    assert sc["saturation"] > 0.9 and sc["peak_command_V"] > 1e4


def test_simulate_table_and_plot(tmp_path: Path) -> None:
    png = tmp_path / "fig" / "paper.png"
    r = ehstune("simulate", PAPER, "--controller", "bsmc", "--plot", str(png))
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("controller bsmc")
    assert "rms_err°" in lines[1] and lines[2].split()[0] == "0"
    assert lines[3].split()[0] == "max"
    assert f"figure written to {png}" in r.stdout
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert width > 500 and height > 500


def test_gains_file_and_set(tmp_path: Path) -> None:
    gains = {"c": 150, "k1": 180.0, "eta1": 60.0, "eta2": 1e5, "eta3": 1e7, "lambda": 1.2}
    f = tmp_path / "g.json"
    f.write_text(json.dumps(gains))
    r = ehstune("simulate", PAPER, "--controller", "stabc", "--gains", str(f),
                "--set", "eta1=75", "--set", "lambda=1.5", "--json")  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    want = {**gains, "c": 150.0, "eta1": 75.0, "lambda": 1.5, "eps": 1e7 / (2 * 1e5)}
    assert out["gains"] == want
    # Moderate gains on the paper's case: no divergence, saturation in part of the +50 % Δf
    # phase only, and no tracking to 0.05° there (SPEC §9: the valve lacks the flow).
    sc = out["scenarios"][0]
    assert sc["diverged"] is False and 0.1 < sc["saturation"] < 0.5
    assert 0.05 < sc["rms_error_deg"] < 2.0


def test_diverged_metrics_are_null() -> None:
    # BSMC with η2 = 1e6 runs away to the stroke limit in the paper's +50 % Δf phase.
    r = ehstune("simulate", PAPER, "--controller", "bsmc", "--set", "eta2=1e6", "--json")
    assert r.returncode == 0, r.stderr
    assert "Infinity" not in r.stdout and "NaN" not in r.stdout
    out = json.loads(r.stdout)
    sc = out["scenarios"][0]
    assert sc["diverged"] is True
    assert all(sc[m] is None for m in METRIC_NAMES)
    assert all(v is None for v in out["aggregate"].values())


BAD_STUDIES = {
    "unknown-key": ('[study]\nname = "x"\n[simulation]\ndurations = 1.0\n',
                    "simulation.durations: unknown key"),
    "wrong-type": ('[study]\nname = "x"\n[simulation]\nsubsteps = "2"\n',
                   "simulation.substeps: Input should be a valid integer"),
    "out-of-range": ('[study]\nname = "x"\n[uncertainty]\nfriction = [0.0, -5.0]\n',
                     "uncertainty.friction: must be [low, high]"),
    "nested": ('[study]\nname = "x"\n[[uncertainty.fixed]]\ndelta_f_after = -2.0\n',
               "uncertainty.fixed[0].delta_f_after: Input should be greater than -1"),
    "no-name": ("[study]\nseed = 3\n", "study.name: required key is missing"),
    "bad-toml": ("[study\n", "invalid TOML"),
}  # fmt: skip


def _assert_one_line_error(code: int, stdout: str, stderr: str, fragment: str) -> None:
    assert code == 2
    assert stdout == ""
    err = stderr.strip()
    assert "\n" not in err and "Traceback" not in err, stderr
    assert err.startswith("ehstune simulate: error: ")
    assert fragment in err, err


def _run_in_process(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """The CLI's ``main`` in this process: the same code path as the console script, without
    the ~2 s interpreter start (an escaping exception would fail the test)."""
    code = main(args)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("case", list(BAD_STUDIES))
def test_bad_study_file(case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text, fragment = BAD_STUDIES[case]
    f = tmp_path / f"{case}.toml"
    f.write_text(text)
    args = ["simulate", str(f), "--controller", "stabc"]
    if case == "unknown-key":  # one case as a real subprocess
        r = ehstune(*args)
        code, out, err = r.returncode, r.stdout, r.stderr
    else:
        code, out, err = _run_in_process(args, capsys)
    _assert_one_line_error(code, out, err, f"{f}: {fragment}" if case != "bad-toml" else fragment)
    assert str(f) in err


def test_missing_study_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["simulate", str(tmp_path / "nope.toml"), "--controller", "bsmc"]
    _assert_one_line_error(*_run_in_process(args, capsys), "nope.toml: cannot read study file")


BAD_GAINS = {
    "eps-given": ('{"c": 1, "k1": 1, "eta1": 1, "eta2": 1, "eta3": 1, "lambda": 1, "eps": 0.5}',
                  (), "eps: eps is derived"),
    "not-a-number": ('{"c": "200"}', (), "c: must be a finite number"),
    "not-json": ('{"c": 200', (), "invalid JSON"),
    "missing-gain": ('{"c": 200}', (), "k1: Field required"),
    "negative": (None, ("--set", "eta2=-5"), "eta2: Input should be greater than 0"),
    "wrong-controller": (None, ("--set", "k2=3"), "k2: not a gain of stabc"),
    "malformed-set": (None, ("--set", "eta2"), "--set: expected NAME=VALUE"),
    "set-not-number": (None, ("--set", "eta2=big"), "not a number"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BAD_GAINS))
def test_bad_gains(case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text, extra, fragment = BAD_GAINS[case]
    args = ["simulate", PAPER, "--controller", "stabc", *extra]
    if text is not None:
        f = tmp_path / "gains.json"
        f.write_text(text)
        args += ["--gains", str(f)]
    if case == "eps-given":  # one case as a real subprocess
        r = ehstune(*args)
        _assert_one_line_error(r.returncode, r.stdout, r.stderr, fragment)
    else:
        _assert_one_line_error(*_run_in_process(args, capsys), fragment)


def test_bench_json_keys() -> None:
    r = ehstune("bench", "--scenarios", "16", "--duration", "0.2", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for k in ("scenario_steps_per_s", "scenarios", "steps", "threads", "compile_s"):
        assert k in out
    assert (out["scenarios"], out["steps"]) == (16, 2000)
    assert out["threads"] >= 1 and math.isfinite(out["scenario_steps_per_s"])
    assert out["scenario_steps_per_s"] > 1e5 and out["compile_s"] >= 0.0


def test_bench_short_and_invalid_durations(capsys: pytest.CaptureFixture[str]) -> None:
    # Shorter than the default metric window (t_skip 0.1 s) still benchmarks.
    assert main(["bench", "--scenarios", "4", "--duration", "0.05", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 500
    for args in (["--duration", "1e-5"], ["--scenarios", "0"], ["--duration", "-1"]):
        code, out, err = main(["bench", *args]), *capsys.readouterr()
        assert code == 2 and out == "" and err.startswith("ehstune bench: error: ")
        assert "\n" not in err.strip() and "Traceback" not in err


def test_a_closed_pipe_stops_quietly(monkeypatch: pytest.MonkeyPatch, capsys) -> None:  # type: ignore[no-untyped-def]
    """``ehstune simulate … | head``: the reader leaving ends the command with 141 (SIGPIPE)
    and no traceback."""

    class Closed:
        def write(self, text: str) -> int:
            raise BrokenPipeError(32, "Broken pipe")

        def flush(self) -> None:
            raise BrokenPipeError(32, "Broken pipe")

    quick = str(ROOT / "studies" / "quickstart.toml")
    monkeypatch.setattr(sys, "stdout", Closed())
    assert main(["simulate", quick, "--controller", "bsmc"]) == 141
    assert capsys.readouterr().err == ""
