"""The compiled batch kernel: closed loop against the SPEC oracle, tracking, divergence,
batch independence and traces."""

from __future__ import annotations

import math
import os
import platform
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from spec_oracle import closed_loop

from ehstune.controllers import make_gains
from ehstune.sim import kernel
from ehstune.sim.metrics import METRIC_NAMES
from ehstune.sim.plant import PlantParams
from ehstune.sim.reference import SineReference
from ehstune.sim.scenarios import ScenarioSet, Uncertainty, sample_scenarios
from ehstune.sim.simulation import Simulation, run_batch

FixedSet = Callable[..., ScenarioSet]

MODERATE = {
    "stabc": {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e5, "eta3": 1e7, "lambda": 1.0475},
    "bsmc": {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e6, "k2": 20.0},
}
PAPER_CASE = {
    "leakage_scale": 1.0,
    "friction": 50.0,
    "delta_f_before": 0.5,
    "delta_f_after": -0.5,
    "switch_time": 5.0,
}
REF = SineReference()


def _rows(kind: str, *gains: dict[str, float]) -> np.ndarray:
    return np.array([make_gains(kind, g).row() for g in gains])


@pytest.mark.parametrize(
    ("kind", "gains", "cross", "substeps", "dfs", "relative"),
    [
        ("stabc", MODERATE["stabc"], True, 1, (0.5, -0.5), {}),
        ("stabc", MODERATE["stabc"], False, 2, (0.5, -0.5), {"beta": -0.2, "kt": 0.1, "I": 0.2}),
        ("bsmc", MODERATE["bsmc"], True, 1, (-0.3, 0.3), {"B": 0.3, "V0": -0.1}),
        # The paper's gains saturate the valve nearly all the time (SPEC §9): clipping path.
        (
            "stabc",
            {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e9, "eta3": 5e7, "lambda": 1.0475},
            True,
            1,
            (0.5, -0.5),
            {},
        ),
    ],
    ids=["stabc", "stabc-nocross-substeps2-param", "bsmc-k2-param", "stabc-paper-gains"],
)
def test_closed_loop_matches_spec_oracle(
    kind: str,
    gains: dict[str, float],
    cross: bool,
    substeps: int,
    dfs: tuple[float, float],
    relative: dict[str, float],
    fixed_set: FixedSet,
) -> None:
    """600 samples (60 ms) with friction, leakage, a δ_f switch at 30 ms and a metric window
    from 10 ms: every trace channel at every sample and all five metrics agree with the
    plain-Python SPEC model to 1e-8 of each channel's range. The two differ only in the order
    of floating-point operations, but a switching loop amplifies such differences (BSMC's
    chattering roughly ×1.03 per sample, an STABC transient ×2 per sample for a while), so a
    longer horizon cannot be compared this tightly; any wrong SPEC §1-§4 term is off by far more."""
    scen = {**PAPER_CASE, "delta_f_before": dfs[0], "delta_f_after": dfs[1], "switch_time": 0.03}
    sset = fixed_set({**scen, "relative": relative})
    sim = Simulation(duration=0.06, t_skip=0.01, substeps=substeps)
    g = make_gains(kind, gains, {"cross_term": "paper" if cross else "none"})
    res = run_batch(PlantParams(), [g], sset, sim, REF, record=[(0, 0)], decimation=1)
    true = {
        "I": 0.327 * (1 + relative.get("I", 0.0)),
        "B": 40.0 * (1 + relative.get("B", 0.0)),
        "V01": 1.15e-4 * (1 + relative.get("V0", 0.0)),
        "V02": 1.15e-4 * (1 + relative.get("V0", 0.0)),
        "kt": 2.16e-8 * (1 + relative.get("kt", 0.0)),
        "beta": 1.25e9 * (1 + relative.get("beta", 0.0)),
    }
    ref = closed_loop(
        kind, gains, scen, sim.n_steps, substeps=substeps, k_skip=sim.k_skip, true=true,
        cross=cross,
    )  # fmt: skip
    assert sim.k_skip == 100 and not ref.diverged and not res.diverged[0, 0]
    trace = res.traces[0]
    assert trace.shape == ref.trace.shape == (600, 9)
    scale = np.abs(ref.trace).max(axis=0)
    worst = (np.abs(trace - ref.trace) / scale).max(axis=0)
    assert np.all(worst <= 1e-8), dict(zip(kernel.TRACE_CHANNELS, worst, strict=True))
    np.testing.assert_allclose(res.metrics[0, 0], ref.metrics, rtol=1e-8)
    if gains["eta2"] == 1e9:
        assert res.metrics[0, 0, 3] > 0.8  # saturated nearly always, peak far above 10 V
        assert res.metrics[0, 0, 4] > 1e4


