"""The C test harness feeds the exported law what the rig's sensors deliver (issue 12, item 3).

``verify`` replays the simulator's TRUE plant signals through the sensor models and delay line
of SPEC §10, computed in C by the harness (a port of the kernel's arithmetic, noise included)
and in Python by the kernel's own steps; both must give the recorded measurements, commands
and acting (delayed) commands, and a wrong rig model must be caught.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

from ehstune.cli import main
from ehstune.deploy.exportdir import load_scenarios
from ehstune.deploy.gainsfile import GainsFile, load_gains_file
from ehstune.deploy.native import BuildError, NativeController
from ehstune.deploy.rig import RIG_OUTPUTS, RigModel
from ehstune.deploy.runtime import Controller
from ehstune.deploy.verify import compare_replay, rig_inputs, verify_export
from ehstune.sim.closedloop import record_closed_loop, record_columns
from ehstune.sim.kernel import R_U
from ehstune.sim.noise import normal_block
from ehstune.sim.sensors import Sensors, speed_filter_alpha

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed")

GAINS = {"c": 200.0, "k1": 200.0, "eta1": 80.0, "eta2": 2e5, "eta3": 2e7, "lambda": 1.5}
BASE = """
[study]
name = "rig"
seed = 3
[simulation]
duration = 0.3
t_skip = 0.1
[uncertainty]
scenarios = 2
"""
#: Encoder, speed by difference, θ and pressure noise, delay 1: every sensor effect on.
ALL_ON = (
    BASE
    + """[sensors]
