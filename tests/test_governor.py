"""The rate governor (issue 13): preview, shaping, learning, configuration."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numba as nb
import numpy as np
import pytest
from pydantic import ValidationError

from ehstune.sim.governor import (
    UNLIMITED,
    Governor,
    gov_init,
    gov_step,
    no_load_speed,
    sine_events,
)
from ehstune.sim.plant import PlantParams
from ehstune.sim.reference import reference_sine


@nb.njit(cache=False)
def _follow(amp, w, vmax, gain, ts, n, events, gp, use):  # type: ignore[no-untyped-def]
    """A sine tracked by a rate-limited follower θ̇ = clip(K·(θr − θ) + θ̇r, ±vmax); RMS
    errors against θd of θ and of θr after the first period, and the final governor state."""
    th = 0.0
    om = 0.0
    gs = gov_init(gp)
    se = 0.0
    se_r = 0.0
    cnt = 0
    for k in range(n):
        t = k * ts
        rd = reference_sine(t, amp, w)
        r = rd
        if use:
            r, gs = gov_step(t, rd, th, om, events, gs, gp)
        v = min(max(gain * (r[0] - th) + r[1], -vmax), vmax)
        if t >= 2.0 * math.pi / w:
            se += (th - rd[0]) ** 2
            se_r += (r[0] - rd[0]) ** 2
            cnt += 1
        om = v
        th += ts * v
    return math.sqrt(se / cnt), math.sqrt(se_r / cnt), gs


AMP, W, TS = 1.0, 1.0, 1e-3
N = int(20 * math.pi / W / TS)
VMAX = AMP * W / 1.22  # the paper case's flow ratio


def _run(gp: tuple[float, ...], use: bool) -> tuple[float, float, tuple[float, ...]]:
    return _follow(AMP, W, VMAX, 50.0, TS, N, sine_events(AMP, W, N * TS), gp, use)  # type: ignore[no-any-return]


def test_sine_events_rows() -> None:
    ev = sine_events(0.3, 10.0, 1.0)
    assert ev.shape[1] == 4 and ev[-1, 0] > 1.0  # the preview covers the horizon
    assert ev[0, 0] == 0.0 and ev[0, 1] == 0.0
    k = 3
    assert ev[k, 0] == pytest.approx((2 * k - 1) * math.pi / 20.0, rel=1e-15)
    assert ev[k, 1] == pytest.approx(k * math.pi / 10.0, rel=1e-15)
    assert abs(ev[k, 2]) < 1e-14 and ev[k, 3] == pytest.approx(-3.0, rel=1e-15)
    # t_start is a zero of θ̇d, t_c a maximum of |θ̇d|
    assert abs(reference_sine(ev[k, 0], 0.3, 10.0)[1]) < 1e-14
    assert abs(reference_sine(ev[k, 1], 0.3, 10.0)[2]) < 1e-13


def test_shaped_reference_beats_the_lagging_follower_by_the_kinematic_ratio() -> None:
    """With r̂ at the true limit the RMS error ratio is the kinematic 1.71 of issue 13; learnt
    from an unlimited start it is still ≥ 30 % below the lagging follower's."""
    lag = _run((UNLIMITED, 0.7, 0.0, 0.01, 1.0, 0.7), False)[0]
    known = _run((VMAX, 0.7, 0.0, 0.01, 1.0, 0.7), True)
    assert lag / known[0] == pytest.approx(1.71, abs=0.02)
    assert known[2][1] == VMAX and known[2][2] == VMAX  # nothing to learn: r̂ stays
    learnt = _run((UNLIMITED, 0.7, 0.02, 0.01, 1.0, 0.7), True)
    assert learnt[0] <= 0.7 * lag
    # r̂ of both directions ends within 3 % above the true limit
    assert VMAX <= learnt[2][1] <= 1.03 * VMAX and VMAX <= learnt[2][2] <= 1.03 * VMAX