def test_nominal_closed_loop_tracks(fixed_set: FixedSet) -> None:
    """No perturbation, an unlimited valve, moderate STABC gains: max |e| after 0.1 s below
    0.002° over the whole 10 s."""
    plant = PlantParams(u_max=1e9)
    sset = fixed_set({"leakage_scale": 0.0, "friction": 0.0})
    g = make_gains("stabc", MODERATE["stabc"])
    res = run_batch(plant, [g], sset, Simulation(), REF, record=[(0, 0)], decimation=1)
    assert not res.diverged[0, 0]
    max_err_deg = res.metrics[0, 0, METRIC_NAMES.index("max_error_deg")]
    assert max_err_deg < 0.002
    tr = res.traces[0]
    after = tr[:, 0] >= 0.1
    assert math.degrees(np.abs(tr[after, 3]).max()) == pytest.approx(max_err_deg, rel=1e-12)
    assert res.metrics[0, 0, METRIC_NAMES.index("saturation")] == 0.0


def test_divergence_is_contained(fixed_set: FixedSet) -> None:
    """Absurd gains blow the loop up (non-finite state with an unlimited valve, |θ| past the
    stroke limit with c < 0): +inf metrics and diverged, no exception, and the other runs of
    the same batch are bit-identical to a batch without the absurd ones."""
    plant = PlantParams(u_max=1e9)
    sset = fixed_set(PAPER_CASE, {"leakage_scale": 0.5, "friction": 10.0})
    good = _rows("stabc", MODERATE["stabc"], {**MODERATE["stabc"], "c": 150.0})
    absurd = _rows("stabc", {**MODERATE["stabc"], "c": 1e6, "k1": 1e6})
    nan_row = good[:1].copy()
    nan_row[0, 3] = math.nan
    neg_c = good[:1].copy()
    neg_c[0, 0] = -20.0  # an unstable sliding surface: θ runs away, states stay finite
    rows = np.vstack([good[0], absurd[0], nan_row[0], good[1], neg_c[0]])
    sim = Simulation(duration=2.0)
    res = run_batch(
        plant, rows, sset, sim, REF, record=[(4, 0), (1, 1)], decimation=1, controller="stabc"
    )
    alone = run_batch(plant, good, sset, sim, REF, controller="stabc")
    want = [[False, False], [True, True], [True, True], [False, False], [True, True]]
    assert res.diverged.tolist() == want
    for i in (1, 2, 4):
        assert np.all(np.isposinf(res.metrics[i]))
    np.testing.assert_array_equal(res.metrics[[0, 3]], alone.metrics)
    assert np.all(np.isfinite(alone.metrics))
    # The θ-limit rule: the recorded run stops near the limit with finite states, and the
    # trace after that sample is left empty (NaN), not filled with a frozen or restarted loop.
    tr = res.traces[0]
    live = ~np.isnan(tr[:, 0])
    n_live = int(live.sum())
    assert 0 < n_live < sim.n_steps and live[:n_live].all()
    assert np.all(np.isfinite(tr[:n_live]))
    assert abs(tr[n_live - 1, 1]) > 0.8  # limit 0.9·V01/A = 0.8625 rad, crossed in one sample
    # The same for a run whose block neighbours keep running (run 3 of block 0).
    tr = res.traces[1]
    n_live = int((~np.isnan(tr[:, 0])).sum())
    assert 0 < n_live < 100 and np.isnan(tr[n_live:]).all()


