"""``identify --resample`` (SPEC §12 and issue 22 item 8): a log sampled faster than the study
is decimated on request, anything else is a one-line error naming the file and ``t``."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ehstune.controllers import paper_gains
from ehstune.identify.identification import identify
from ehstune.identify.logs import LogError, RigLog, read_log
from ehstune.identify.model import PlantModel
from ehstune.identify.resample import resample
from ehstune.identify.simlogs import encoder, truth_study
from ehstune.sim.trace import study_trace
from ehstune.study import parse_study
from tests.test_identify import STUDY, TRUTH

Q = 10  # the fast log samples 10x faster than the study (100 kHz against 10 kHz)


def _fast_log(tmp: Path) -> tuple[Path, object]:
    """A 100 kHz log of a 10 kHz loop: the closed loop's command (held over each study
    sample) drives the true plant at 1e-5 s steps from the loop's initial state; the
    10" encoder and 1 bar pressure noise at every fast sample."""
    st = parse_study(tomllib.loads(STUDY.replace("duration = 0.5", "duration = 0.3")))
    s2 = truth_study(st, TRUTH, 0)
    f = study_trace(s2, paper_gains("stabc", s2.options("stabc")), s2.scenario_set(), 0).frame
    u = np.repeat(f.u.to_numpy(), Q)
    model = PlantModel.of(s2.plant, st.simulation.sample_time / Q)
    x0 = np.array([[f.theta[0], f.omega[0], f.p1[0], f.p2[0], 0.0, 0.0]])
    y = model.simulate({**TRUTH, "valve_bandwidth": 150.0, "valve_damping": 0.7}, u,
                       np.array([0, u.size]), x0)  # fmt: skip
    rng = np.random.default_rng(1)
    df = pd.DataFrame({
        "t": np.arange(u.size) * st.simulation.sample_time / Q, "u": u,
        "theta": encoder(y[:, 0], st.sensors, 1),
        "p1": y[:, 2] + 1e5 * rng.standard_normal(u.size),
        "p2": y[:, 3] + 1e5 * rng.standard_normal(u.size),
    })  # fmt: skip
    p = tmp / "fast.csv"
    df.to_csv(p, index=False, float_format="%.17g")
    return p, st


def test_a_fast_log_resampled_gives_back_its_plant(tmp_path: Path) -> None:
    p, st = _fast_log(tmp_path)
    with pytest.raises(LogError, match="pass --resample"):
        read_log(p, 1e-4)
    g = read_log(p, 1e-4, resample=True)
    assert g.ts == pytest.approx(1e-4) and g.n == 3000 and g.resampled_from == pytest.approx(1e-5)
    assert g.describe()["resampled_from_s"] == pytest.approx(1e-5)
    res = identify(st, [g])  # type: ignore[arg-type]
    assert not res.held
    for n, (lo, hi), e in zip(res.intervals.names, res.intervals.ci95, res.intervals.estimate,
                              strict=True):  # fmt: skip
        assert e == pytest.approx(TRUTH[n], rel=0.01), n
        assert lo <= TRUTH[n] <= hi, n


def _log(ts: float, n: int = 3000) -> RigLog:
    t = np.arange(n) * ts
    return RigLog("x.csv", t, np.sin(t), 0.1 * np.sin(t), None, None, None, ts)


def test_resampling_keeps_instants_and_averages_the_command() -> None:
    g = _log(2.5e-5, 4003)  # 4 fast samples per study sample; 3 left over
    r = resample(g, 1e-4)
    assert r.n == 1000 and r.ts == pytest.approx(1e-4)
    assert np.array_equal(r.theta, g.theta[:4000:4]) and np.array_equal(r.t, g.t[:4000:4])
    assert np.allclose(r.u, g.u[:4000].reshape(1000, 4).mean(axis=1))
    assert resample(_log(1e-4), 1e-4) is not None  # same rate: the log as it is


@pytest.mark.parametrize(
    ("ts", "words"),
    [(2e-4, "does not upsample"), (3e-5, "not an integer fraction")],
)
def test_resampling_refuses_what_it_would_invent(tmp_path: Path, ts: float, words: str) -> None:
    n = int(0.5 / ts)
    t = np.arange(n) * ts
    df = pd.DataFrame({"t": t, "u": np.sin(t), "theta": 0.1 * np.sin(t), "p1": 5e6, "p2": 5e6})
    p = tmp_path / "log.csv"
    df.to_csv(p, index=False)
    with pytest.raises(LogError) as err:
        read_log(p, 1e-4, resample=True)
    msg = str(err.value)
    assert msg.startswith(f"{p}: t: ") and words in msg and "\n" not in msg
    if ts < 1e-4:
        return  # the command line once (it costs seconds): the upsampling case
    (tmp_path / "rig.toml").write_text(STUDY)
    res = subprocess.run(
        [sys.executable, "-m", "ehstune", "identify", "rig.toml", "log.csv", "--resample",
         "--out", "out"], cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and words in res.stderr
    assert not (tmp_path / "out").exists()