encoder_resolution = 4.848e-5
speed = "difference"
speed_filter_hz = 800.0
theta_noise = 1e-5
pressure_noise = 1e5
delay_samples = 1
"""
)
DELAY_ONLY = BASE + "[sensors]\ndelay_samples = 1\n"
N = 3000  # samples replayed (the whole 0.3 s grid)


def _export(tmp: Path, toml: str) -> Path:
    (tmp / "study.toml").write_text(toml)
    (tmp / "g.json").write_text(json.dumps(GAINS))
    out = tmp / "export"
    args = ["export", "--gains", str(tmp / "g.json"), "--controller", "stabc"]
    assert main([*args, "--study", str(tmp / "study.toml"), "--out", str(out)]) == 0
    return out


class Replay(NamedTuple):
    gf: GainsFile
    trace: np.ndarray  # the simulator's recorded closed loop of scenario 0
    rig: RigModel
    native: NativeController
    native_src: Path  # the export directory the library was built from


@pytest.fixture(scope="module")
def all_on(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _export(tmp_path_factory.mktemp("rig_all"), ALL_ON)


@pytest.fixture(scope="module")
def replay(all_on: Path, tmp_path_factory: pytest.TempPathFactory) -> Replay:
    gf = load_gains_file(all_on)
    scen = load_scenarios(all_on / "scenarios.parquet", gf.provenance.seed)
    ev = gf.evaluation
    trace, diverged = record_closed_loop(
        gf.plant, gf.law_gains(), scen, 0, ev.simulation, ev.reference, N,
        ev.sensor_model(), ev.cutoff_hz(),
    )  # fmt: skip
    assert not diverged and trace.shape[0] == N
    native = NativeController(all_on, "stabc", tmp_path_factory.mktemp("rig_build"))
    return Replay(gf, trace, RigModel.of_scenario(gf, scen, 0), native, all_on)


def _numbers(detail: str) -> list[float]:
    """The differences a replay check reports (``name value`` pairs after the colon)."""
    body = detail.split("max |Δ|/max(1,|·|) ")[1].split(" (tol")[0]
    return [float(part.rsplit(" ", 1)[1]) for part in body.split(", ")]


@pytest.mark.slow
def test_verify_passes_bit_for_bit_with_every_sensor_effect(all_on: Path) -> None:
    report = verify_export(all_on, N)
    st = {c.name: c for c in report.checks}
    assert report.ok and {c.status for c in report.checks} == {"PASS"}
    for name in ("C code", "Python runtime"):
        d = st[name].detail
        assert "encoder 4.848e-05 rad" in d and "speed by difference (800 Hz)" in d
        assert "noise on θ/P" in d and "delay 1" in d
        nums = _numbers(d)  # u, u_cmd, v, acting u, measured
        assert len(nums) == 5 and nums == [0.0] * 5  # bit for bit, not merely within 1e-9


@pytest.mark.slow
def test_verify_passes_with_the_delay_alone(tmp_path: Path) -> None:
    out = _export(tmp_path, DELAY_ONLY)
    report = verify_export(out, N)
    assert report.ok and {c.status for c in report.checks} == {"PASS"}
    # exact speed: the wrapper has no speed estimator, and the harness refuses to invent one
    assert "ehs_speed" not in (out / "ehs_controller.h").read_text()
    native = NativeController(out, "stabc", tmp_path / "build")
    assert native.speed_constants() is None
    gf = load_gains_file(out)
    diff = RigModel(Sensors(speed="difference"), 0, 0, gf.sample_time)
    with pytest.raises(BuildError, match="no speed estimator"):
        native.run_rig(np.zeros((3, 8)), diff)
    c_line = next(c.detail for c in report.checks if c.name == "C code")
    assert "exact sensors" not in c_line and "delay 1:" in c_line
    assert _numbers(c_line) == [0.0] * 5
    # the delay is exercised: the acting command is the law's, one sample late
    scen = load_scenarios(out / "scenarios.parquet", gf.provenance.seed)
    ev = gf.evaluation
    tr, _ = record_closed_loop(gf.plant, gf.law_gains(), scen, 0, ev.simulation, ev.reference, N)
    u, ua = tr[:, R_U], tr[:, record_columns("stabc").index("u_act")]
    assert ua[0] == 0.0 and np.array_equal(ua[1:], u[:-1]) and np.any(ua != u)


def test_replays_match_the_recording(replay: Replay) -> None:
    gf, tr, rig, native, _ = replay
    truth = rig_inputs(tr, "stabc")
    c_out = native.run_rig(truth, rig)
    py_out = Controller(gf).run_rig(truth, rig)
    assert c_out.shape == py_out.shape == (N, 4 + 1 + len(RIG_OUTPUTS))
    assert np.array_equal(c_out, py_out)
    for out in (c_out, py_out):
        assert compare_replay("C", tr, out, "x", "stabc").status == "PASS"
    # the sensors are really in the loop: measured θ differs from the true θ
    assert np.any(c_out[:, 6] != truth[:, 0]) and np.any(c_out[:, 8] != truth[:, 2])


@pytest.mark.parametrize(
    "wrong",
    ["delay + 1", "delay - 1", "encoder / 2", "speed exact", "other noise key", "no sensors"],
)
def test_a_wrong_rig_model_is_detected(replay: Replay, wrong: str) -> None:
    gf, tr, rig, native, _ = replay
    s = rig.sensors
    bad = {
        "delay + 1": rig._replace(delay=rig.delay + 1),
        "delay - 1": rig._replace(delay=rig.delay - 1),
        "encoder / 2": rig._replace(
            sensors=s.model_copy(update={"encoder_resolution": s.encoder_resolution / 2})
        ),
        "speed exact": rig._replace(sensors=s.model_copy(update={"speed": "exact"})),
        "other noise key": rig._replace(key=rig.key ^ 1),
        "no sensors": rig._replace(sensors=Sensors(), delay=rig.delay),
    }[wrong]
    truth = rig_inputs(tr, "stabc")
    assert compare_replay("C code", tr, native.run_rig(truth, rig), "x", "stabc").status == "PASS"
    for out in (native.run_rig(truth, bad), Controller(gf).run_rig(truth, bad)):
        assert compare_replay("C code", tr, out, "x", "stabc").status == "FAIL"


@pytest.mark.parametrize("key", [0, 1, 2**63 + 12345, 2**64 - 1])
def test_c_noise_is_the_kernels_bit_for_bit(replay: Replay, key: int) -> None:
    n, start = 100_000, 7  # an odd start: the second of a Box-Muller pair first
    c = replay.native.normals(key, start, n)
    py = normal_block(np.uint64(key), start, n)
    assert np.array_equal(c, py)
    assert abs(c.mean()) < 3 / math.sqrt(n) and abs(c.std() - 1.0) < 3 / math.sqrt(2 * n)


@pytest.mark.parametrize(
    "sensors",
    [
        Sensors(encoder_resolution=1e-4, omega_noise=0.3),  # ω noise: only with speed exact
        Sensors(speed="difference", speed_filter_hz=300.0, theta_noise=2e-5, omega_noise=0.3),
        Sensors(pressure_noise=5e4),
        Sensors(encoder_resolution=0.0625, speed="difference"),  # halves on the grid
    ],
)
def test_c_sensor_models_equal_the_kernels_on_synthetic_signals(
    replay: Replay, sensors: Sensors
) -> None:
    gf, native = replay.gf, replay.native
    rng = np.random.default_rng(5)
    n = 600
    t = np.arange(n) * gf.sample_time
    mid = 0.5 * (gf.plant.Ps + gf.plant.Pr)
    truth = np.column_stack(
        [
            0.2 * np.sin(40 * t) + rng.choice([0.0, 0.03125, -0.09375], n),
            rng.normal(0.0, 2.0, n),
            mid + rng.normal(0.0, 1e5, n),
            mid + rng.normal(0.0, 1e5, n),
            0.2 * np.sin(40 * t), 8 * np.cos(40 * t),
            -320 * np.sin(40 * t), -12800 * np.cos(40 * t),
        ]
    )  # fmt: skip
    rig = RigModel(sensors, 2**40 + 17, 2, gf.sample_time)
    c_out, py_out = native.run_rig(truth, rig), Controller(gf).run_rig(truth, rig)
    assert np.array_equal(c_out[:, 5:], py_out[:, 5:])  # acting u and the measurements
    law_c, law_py = c_out[:, :5], py_out[:, :5]  # u, u_cmd, s1, s2, v
    assert np.max(np.abs(law_c - law_py) / np.maximum(1.0, np.abs(law_py))) <= 1e-9


def test_hand_computed_encoder_difference_speed_and_delay(replay: Replay) -> None:
    gf, native = replay.gf, replay.native
    ts, f = gf.sample_time, 500.0
    q = 0.0625
    theta = q * np.array([0.5, 1.2, 1.496, 1.5, -0.5, -2.4])
    thm = q * np.array([1.0, 1.0, 1.0, 2.0, -1.0, -2.0])  # halves away from zero
    a = speed_filter_alpha(f, ts)
    wm = np.zeros(6)
    for k in range(1, 6):
        wm[k] = wm[k - 1] + a * ((thm[k] - thm[k - 1]) / ts - wm[k - 1])
    mid = 0.5 * (gf.plant.Ps + gf.plant.Pr)
    truth = np.column_stack([theta, np.full(6, 9.0), np.full(6, mid), np.full(6, mid + 1e5)])
    truth = np.hstack([truth, np.zeros((6, 4))])
    rig = RigModel(Sensors(encoder_resolution=q, speed="difference", speed_filter_hz=f), 0, 2, ts)
    out = native.run_rig(truth, rig)
    assert np.array_equal(out[:, 6], thm)
    assert np.allclose(out[:, 7], wm, rtol=1e-15, atol=0.0) and out[3, 7] != 0.0
    assert np.array_equal(out[:, 8:10], truth[:, 2:4])  # no pressure noise: exact
    assert np.array_equal(out[:, 5], np.r_[0.0, 0.0, out[:4, 0]])  # delay 2: 0 before t_2


def test_the_speed_estimator_is_exported_with_the_simulators_filter(
    all_on: Path, replay: Replay
) -> None:
    """Speed by difference is rig firmware: the wrapper carries ehs_speed_init/_step with the
    study's α as a literal, and the harness (so verify) measures ω with it."""
    h = (all_on / "ehs_controller.h").read_text()
    assert "double ehs_speed_step(ehs_speed *est, double theta);" in h
    assert "#define EHS_SPEED_FILTER_HZ 800.0" in h
    alpha = speed_filter_alpha(800.0, replay.gf.sample_time)
    assert replay.native.speed_constants() == (alpha, 800.0)
    assert f"#define EHS_SPEED_ALPHA {alpha!r} " in h
    # nm still finds only libm imports and no writable data with the estimator compiled in
    assert replay.native.objects.ok


