"""Input limits (issue 10, items 7-8): the safe reader, plant ranges, study names, memory
estimates, search options and the escaping of user strings in reports."""

from __future__ import annotations

import math
import os
import tracemalloc
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from ehstune.analysis.bounds import estimate_bounds
from ehstune.analysis.stability import (
    PerturbationBounds,
    _log_margin,
    assess,
    estimate_study_bounds,
    paper_bound,
)
from ehstune.analysis.worst import WorstOptions
from ehstune.controllers import get as get_controller
from ehstune.deploy.gainsfile import signing_key
from ehstune.errors import ConfigError, InputFileError
from ehstune.gainsio import resolve_gains
from ehstune.inputfiles import read_json, read_toml
from ehstune.report.escape import user_html
from ehstune.report.render import md_text
from ehstune.sim.metrics import METRIC_NAMES
from ehstune.sim.plant import PLANT_RANGES, PlantParams
from ehstune.sim.reference import ChirpReference, ReferenceModel, TrapezoidReference
from ehstune.sim.sensors import Sensors, quantise
from ehstune.sim.simulation import simulate_study
from ehstune.study import load_study, parse_study
from ehstune.tune import capacity
from ehstune.tune.runner import TuneOptions, resolve_study, tune

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    ("text", "key", "fragment"),
    [
        ('{"a": {"b": [1, ' + "9" * 5000 + "]}}", "a.b[1]", "integer too large (5000 digits"),
        ('{"a": ' + str(2**63) + "}", "a", "integer too large"),
        ('{"a": [' + "[" * 40 + "]" * 40 + "]}", "a" + "[0]" * 31, "nested deeper than 32"),
        ("[" * 100_000 + "]" * 100_000, "", "nested deeper"),
        ('{"x": {"y": NaN}}', "x.y", "finite number (got nan)"),
        ('{"x": 1e999}', "x", "finite number (got inf)"),
    ],
)
def test_json_limits_name_file_and_key(tmp_path: Path, text: str, key: str, fragment: str) -> None:
    p = tmp_path / "g.json"
    p.write_text(text)
    with pytest.raises(InputFileError) as info:
        read_json(p, "gains file")
    assert info.value.key == key and info.value.source == str(p)
    assert fragment in str(info.value) and "\n" not in str(info.value)


def test_toml_limits(tmp_path: Path) -> None:
    p = tmp_path / "s.toml"
    p.write_text('[study]\nname = "x"\n[plant]\nA = ' + "1" * 5000 + "\n")
    with pytest.raises(InputFileError, match=r"s\.toml: plant\.A: integer too large \(5000"):
        read_toml(p, "study file")
    p.write_text("a = " + "[" * 3000 + "]" * 3000)
    with pytest.raises(InputFileError, match="nested deeper"):
        read_toml(p, "study file")
    p.write_text("[x]\ny = nan\n")
    with pytest.raises(InputFileError, match=r"x\.y: Input should be a finite number"):
        read_toml(p, "study file")
    p.write_bytes(b'a = "\xff"\n')
    with pytest.raises(InputFileError, match=r"not valid UTF-8 \(byte 0xff at offset 5\)"):
        read_toml(p, "study file")
    p.write_text("a = 1\n" + "#" * (1 << 20))
    with pytest.raises(InputFileError, match="above the limit of 1 MiB"):
        read_toml(p, "study file")


def test_a_fifo_is_refused_without_blocking(tmp_path: Path) -> None:
    p = tmp_path / "s.toml"
    os.mkfifo(p)
    with pytest.raises(InputFileError, match="not a regular file"):
        load_study(p)


def test_committed_studies_are_valid() -> None:
    for f in sorted((ROOT / "studies").glob("*.toml")):
        load_study(f)


@pytest.mark.parametrize(("name", "bad"), [("A", 1e-30), ("beta", 1e300), ("I", 1e30),
                                           ("kt", 1.0), ("u_max", 1e13), ("c1", -1.0)])  # fmt: skip
def test_plant_parameters_out_of_range_are_refused(name: str, bad: float) -> None:
    with pytest.raises(ConfigError) as info:
        parse_study({"study": {"name": "p"}, "plant": {name: bad}}, "s.toml")
    assert info.value.key == f"plant.{name}" and "must be in the physical range" in str(info.value)


