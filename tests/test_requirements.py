"""The [requirements] and [validation] sections: defaults from [report], validation, dumps."""

from __future__ import annotations

from typing import Any

import pytest

from ehstune.errors import ConfigError
from ehstune.study import load_study, parse_study


def _with(**sections: Any) -> dict[str, Any]:
    d = load_study("studies/quickstart.toml").model_dump(mode="json", by_alias=True)
    d.update(sections)
    return d


def test_defaults_come_from_the_report_section() -> None:
    d = _with(report={"max_saturation": 0.4, "max_rail_reversal_hz": 50.0, "tie_tolerance": 0.1})
    r = parse_study(d).effective_requirements()
    assert r.limits == {"saturation": 0.4, "rail_reversal_hz": 50.0}
    assert (r.minimise, r.statistic, r.tie_tolerance) == ("rms_error_deg", "max", 0.1)


def test_given_limits_replace_the_defaults() -> None:
    req = {"limits": {"hf_power": 5.0, "max_error_deg": 2.0}, "minimise": "hf_power"}
    r = parse_study(_with(requirements=req)).effective_requirements()
    assert r.limits == {"hf_power": 5.0, "max_error_deg": 2.0} and r.minimise == "hf_power"


def test_the_resolution_is_one_encoder_count_of_an_angle() -> None:
    import math

    assert parse_study(_with()).effective_requirements().resolution == 0.0  # exact encoder
    enc = parse_study(_with(sensors={"encoder_resolution": 4.848e-5})).effective_requirements()
    assert enc.resolution == pytest.approx(math.degrees(4.848e-5)) and enc.minimise.endswith("_deg")
    hf = _with(sensors={"encoder_resolution": 4.848e-5}, requirements={"minimise": "hf_power"})
    assert parse_study(hf).effective_requirements().resolution == 0.0  # not an angle
    given = _with(sensors={"encoder_resolution": 4.848e-5}, requirements={"resolution": 0.01})
    assert parse_study(given).effective_requirements().resolution == 0.01
    with pytest.raises(ConfigError):
        parse_study(_with(requirements={"resolution": -1.0}))


@pytest.mark.parametrize(
    ("section", "value", "key"),
    [
        ("requirements", {"limits": {"speed": 1.0}}, "requirements"),
        ("requirements", {"limits": {"saturation": -0.1}}, "requirements"),
        ("requirements", {"statistic": "median"}, "requirements"),
        ("requirements", {"minimise": "rail_reversal_hz"}, "requirements"),
        ("requirements", {"untrackable": "drop"}, "requirements.untrackable"),
        ("validation", {"scenarios": 4}, "validation.scenarios"),
        ("validation", {"top": 0}, "validation.top"),
        ("validation", {"bogus": 1}, "validation.bogus"),
    ],
)
def test_bad_values_name_their_key(section: str, value: Any, key: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_study(_with(**{section: value}))
    assert err.value.key.startswith(key)


def test_default_sections_are_not_dumped_and_given_ones_round_trip() -> None:
    plain = load_study("studies/quickstart.toml")
    dumped = plain.model_dump(mode="json", by_alias=True)
    assert "requirements" not in dumped and "validation" not in dumped
    given = parse_study(_with(requirements={"limits": {"hf_power": 5.0}}, validation={"seed": 9}))
    again = parse_study(given.model_dump(mode="json", by_alias=True))
    assert again == given and again.validation.seed == 9