def test_batch_independence() -> None:
    """A run inside a batch of 256 (16 gain sets × 16 scenarios) has bit-identical metrics to
    the same run alone, whichever lane and block it falls in. Some of the random gain sets
    (small η2 against η3) diverge on some scenarios; their block neighbours must not notice."""
    rng = np.random.default_rng(7)
    base = MODERATE["stabc"]
    gains = [
        {
            **base,
            "c": float(rng.uniform(100, 300)),
            "eta2": float(10 ** rng.uniform(4, 6)),
            "eta3": float(10 ** rng.uniform(6, 7.5)),
        }
        for _ in range(16)
    ]
    rows = _rows("stabc", *gains)
    scen = sample_scenarios(Uncertainty(scenarios=14, paper_case=True, corners=False), 3)
    scen = scen.subset([*range(len(scen)), 0])  # 16, one repeated
    assert len(scen) == 16
    sim = Simulation(duration=2.0)
    plant = PlantParams()
    full = run_batch(plant, rows, scen, sim, REF, controller="stabc")
    assert full.metrics.shape == (16, 16, len(METRIC_NAMES))
    assert 0 < full.diverged.sum() < 20 and full.diverged[12, 5] and not full.diverged[12, 6]
    for i_g, i_s in ((0, 0), (3, 5), (7, 15), (10, 9), (12, 5), (12, 6), (15, 15)):
        one = run_batch(
            plant, rows[i_g : i_g + 1], scen.subset([i_s]), sim, REF, controller="stabc"
        )
        np.testing.assert_array_equal(one.metrics[0, 0], full.metrics[i_g, i_s])
    # A repeated scenario gives the same metrics wherever it sits in the batch.
    np.testing.assert_array_equal(full.metrics[:, 0], full.metrics[:, 15])
    # The runs do differ from each other (the comparison above is not trivially true).
    assert len(np.unique(full.metrics[:, :, 0])) > 180


def test_traces_are_decimated_and_consistent(fixed_set: FixedSet) -> None:
    sset = fixed_set(PAPER_CASE, {"leakage_scale": 0.0})
    g = make_gains("bsmc", MODERATE["bsmc"])
    sim = Simulation(duration=0.5)
    plant = PlantParams()
    dense = run_batch(plant, [g], sset, sim, REF, record=[(0, 1), (0, 0)], decimation=1)
    sparse = run_batch(plant, [g], sset, sim, REF, record=[(0, 0)], decimation=7)
    assert dense.traces.shape == (2, 5000, 9)
    assert sparse.traces.shape == (1, math.ceil(5000 / 7), 9)
    np.testing.assert_array_equal(sparse.traces[0], dense.traces[1, ::7])
    np.testing.assert_array_equal(dense.metrics, sparse.metrics)  # recording changes nothing
    tr = dense.traces[1]
    col = {n: tr[:, j] for j, n in enumerate(kernel.TRACE_CHANNELS)}
    np.testing.assert_allclose(col["t"], np.arange(5000) * 1e-4, rtol=0, atol=1e-15)
    np.testing.assert_allclose(col["theta_d"], math.radians(17) * np.sin(10 * col["t"]))
    np.testing.assert_array_equal(col["e"], col["theta"] - col["theta_d"])
    np.testing.assert_array_equal(col["u"], np.clip(col["u_cmd"], -10.0, 10.0))
    assert col["tau_L"][0] == 0.0  # P1 = P2 at the start
    # The two recorded scenarios differ (leakage on / off) and are stored in the order asked.
    assert not np.array_equal(dense.traces[0, :, 1], dense.traces[1, :, 1])