def test_plant_range_ends_keep_the_checks_finite() -> None:
    """At each end of each range, bounds, every check and a short simulation run cleanly."""
    for name, (lo, hi) in PLANT_RANGES.items():
        for v in (lo, hi):
            plant = {name: v, **({"Ps": 1e9} if name == "Pr" else {})}
            if name == "Ps" and v == lo:
                plant["Pr"] = 0.0
            st = parse_study(
                {
                    "study": {"name": "r"},
                    "simulation": {"duration": 0.01, "t_skip": 0.002},
                    "uncertainty": {"scenarios": 2, "corners": True},
                    "plant": plant,
                }
            )
            assert PlantParams.model_validate(st.plant.model_dump()) == st.plant
            b = estimate_study_bounds(st)
            for c in st.study.controllers:
                spec = get_controller(c)
                g = (
                    resolve_gains(c, "paper", (), st.options(c))
                    if spec.paper is not None
                    else spec.make_gains(spec.example or {}, st.options(c))
                )
                assess(c, g, b, "both").to_dict()
                r = simulate_study(st, c, g)
                assert r.metrics.shape == (len(r.scenarios), len(METRIC_NAMES))


def test_study_name_must_match_whole() -> None:
    for bad in ("nl\n", "a\n", "a/b", "../x", "a*/b"):
        with pytest.raises(ConfigError, match=r"study\.name"):
            parse_study({"study": {"name": bad}})


def test_tuning_round_memory_is_estimated() -> None:
    with pytest.raises(ConfigError) as info:
        parse_study({"study": {"name": "m", "population": 4096},
                     "uncertainty": {"scenarios": 65536}})  # fmt: skip
    assert info.value.key == "uncertainty.scenarios"
    assert "32 GiB" in str(info.value) and "limit of 4 GiB" in str(info.value)


@pytest.mark.slow
def test_bounds_memory_does_not_grow_with_duration_times_scenarios() -> None:
    """1024 scenarios × 600 s have 1910 friction reversals each: evaluated at once that was
    2e6 points × ~40 temporaries (≈ 400 MiB); in chunks the peak is that of the phase grid."""
    st = parse_study({"study": {"name": "m"}, "simulation": {"duration": 600.0},
                      "uncertainty": {"scenarios": 1024}})  # fmt: skip
    sc = st.scenario_set()
    tracemalloc.start()
    try:
        b = estimate_bounds(st.plant, st.reference, st.simulation, sc, st.stability)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 300 * 2**20, peak / 2**20
    ev = [e for e in b.events if e.kind == "friction_reversal"]
    assert ev and ev[0].occurrences == 1910 and math.isfinite(ev[0].jump)


def test_worst_options_are_validated() -> None:
    for key, value in (("popsize", 0), ("maxiter", -1), ("seed", -1)):
        with pytest.raises(ConfigError) as info:
            WorstOptions.of(**{key: value})
        assert info.value.key == key
    with pytest.raises(ConfigError, match="objective"):
        WorstOptions.of(objective="speed")


def test_description_is_escaped_for_markdown_and_html() -> None:
    desc = "ok <script>alert(1)</script>\n# Injected heading\n| a | b |\n[x](javascript:1) &amp;"
    frag = f"Study <b>s</b>: {user_html(desc)}. Objectives"
    assert "<script>" not in frag and "\n" not in frag
    md = md_text(frag)
    assert "\n" not in md and "<script>" not in md and "\\<script\\>" in md
    assert "\\[x\\](javascript:1)" in md and "\\|" in md and "\\&amp;" in md
    assert md.startswith("Study **s**: ok ")


# ---- issue 19, item 4: numbers and sizes at the edge --------------------------------------

_POS = st.floats(min_value=5e-324, max_value=1.7976931348623157e308)
#: The default study's auto bounds (δ0, δ1, δ2, D2).
_BOUNDS = PerturbationBounds(72.31, 0.0, 6.169e6, 1.628e6, 1.5, dict.fromkeys(
    ("delta0", "delta1", "delta2", "D2"), "auto"))  # fmt: skip


