"""Study files (SPEC §7): the schema, and one-line errors that name the file and key path."""

from __future__ import annotations

import json
import math
import string
import types
import typing
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ehstune.controllers import names
from ehstune.errors import ConfigError
from ehstune.study import Study, load_study, parse_study

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "studies" / "paper.toml"

SECTIONS = ("study", "simulation", "reference", "plant", "uncertainty", "objectives")


def _error(data: dict[str, Any]) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        parse_study(data, "s.toml")
    return info.value


def test_paper_study_is_the_papers_case() -> None:
    s = load_study(PAPER)
    assert s.name == "paper"
    sim = s.simulation
    assert (sim.duration, sim.sample_time, sim.substeps, sim.n_steps) == (10.0, 1e-4, 1, 100_000)
    assert (s.reference.kind, s.reference.amplitude_deg, s.reference.frequency) == (
        "sine",
        17.0,
        10.0,
    )
    assert s.plant.u_max == 10.0 and s.plant == type(s.plant)()
    scen = s.scenario_set()
    assert len(scen) == 1
    assert scen.record(0) == {
        "leakage_scale": 1.0, "friction": 50.0, "delta_f_before": 0.5, "delta_f_after": -0.5,
        "switch_time": 5.0, "relative": {}, "source": "fixed",
    }  # fmt: skip


def test_minimal_study_takes_defaults() -> None:
    s = parse_study({"study": {"name": "m"}})
    assert s.simulation.duration == 10.0 and s.uncertainty.scenarios == 16
    assert s.study.controllers == list(names()) and s.objectives.aggregate == "max"
    assert names()[:2] == ("bsmc", "stabc")  # registration order, which seeds the samplers


def test_study_round_trips_through_json() -> None:
    s = load_study(PAPER)
    again = parse_study(json.loads(json.dumps(s.model_dump(mode="json", by_alias=True))))
    assert again == s


@pytest.mark.parametrize(
    ("data", "key", "fragment"),
    [
        # unknown keys, at every depth
        ({"simulaton": {}}, "simulaton", "unknown key"),
        ({"simulation": {"durations": 1.0}}, "simulation.durations", "unknown key"),
        (
            {"uncertainty": {"fixed": [{}, {"frictoin": 1.0}]}},
            "uncertainty.fixed[1].frictoin",
            "unknown key",
        ),
        ({"plant": {"Beta": 1e9}}, "plant.Beta", "unknown key"),
        # wrong types (TOML values are never coerced)
        ({"simulation": {"duration": "ten"}}, "simulation.duration", "valid number"),
        ({"simulation": {"substeps": 2.0}}, "simulation.substeps", "valid integer"),
        ({"uncertainty": {"corners": 1}}, "uncertainty.corners", "valid boolean"),
        ({"reference": {"kind": "square"}}, "reference.kind", "'sine'"),
        # out of range
        ({"simulation": {"sample_time": -1e-4}}, "simulation.sample_time", "greater than 0"),
        ({"simulation": {"sample_time": 20.0}}, "simulation.sample_time", "below duration"),
        ({"reference": {"amplitude_deg": 90.0}}, "reference.amplitude_deg", "45"),
        ({"plant": {"Pr": 2e7}}, "plant.Pr", "below Ps"),
        ({"plant": {"A": math.inf}}, "plant.A", "finite"),
        ({"uncertainty": {"leakage_scale": [2.0, 1.0]}}, "uncertainty.leakage_scale", "low"),
        ({"uncertainty": {"relative": {"beta": 0.95}}}, "uncertainty.relative.beta", "0.9"),
        (
            {"uncertainty": {"fixed": [{"delta_f_before": -1.0}]}},
            "uncertainty.fixed[0].delta_f_before",
            "greater than -1",
        ),
        ({"search": {"stabc": {"lambda": [2.0, 1.0]}}}, "search.stabc.lambda", "low bound"),
    ],
)
def test_invalid_values_name_the_key(data: dict[str, Any], key: str, fragment: str) -> None:
    err = _error({"study": {"name": "t"}, **data})
    assert err.key == key
    assert err.source == "s.toml"
    text = str(err)
    assert text.startswith(f"s.toml: {key}: ") and fragment in text
    assert "\n" not in text