def test_metrics_window_and_definitions(fixed_set: FixedSet) -> None:
    """SPEC §4 from a full-rate trace: RMS and max |e| in degrees, mean squared increment of
    the applied command, saturation share and peak |u_cmd|, over samples with t_k ≥ t_skip."""
    sset = fixed_set(PAPER_CASE)
    g = make_gains("stabc", {**MODERATE["stabc"], "eta2": 3e6})
    sim = Simulation(duration=1.0, t_skip=0.25)
    res = run_batch(PlantParams(), [g], sset, sim, REF, record=[(0, 0)], decimation=1)
    tr = res.traces[0]
    k0 = sim.k_skip
    assert k0 == 2500
    e, u, u_cmd = tr[k0:, 3], tr[:, 5], tr[k0:, 4]
    want = [
        math.degrees(math.sqrt(np.mean(e**2))),
        math.degrees(np.abs(e).max()),
        np.mean(np.diff(u)[k0 - 1 :] ** 2),
        np.mean(np.abs(u_cmd) > 10.0),
        np.abs(u_cmd).max(),
    ]
    # SPEC §11: high-pass y_k = a(y_{k-1} + u_k - u_{k-1}) from y_0 = 0; spool travel x_v = u
    a, y = 1.0 / (1.0 + 2.0 * math.pi * 50.0 * sim.sample_time), np.zeros(u.size)
    for k in range(1, u.size):
        y[k] = a * (y[k - 1] + u[k] - u[k - 1])
    want += [np.mean(y[k0:] ** 2), np.sum(np.abs(np.diff(u)[k0 - 1 :])) / (e.size * 1e-4)]
    np.testing.assert_allclose(res.metrics[0, 0], want, rtol=1e-12)
    assert 0.0 < want[3] < 1.0  # partly saturated: the share is really counted


def test_bad_gain_array_is_rejected(fixed_set: FixedSet) -> None:
    sset = fixed_set({})
    for bad in (np.zeros((0, 6)), np.zeros((2, 5)), np.zeros(6)):
        with pytest.raises(ValueError, match="gains"):
            run_batch(
                PlantParams(),
                bad,
                sset,
                Simulation(duration=0.01, t_skip=0.0),
                REF,
                controller="stabc",
            )
    with pytest.raises(ValueError, match="outside"):
        sim = Simulation(duration=0.01, t_skip=0.0)
        run_batch(
            PlantParams(), _rows("stabc", MODERATE["stabc"]), sset, sim, REF, record=[(0, 1)],
            controller="stabc",
        )  # fmt: skip


