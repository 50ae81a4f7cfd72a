"""Generated C99 code against the simulator's own law, sample by sample (built with gcc)."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import NamedTuple

import casadi as ca
import numpy as np
import pytest

from ehstune.controllers import get, law_plant, make_gains, names
from ehstune.deploy.codegen import law_function, law_inputs
from ehstune.deploy.exportdir import export_from_gains
from ehstune.deploy.native import BuildError, NativeController
from ehstune.deploy.runtime import Controller
from ehstune.sim.closedloop import record_closed_loop, trace_metrics
from ehstune.sim.kernel import R_STATE, R_U, R_UCMD
from ehstune.sim.plant import PlantParams
from ehstune.sim.simulation import run_batch
from ehstune.study import Study, parse_study

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed")

#: 1.5 s = 15,000 samples of a mild scenario (friction 20 rad/s², δf = +0.2), plus the paper's
#: switching case, on which the exported laws saturate part of the time.
STUDY = {
    "study": {"name": "cg", "seed": 0},
    "simulation": {"duration": 1.5, "t_skip": 0.1},
    "uncertainty": {
        "scenarios": 0,
        "paper_case": True,
        "fixed": [
            {"leakage_scale": 1.0, "friction": 20.0, "delta_f_before": 0.2, "delta_f_after": 0.2}
        ],
    },
}
CASES = {
    "stabc": {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e5, "eta3": 1e7, "lambda": 1.0475},
    "stabc-none": {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e5, "eta3": 1e7, "lambda": 1.0},
    "stabc-paper": {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e9, "eta3": 5e7,
                    "lambda": 1.0475},
    "bsmc": {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e6, "k2": 0.0},
    "bsmc-k2": {"c": 150.0, "k1": 250.0, "eta1": 80.0, "eta2": 1e6, "k2": 100.0},
    "stabc_aw": {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e5, "eta3": 1e7,
                 "lambda": 1.0475},
    "stabc_aw-paper": {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e9, "eta3": 5e7,
                       "lambda": 1.0475},
    "pidf": {"kp": 1500.0, "ki": 3e4, "kd": 4.0, "kff": 1.0, "kpl": 3.0},
}  # fmt: skip
#: Layout of a recorded trace: measurements and reference, then u_cmd, u and the state.
MEAS = slice(1, 9)


class Built(NamedTuple):
    case: str
    study: Study
    out: Path
    runtime: Controller
    native: NativeController
    traces: list[np.ndarray]  # (15000, 12) closed-loop records of both scenarios


def _export(case: str, tmp: Path) -> tuple[Study, Path]:
    study = parse_study(STUDY)
    flat = tmp / "gains.json"
    flat.write_text(json.dumps(CASES[case]))
    ctl = case.split("-")[0]
    opts = {"cross_term": "none"} if case == "stabc-none" else None
    out = tmp / "export"
    export_from_gains(flat, ctl, out, study=study, options=opts)
    return study, out


@pytest.fixture(scope="module", params=list(CASES))
def built(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Built:
    tmp = tmp_path_factory.mktemp(request.param)
    study, out = _export(request.param, tmp)
    ctl = Controller.from_file(out)
    native = NativeController(out, ctl.kind, tmp / "build")
    traces = [
        record_closed_loop(study.plant, ctl.gains_file.law_gains(), study.scenario_set(), i,
                           study.simulation, study.reference)[0]
        for i in range(2)
    ]  # fmt: skip
    return Built(request.param, study, out, ctl, native, traces)


def _scaled(a: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.abs(a - ref) / np.maximum(1.0, np.abs(ref))))


def test_c_matches_simulator(built: Built) -> None:
    case, _, _, _, native, traces = built
    exercised = []
    for trace in traces:
        uc = trace[:, R_UCMD]
        n_sat = int(np.count_nonzero(np.abs(uc) > 10.0))
        n_sign = int(np.count_nonzero(np.diff(np.sign(uc)) != 0))
        # clipping and both ĝ branches (the PIDF has no ĝ: clipping, i.e. its integrator hold)
        exercised.append(n_sat >= 50 and (n_sign >= 50 or case == "pidf"))
        assert trace.shape[0] >= 10_000
        y = native.run(trace[:, MEAS])
        assert y.shape[1] == 4 + len(get(native.controller).state)
        assert _scaled(y[:, 0], trace[:, R_U]) <= 1e-9  # applied (clipped) command
        assert _scaled(y[:, 1], trace[:, R_UCMD]) <= 1e-9  # unclipped u_cmd
        for j in range(y.shape[1] - 4):  # the state after each step
            assert _scaled(y[:-1, 4 + j], trace[1:, R_STATE + j]) <= 1e-9
        assert np.all(np.abs(y[:, 0]) <= 10.0)
    assert any(exercised)
    if not case.endswith("-paper"):  # the paper's gains saturate at every sample
        assert any(np.count_nonzero(np.abs(t[:, R_UCMD]) <= 10.0) >= 100 for t in traces)


def test_python_runtime_matches_simulator(built: Built) -> None:
    _, _, _, ctl, native, traces = built
    for trace in traces:
        y = ctl.run(trace[:, MEAS])
        assert np.array_equal(y[:, 0], trace[:, R_U])
        assert np.array_equal(y[:, 1], trace[:, R_UCMD])
        for j in range(y.shape[1] - 4):  # the runtime runs the simulator's own law: same bits
            assert np.array_equal(y[:-1, 4 + j], trace[1:, R_STATE + j])
        assert _scaled(y, native.run(trace[:, MEAS])) <= 1e-9


def test_recorder_is_the_simulators_loop(built: Built) -> None:
    _, study, _, ctl, _, traces = built
    res = run_batch(
        study.plant, [ctl.gains_file.law_gains()], study.scenario_set(), study.simulation,
        study.reference,
    )  # fmt: skip
    for i, trace in enumerate(traces):
        m = trace_metrics(trace, study.simulation, study.plant.u_max)
        np.testing.assert_allclose(list(m.values()), res.metrics[0, i], rtol=1e-12, atol=0)


def test_objects_are_deployable(built: Built) -> None:
    _, _, _, _, native, _ = built
    assert native.objects.writable == frozenset()  # no global or static variables
    assert native.objects.undefined <= {"sqrt", "fmax", "fmin", "fabs"}  # libm only
    assert "sqrt" in native.objects.undefined


def test_header_carries_gains_and_provenance(built: Built) -> None:
    _, _, out, ctl, native, _ = built
    gf = ctl.gains_file
    for name in ("ehs_controller.h", "ehs_law.h", "ehs_law.c", "ehs_controller.c"):
        text = (out / name).read_text()
        assert gf.sha256 in text and "study            cg" in text
        assert f"scenario set     sha256 {gf.provenance.scenario_digest}" in text
        for k, v in gf.gains.items():
            assert f"{k:<12} = {v!r}" in text
    header = native.exported_gains()
    for k, v in gf.gains.items():
        if k in get(gf.controller).gain_names:
            assert header[k] == v  # bit for bit through the decimal literal
    assert header["sample_time"] == 1e-4 and header["u_max"] == 10.0
    h = (out / "ehs_controller.h").read_text()
    for k, v in gf.options.items():
        assert f'#define EHS_OPTION_{k.upper()} "{v}"' in h
    assert f"#define EHS_N_STATE {len(get(gf.controller).state)}" in h


def test_init_rejects_invalid_gains(built: Built) -> None:
    _, _, _, _, native, traces = built
    good = native.exported_gains()
    fields = list(good)
    first, second = get(native.controller).gain_names[:2]
    for name, value in ((first, -1.0), (second, math.nan), ("beta", math.inf), ("Pr", 2e7)):
        code = -(fields.index(name) + 1) if name != "Pr" else -(len(fields) + 1)
        with pytest.raises(BuildError, match=rf"code {code}\)"):
            native.run(traces[0][:3, MEAS], {**good, name: value})


@pytest.mark.parametrize("ctl", names())
def test_casadi_function_is_the_law(ctl: str) -> None:
    """CasADi's own evaluation of the symbolic law agrees with the spec's numba law."""
    rng = np.random.default_rng(7)
    p = PlantParams()
    spec = get(ctl)
    rand = {
        "stabc": {"c": 200.0, "k1": 150.0, "eta1": 60.0, "eta2": 3e5, "eta3": 3e4, "lambda": 1.2},
        "bsmc": {"c": 120.0, "k1": 90.0, "eta1": 40.0, "eta2": 2e6, "k2": 7.0},
        "pidf": {"kp": 800.0, "ki": 2e4, "kd": 3.0, "kff": 0.9, "kpl": 4.0},
    }
    gains = make_gains(ctl, rand.get(ctl, rand["stabc"]))
    f = law_function(ctl)
    law_p = law_plant(p, 1e-4)
    for _ in range(200):
        meas = [rng.normal(0, 0.2), rng.normal(0, 2.0), *rng.uniform(p.Pr, p.Ps, 2)]
        ref = list(rng.normal(0, [0.3, 3.0, 30.0, 300.0]))
        z = tuple(rng.normal(0, 1e3, len(spec.state)))
        uc, s1, s2, zn = spec.law(tuple(meas), tuple(ref), gains.row(), z, law_p)
        named = dict(zip(("theta", "omega", "p1", "p2", "theta_d", "theta_d1", "theta_d2",
                          "theta_d3"), [*meas, *ref], strict=True))  # fmt: skip
        named.update(gains.free(), sample_time=1e-4, u_max=10.0)
        named.update(zip(spec.state_names, z, strict=True))
        named.update({k: getattr(p, k) for k in ("A", "I", "B", "V01", "V02", "Ps", "Pr", "kt")})
        named["beta"] = p.beta
        out = f(*[ca.DM(named[n]) for n in law_inputs(ctl)])
        assert float(out[1]) == pytest.approx(uc, rel=1e-12, abs=1e-12)
        assert float(out[0]) == min(max(float(out[1]), -10.0), 10.0)
        assert (float(out[2]), float(out[3])) == pytest.approx((s1, s2), rel=1e-13)
        for j, v in enumerate(zn):
            assert float(out[4 + j]) == pytest.approx(v, rel=1e-12, abs=1e-12)


def test_non_finite_measurement_gives_zero_volts(built: Built) -> None:
    """Fault policy of the wrapper and the runtime: 0 V, not the ±u_max that fmin/fmax give."""
    _, _, _, ctl, native, traces = built
    x = traces[0][:200, MEAS].copy()
    x[100, 0] = math.nan  # θ sensor fault at one sample
    x[150, 2] = math.inf  # P1
    y_c, y_py = native.run(x), ctl.run(x)
    for y in (y_c, y_py):
        assert y[100, 0] == 0.0 and math.isnan(y[100, 1])
        assert y[150, 0] == 0.0 and not math.isfinite(y[150, 1])
        assert np.array_equal(y[:100, 0], traces[0][:100, R_U])
        assert np.isfinite(y[:, 4:]).all()  # the controller state is not poisoned
    np.testing.assert_array_equal(y_c, y_py)
