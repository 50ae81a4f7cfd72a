"""Input limits (issue 10, items 7-8): the safe reader, plant ranges, study names, memory
estimates, search options and the escaping of user strings in reports."""

from __future__ import annotations

import math
import os
import tracemalloc
from pathlib import Path

import pytest

from ehstune.analysis.bounds import estimate_bounds
from ehstune.analysis.stability import assess, estimate_study_bounds
from ehstune.analysis.worst import WorstOptions
from ehstune.controllers import get as get_controller
from ehstune.errors import ConfigError, InputFileError
from ehstune.gainsio import resolve_gains
from ehstune.inputfiles import read_json, read_toml
from ehstune.report.escape import user_html
from ehstune.report.render import _md_text
from ehstune.sim.metrics import METRIC_NAMES
from ehstune.sim.plant import PLANT_RANGES, PlantParams
from ehstune.sim.simulation import simulate_study
from ehstune.study import load_study, parse_study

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
    md = _md_text(frag)
    assert "\n" not in md and "<script>" not in md and "\\<script\\>" in md
    assert "\\[x\\](javascript:1)" in md and "\\|" in md and "\\&amp;" in md
    assert md.startswith("Study **s**: ok ")