def test_missing_name() -> None:
    assert _error({}).key == "study"
    assert _error({"study": {}}).key == "study.name"
    assert _error({"study": {"name": "a b"}}).key == "study.name"


def test_load_errors_name_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[study]\nname = "x"\n[simulation]\nduration = -1.0\n')
    with pytest.raises(ConfigError, match=r"bad\.toml: simulation\.duration: .*greater than 0"):
        load_study(bad)
    broken = tmp_path / "broken.toml"
    broken.write_text('[study\nname = "x"\n')
    with pytest.raises(ConfigError, match=r"broken\.toml: invalid TOML") as info:
        load_study(broken)
    assert "\n" not in str(info.value)
    with pytest.raises(ConfigError, match=r"missing\.toml: cannot read study file"):
        load_study(tmp_path / "missing.toml")


_ident = st.text(string.ascii_lowercase + "_", min_size=1, max_size=12)


@settings(max_examples=60, deadline=None)
@given(section=st.sampled_from(SECTIONS), name=_ident, value=st.integers() | st.text(max_size=5))
def test_property_unknown_keys_are_named(section: str, name: str, value: object) -> None:
    ann = Study.model_fields[section].annotation
    if typing.get_origin(ann) in (typing.Union, types.UnionType):
        ann = typing.get_args(ann)[0]  # [reference] without a kind: its first kind, the sine
    known = set(ann.model_fields)  # type: ignore[union-attr]
    if name in known:
        return
    data: dict[str, Any] = {"study": {"name": "p"}}
    data.setdefault(section, {})[name] = value
    err = _error(data)
    assert (err.key, err.message) == (f"{section}.{name}", "unknown key")
    assert str(err) == f"s.toml: {section}.{name}: unknown key"


@settings(max_examples=60, deadline=None)
@given(
    duration=st.floats(0.01, 100.0),
    steps=st.integers(2, 100_000),
    substeps=st.integers(1, 64),
    amp=st.floats(0.1, 45.0),
)
def test_property_valid_values_are_kept(
    duration: float, steps: int, substeps: int, amp: float
) -> None:
    ts = duration / steps
    s = parse_study(
        {
            "study": {"name": "p"},
            "simulation": {"duration": duration, "sample_time": ts, "substeps": substeps,
                           "t_skip": 0.0},
            "reference": {"amplitude_deg": amp},
        }
    )  # fmt: skip
    assert (s.simulation.duration, s.simulation.sample_time) == (duration, ts)
    assert s.simulation.substeps == substeps and s.reference.amplitude_deg == amp
    assert s.simulation.n_steps == steps


@settings(max_examples=60, deadline=None)
@given(
    key=st.sampled_from(
        [("simulation", "sample_time"), ("simulation", "duration"), ("plant", "I"),
         ("plant", "beta"), ("reference", "frequency"), ("reference", "amplitude_deg")]
    ),
    value=st.floats(max_value=0.0, allow_nan=False) | st.floats(min_value=1e10, max_value=1e300),
)  # fmt: skip
def test_property_out_of_range_values_are_named(key: tuple[str, str], value: float) -> None:
    section, name = key
    if section == "plant" and value > 0:
        return  # any positive mass or bulk modulus is admissible
    err = _error({"study": {"name": "p"}, section: {name: value}})
    assert err.key == f"{section}.{name}"
    assert str(err).startswith(f"s.toml: {section}.{name}: ") and "\n" not in str(err)


def test_an_error_shows_the_offending_value_once() -> None:
    with pytest.raises(ConfigError) as err:
        parse_study({"study": {"name": "x"}, "objectives": {"aggregate": "p95"}})
    msg = str(err.value)
    assert msg.count("'p95'") == 1, msg
    assert msg.startswith("objectives.aggregate: ")
    with pytest.raises(ConfigError) as err:  # a plain type error still shows what it got
        parse_study({"study": {"name": "x", "seed": "one"}})
    assert "(got 'one')" in str(err.value)