_ASM_PROBE = """
import re, sys
from ehstune.controllers import get
from ehstune.sim import kernel, lawloops
from ehstune.sim.bench import EFFECT_SENSORS as E, benchmark
benchmark(16, 0.01, "stabc", repeats=1, effects=True)
loops = lawloops.loops(get("stabc"))
fx = lawloops.loops(get("stabc"), lawloops.LoopFlags(2, True, E.noise_mask, E.delay_samples, True))
from ehstune.sim.plant import PlantParams
from ehstune.sim.reference import SineReference
from ehstune.sim.scenarios import Uncertainty, sample_scenarios
from ehstune.sim.simulation import Simulation, loop_flags, run_batch
plant = PlantParams(valve_order=2, spool_limit=10.0, valve_rate_limit=5000.0)
scen = sample_scenarios(Uncertainty(scenarios=1, valve_bandwidth=[150.0, 250.0]), 1, 1)
spec = get("stabc")
run_batch(plant, [spec.make_gains(spec.example)], scen, Simulation(duration=0.01, t_skip=0.0),
          SineReference(), sensors=E)
lim = lawloops.loops(spec, loop_flags(plant, E, scen))
assert lim.VLIM and not fx.VLIM
mods = {"control_lanes": loops, "_plant_lanes": kernel, "_check_lanes": kernel,
        "sense_lanes": fx, "plant_lanes_fx": fx, "plant_lanes_lim": lim}
for name, mod in mods.items():
    f = getattr(mod, name.replace("_lim", "_fx"))
    asm = f.inspect_asm(f.signatures[0])
    n = [len(re.findall(p, asm)) for p in (r"\\bv?sqrtpd\\b", r"\\bv?divpd\\b",
         r"\\bv?(add|mul)pd\\b", r"\\bvfn?madd\\d+pd\\b")]  # fused multiply-adds last
    print(name, *n)
"""


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"), reason="x86 mnemonics")
def test_lane_loops_are_vectorised(tmp_path: Path) -> None:
    """The per-sample lane loops compile to packed SIMD code: the kernel's speed rests on it
    (a branch or an aliasing doubt silently makes them scalar, about 2.5× slower). Compiled
    afresh in a subprocess, because numba cannot show the assembly of cached code."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    r = subprocess.run(
        [sys.executable, "-c", _ASM_PROBE], env=env, capture_output=True, text=True,
        timeout=600, check=True,
    )  # fmt: skip
    counts = {
        n: tuple(map(int, rest)) for n, *rest in (ln.split() for ln in r.stdout.split("\n") if ln)
    }
    sqrt_c, div_c, arith_c, fma_c = counts["control_lanes"]
    assert sqrt_c >= 3 and div_c >= 2 and arith_c > 20  # √|s2|, two √ΔP of ĝ; n/ĝ
    assert fma_c == 0  # no contraction outside the noise: the ideal loop's bits are today's
    sqrt_p, div_p, arith_p, fma_p = counts["_plant_lanes"]
    assert sqrt_p >= 8 and div_p >= 4 and arith_p > 50 and fma_p == 0  # four RK4 stages
    assert counts["_check_lanes"][2] >= 3
    # with every effect on: the sensor loop's Box–Muller pairs (√, the log's division, packed
    # fused multiply-adds of the polynomials) and the valve's RK4 stay packed too
    sqrt_s, div_s, _, fma_s = counts["sense_lanes"]
    assert sqrt_s >= 2 and div_s >= 2 and fma_s >= 40
    sqrt_v, div_v, arith_v, _ = counts["plant_lanes_fx"]
    assert sqrt_v >= 8 and div_v >= 4 and arith_v > 50
    # the valve's spool stops and rate limit (selects) keep it packed
    sqrt_l, div_l, arith_l, _ = counts["plant_lanes_lim"]
    assert sqrt_l >= 8 and div_l >= 4 and arith_l > 50


def test_run_batch_loads_the_loop_before_it_runs(
    fixed_set: Callable[..., ScenarioSet],
) -> None:
    """``on_load``: the compiled loop for the call's argument types is loaded (numba's cache
    load or compile) before the run, and reported; the run itself then adds no overload, so
    ``bench --study`` counts no compile as simulation. A second call loads nothing."""
    from ehstune.controllers import get
    from ehstune.sim import lawloops
    from ehstune.sim.sensors import Sensors
    from ehstune.sim.simulation import loop_flags

    sset = fixed_set(PAPER_CASE)
    sim = Simulation(duration=0.01, t_skip=0.0)
    g = make_gains("bsmc", MODERATE["bsmc"])
    fn = lawloops.loops(get("bsmc"), loop_flags(PlantParams(), Sensors(), sset)).batch
    before = set(fn.overloads)
    loads: list[tuple[float, float]] = []
    first = run_batch(PlantParams(), [g], sset, sim, REF, on_load=lambda w, c: loads.append((w, c)))
    added = set(fn.overloads) - before
    assert len(added) == len(loads) <= 1  # loaded by an earlier test of this process: none
    assert all(w >= 0.0 for w, _ in loads)
    again: list[tuple[float, float]] = []
    second = run_batch(
        PlantParams(), [g], sset, sim, REF, on_load=lambda w, c: again.append((w, c))
    )
    assert again == [] and set(fn.overloads) - before == added
    np.testing.assert_array_equal(first.metrics, second.metrics)