@given(eps=_POS, lam=_POS, delta1=st.just(0.0) | _POS, delta2=st.just(0.0) | _POS)
@settings(max_examples=300, deadline=None, derandomize=True)
def test_paper_bound_never_raises_and_is_never_nan(
    eps: float, lam: float, delta1: float, delta2: float
) -> None:
    """Any positive ε, λ and bounds: a number or +inf (an overflow holds for no η2)."""
    b = paper_bound(eps, lam, delta1, delta2)
    assert not math.isnan(b)
    if math.isfinite(b) and b > 0.0:
        assert math.isfinite(_log_margin(1.0, b))


@given(value=_POS, bound=st.just(0.0) | st.just(math.inf) | _POS)
@settings(max_examples=200, deadline=None, derandomize=True)
def test_log_margins_never_raise(value: float, bound: float) -> None:
    m = _log_margin(value, bound)
    assert not math.isnan(m)
    assert (m > 0.0) == (value > bound) or math.isclose(value, bound, rel_tol=1e-15)


_GAIN = st.floats(min_value=1e-320, max_value=1e18).filter(lambda x: x > 0.0)


@given(eta2=_GAIN, eta3=_GAIN, lam=st.floats(min_value=1e-300, max_value=1e6))
@settings(max_examples=60, deadline=None, derandomize=True)
def test_every_accepted_stabc_gain_set_gets_a_verdict(eta2: float, eta3: float, lam: float) -> None:
    """Gains either are refused (ValidationError) or are assessed without raising."""
    spec = get_controller("stabc")
    try:
        g = spec.make_gains({"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": eta2,
                             "eta3": eta3, "lambda": lam})  # fmt: skip
    except ValidationError:
        return
    a = assess("stabc", g, _BOUNDS, "both")
    a.to_dict()
    assert not math.isnan(a.checks["paper"].margin)


PAPER_STABC = {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e9, "eta3": 5e7, "lambda": 1.0475}


@pytest.mark.parametrize("value", [1e19, 1e300, 1e308])
def test_gains_above_the_cap_are_refused(value: float) -> None:
    for c in ("stabc", "bsmc", "pidf"):
        spec = get_controller(c)
        base = dict(spec.paper or spec.example or {})
        name = next(iter(base))
        with pytest.raises(ValidationError, match="less than or equal to"):
            spec.make_gains({**base, name: value})
    with pytest.raises(ValidationError, match="less than or equal to 1000000"):
        get_controller("stabc").make_gains({**PAPER_STABC, "lambda": 1e300})


def test_overrides_are_validated_like_the_file() -> None:
    st_ = parse_study({"study": {"name": "o"}})
    with pytest.raises(ConfigError) as info:
        st_.with_meta(trials=10_000_000_000)
    assert info.value.key == "trials" and "1000000" in str(info.value)
    with pytest.raises(ConfigError) as info:
        resolve_study(st_, TuneOptions(trials=10_000_000_000))
    assert info.value.key == "trials"
    assert resolve_study(st_, TuneOptions(trials=7, seed=3)).study.trials == 7