@pytest.mark.parametrize(
    ("bug", "old", "new"),
    [
        ("delay line off by one", "ua = d == 0 ? u : buf[d - 1];", "ua = d == 0 ? u : buf[d];"),
        ("noise mixer", "z = (z ^ (z >> 30))", "z = (z ^ (z >> 29))"),
        ("pressure draws swapped", "ehs_normal_pair(key, pair + 1u, &n2, &n3)",
         "ehs_normal_pair(key, pair + 1u, &n3, &n2)"),
    ],
)  # fmt: skip
def test_a_broken_c_harness_is_detected(
    replay: Replay,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    bug: str,
    old: str,
    new: str,
) -> None:
    """The check can fail: the same C harness with one deliberate mistake FAILs the replay."""
    import ehstune.deploy.native as native_mod

    good = native_mod.harness_source
    assert good("stabc").count(old) == 1, bug
    monkeypatch.setattr(native_mod, "harness_source", lambda c: good(c).replace(old, new))
    broken = NativeController(replay.native_src, "stabc", tmp_path)
    truth = rig_inputs(replay.trace, "stabc")
    out = broken.run_rig(truth, replay.rig)
    assert compare_replay("C code", replay.trace, out, "x", "stabc").status == "FAIL"


#: A second-order valve with spool stops and a rate limit (SPEC §10) and every sensor effect.
VALVE_LIMITS = ALL_ON.replace(
    "[sensors]",
    "[plant]\nvalve_order = 2\nspool_limit = 10.0\nvalve_rate_limit = 5000.0\n[sensors]",
)


@pytest.mark.slow
def test_verify_passes_with_spool_stops_and_rate_limit(tmp_path: Path) -> None:
    """The exported controller against the simulator whose plant has the valve's stops and
    rate limit: the export carries the limits in its evaluation plant, the re-simulated
    objectives match, and the C harness and the Python runtime reproduce the recorded loop
    bit for bit (the harness replays the simulator's true plant signals, limits included)."""
    out = _export(tmp_path, VALVE_LIMITS)
    gf = load_gains_file(out)
    assert gf.plant.valve_limits == (10.0, 5000.0)
    report = verify_export(out, N)
    st = {c.name: c for c in report.checks}
    assert report.ok and {c.status for c in report.checks} == {"PASS"}, report.to_text()
    for name in ("C code", "Python runtime"):
        assert _numbers(st[name].detail) == [0.0] * 5