def test_the_ramp_meets_the_sine_at_the_analytic_points() -> None:
    """θr is the ramp exactly on |t − t_c| < t₁ with r̂·t₁ = a·sin(w·t₁), θd elsewhere."""
    r_hat = 0.8
    gp = (r_hat, 0.7, 0.0, 10.0, 1.0, 0.7)  # huge tolerance: r̂ never lowered, up = 0
    ev = sine_events(AMP, W, 10.0)
    t1 = 1.0
    for _ in range(50):  # Newton on r̂·t − sin(t) = 0
        t1 -= (r_hat * t1 - math.sin(t1)) / (r_hat - math.cos(t1))
    gs = gov_init(gp)
    ts = 1e-3
    t_c = ev[2, 1]
    on = []
    for k in range(int(8.0 / ts)):
        t = k * ts
        rd = reference_sine(t, AMP, W)
        r, gs = gov_step(t, rd, rd[0], rd[1], ev, gs, gp)
        if ev[2, 0] <= t < ev[3, 0] and r[0] != rd[0]:
            on.append(t)
            sg = math.copysign(1.0, ev[2, 3])
            assert r[0] == pytest.approx(ev[2, 2] + sg * r_hat * (t - t_c), abs=1e-12)
            assert r[1] == sg * r_hat and r[2] == 0.0 and r[3] == 0.0
    assert on[0] == pytest.approx(t_c - t1, abs=ts) and on[-1] == pytest.approx(t_c + t1, abs=ts)


def test_released_when_the_follower_keeps_up() -> None:
    """A follower fast enough for the reference: the governor never shapes."""
    gp = (UNLIMITED, 0.7, 0.05, 0.01, 1.0, 0.7)
    out = _follow(AMP, W, 2.0 * AMP * W, 50.0, TS, N, sine_events(AMP, W, N * TS), gp, True)
    assert out[1] == 0.0
    assert out[2][1] >= AMP * W and out[2][2] >= AMP * W


def test_config_row_and_no_load_speed() -> None:
    p = PlantParams()
    w_nl = 2.16e-8 * 10.0 * math.sqrt(0.5 * (100e5 - 3e5)) / 1.2e-4
    assert no_load_speed(p) == pytest.approx(w_nl, rel=1e-14)
    assert not Governor().on
    g = Governor(kind="rate", init_factor=0.7, tolerance_deg=0.5)
    row = g.row(p)
    assert row[0] == pytest.approx(0.7 * w_nl, rel=1e-14)
    assert row[3] == pytest.approx(math.radians(0.5), rel=1e-15)
    assert Governor(kind="rate").row(p)[0] == UNLIMITED
    assert g.with_params({"up": 0.1}).up == 0.1
    for bad in ({"kind": "fast"}, {"down": 0.0}, {"floor": 1.0}, {"up": -0.1},
                {"tolerance_deg": 0.0}, {"init_factor": math.inf}, {"usage": 3.0}):  # fmt: skip
        with pytest.raises(ValidationError):
            Governor.model_validate(bad)


BAD = {
    "unknown kind": ('[governor]\nkind = "pid"\n', "governor.kind"),
    "down zero": ('[governor]\nkind = "rate"\ndown = 0.0\n', "governor.down"),
    "floor one": ('[governor]\nkind = "rate"\nfloor = 1.0\n', "governor.floor"),
    "negative tolerance": ('[governor]\nkind = "rate"\ntolerance_deg = -1.0\n',
                           "governor.tolerance_deg"),
    "unknown key": ('[governor]\nkind = "rate"\ngain = 2.0\n', "governor.gain"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_governor_settings(case: str, tmp_path: Path) -> None:
    body, key = BAD[case]
    study = tmp_path / "bad.toml"
    study.write_text(f'[study]\nname = "bad"\ncontrollers = ["stabc"]\n{body}', encoding="utf-8")
    res = tmp_path / "results"
    r = subprocess.run(
        [sys.executable, "-m", "ehstune", "tune", str(study), "--results", str(res), "--quiet"],
        capture_output=True, text=True, env=os.environ.copy(), timeout=120,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0], r.stderr
    assert r.stdout == ""
    assert not res.exists()


def test_no_events_passes_the_reference_through() -> None:
    gp = (0.5, 0.7, 0.0, 0.01, 1.0, 0.7)
    rd = (0.1, 0.2, 0.3, 0.4)
    r, gs = gov_step(0.3, rd, 0.0, 0.0, np.zeros((0, 4)), gov_init(gp), gp)
    assert r == rd and gs == gov_init(gp)