def test_workers_are_capped_by_cores_and_memory(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(capacity, "usable_cores", lambda: 2)
    monkeypatch.setattr(capacity, "available_memory", lambda: 64 << 30)
    assert capacity.max_workers()[0] == 8
    capacity.check_workers(8)
    with pytest.raises(ConfigError, match=r"must be <= 8 on this machine \(4 per core on 2"):
        capacity.check_workers(100_000)
    monkeypatch.setattr(capacity, "available_memory", lambda: 1 << 30)
    with pytest.raises(ConfigError, match=r"must be <= 4 on this machine \(1 GiB of avail"):
        capacity.check_workers(5)
    for bad in (0, -1, True):
        with pytest.raises(ConfigError, match=">= 1"):
            capacity.check_workers(bad)
    study = parse_study({"study": {"name": "w"}})
    with pytest.raises(ConfigError, match="workers"):
        tune(study, TuneOptions(results_root="/nonexistent/never"), workers=100_000)


@pytest.mark.parametrize(
    ("reference", "key"),
    [
        ({"kind": "trapezoid", "ramp_time": 1e-9, "corner_time": 1e-10}, "reference.corner_time"),
        ({"kind": "trapezoid", "ramp_time": 1e-300, "corner_time": 1e-301},
         "reference.corner_time"),
        ({"kind": "chirp", "sweep_time": 1e-6}, "reference.sweep_time"),
        ({"kind": "chirp", "sweep_time": 5e-324}, "reference.sweep_time"),
        ({"kind": "trapezoid", "ramp_time": 0.04, "corner_time": 0.015}, "reference.corner_time"),
        ({"kind": "chirp", "f0": 100.0, "f1": 200.0, "sweep_time": 10.0}, "reference.sweep_time"),
    ],
)  # fmt: skip
def test_references_are_bounded_by_the_sample_time(reference: dict, key: str) -> None:
    ts = 1e-2 if reference.get("ramp_time") == 0.04 or reference.get("f0") else 1e-4
    with pytest.raises(ConfigError) as info:
        parse_study({"study": {"name": "r"}, "reference": reference,
                     "simulation": {"duration": 10.0, "sample_time": ts}})  # fmt: skip
    assert info.value.key == key, str(info.value)


@pytest.mark.parametrize(
    "ref",
    [
        ChirpReference(sweep_time=1e-6),
        ChirpReference(sweep_time=5e-324),
        TrapezoidReference(ramp_time=1e-9, corner_time=1e-10, hold_time=0.0),
        TrapezoidReference(ramp_time=1e-300, corner_time=1e-301, hold_time=0.0),
    ],
)
def test_the_preview_estimates_its_size_before_allocating(ref: ReferenceModel) -> None:
    tracemalloc.start()
    try:
        with pytest.raises(ConfigError, match="limit of 4 GiB") as info:
            ref.events(10.0)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert info.value.key == "reference" and peak < 16 << 20


@pytest.mark.parametrize(
    ("section", "key"),
    [
        ({"plant": {"valve_order": True}}, "plant.valve_order"),
        ({"plant": {"valve_order": 1.0}}, "plant.valve_order"),
        ({"sensors": {"encoder_resolution": 1e-20}}, "sensors.encoder_resolution"),
        ({"sensors": {"speed": "difference", "omega_noise": 0.1}}, "sensors.omega_noise"),
        ({"search": {"stabc": {"c": {"low": True, "high": 2.0}}}}, "search.stabc.c"),
        ({"search": {"stabc": {"c": {"low": 1.0, "high": 2.0, "log": 1}}}}, "search.stabc.c"),
    ],
)
def test_strict_types_and_settings_without_effect(section: dict, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_study({"study": {"name": "t", "controllers": ["stabc"]}, **section})
    assert info.value.key == key, str(info.value)


@pytest.mark.parametrize("target", ["/dev/zero", "/dev/urandom", "fifo", "dir", "big"])
def test_key_files_are_small_regular_files(tmp_path: Path, target: str) -> None:
    paths = {"fifo": tmp_path / "k.fifo", "dir": tmp_path, "big": tmp_path / "big.key"}
    os.mkfifo(paths["fifo"])
    paths["big"].write_bytes(b"k" * 5000)
    p = str(paths.get(target, target))
    with pytest.raises(ConfigError) as info:
        signing_key(p, {})
    assert info.value.key == "key_file" and p in str(info.value)
    assert ("above the limit" if target == "big" else "not a regular file") in str(info.value)
    ok = tmp_path / "ok.key"
    ok.write_bytes(b"0123456789abcdef\n")
    assert signing_key(ok, {}) == b"0123456789abcdef"


@given(
    q=st.floats(min_value=5e-324, max_value=0.1),
    x=st.floats(min_value=-1e6, max_value=1e6),  # beyond any plant's divergence limit
)
@settings(max_examples=300, deadline=None, derandomize=True)
def test_an_accepted_encoder_resolution_quantises_within_half_a_step(q: float, x: float) -> None:
    """θ/q is rounded through an int64 in the kernel: an accepted q never wraps it."""
    try:
        Sensors(encoder_resolution=q)
    except ValidationError:
        return
    assert abs(quantise(x, q) - x) <= 0.5 * q * (1.0 + 1e-9) + 4.0 * math.ulp(x)
