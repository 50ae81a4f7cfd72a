"""Numbers and sizes at the edge (issue 19, item 4; key files of item 6), through the real CLI:
overrides validated like the file, the worker cap, gains at the float range's end, reference
previews too fine to sample, key files that are FIFOs or devices, bools for integers and
settings without effect. Every case must be a one-line error (exit 2) naming the key or flag,
quickly, with nothing written; hypothesis draws the numbers of the edge cases."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ehstune.tune.capacity import max_workers

from .harness import Result, Tally, run_case

#: A small study (the adversarial suite's grid) with every section a case may replace.
BASE = """\
[study]
name = "edge"
trials = 2
population = 2
controllers = ["stabc"]

[simulation]
duration = 0.05
sample_time = 1e-4
t_skip = 0.01

[uncertainty]
scenarios = 2
"""
MODERATE = {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e5, "eta3": 1e7, "lambda": 1.0475}
EDGE = settings(
    max_examples=12,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    derandomize=True,
)


def _study(root: Path, extra: str = "") -> str:
    p = root / "edge.toml"
    p.write_text(BASE + extra, encoding="utf-8")
    return str(p)


def _clean_error(
    tally: Tally, argv: Sequence[str], root: Path, fragment: str, timeout: float = 60.0
) -> Result:
    """Run ``argv`` and require exit 2, one line containing ``fragment``, nothing written."""
    res = run_case(argv, root, "error", (), timeout)
    tally.add(res, None)
    assert not res.problems and res.outcome == "clean error", res.describe()
    assert fragment in res.stderr, res.stderr
    return res


# ---- command-line overrides ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("flags", "fragment"),
    [
        (["--trials", "10000000000"], "--trials: Input should be less than or equal to 1000000"),
        (["--trials", "1000001"], "--trials: Input should be less than or equal to 1000000"),
        (["--workers", "100000"], "--workers: must be <= "),
    ],
)
def test_tune_overrides_are_validated_like_the_file(
    tmp_path: Path, tally: Tally, flags: list[str], fragment: str
) -> None:
    s = _study(tmp_path)
    _clean_error(tally, ["tune", s, "--results", "tuned", "--quiet", *flags], tmp_path, fragment)
    assert not (tmp_path / "tuned").exists()


def test_workers_one_above_the_cap_are_refused_before_starting(
    tmp_path: Path, tally: Tally
) -> None:
    limit, why = max_workers()
    s = _study(tmp_path)
    res = _clean_error(
        tally,
        ["tune", s, "--results", "tuned", "--workers", str(limit + 1)],
        tmp_path,
        f"--workers: must be <= {limit} on this machine ({why}; got {limit + 1})",
    )
    assert res.stdout == ""


# ---- gains at the end of the float range -------------------------------------------------


@given(
    name=st.sampled_from(sorted(MODERATE)),
    value=st.sampled_from([1e19, 1e100, 1e300, 1e308, 1.7976931348623157e308]),
)
@EDGE
def test_huge_gains_are_one_line_errors(
    tmp_path: Path, tally: Tally, name: str, value: float
) -> None:
    s = _study(tmp_path)
    g = tmp_path / "g.json"
    g.write_text(json.dumps({**MODERATE, name: value}), encoding="utf-8")
    for argv in (
        ["bounds", s, "--gains", str(g)],
        ["export", "--gains", str(g), "--controller", "stabc", "--study", s, "--out", "x"],
    ):
        _clean_error(tally, argv, tmp_path, f"g.json: {name}: Input should be less than or equal")
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(
    "gains",
    [
        {"eta2": 1e-300, "eta3": 1e-10},  # eps = 5e289
        {"eta2": 1e-310, "eta3": 1e15},  # eps overflows
    ],
)
def test_a_derived_gain_out_of_range_is_one_line(
    tmp_path: Path, tally: Tally, gains: dict[str, float]
) -> None:
    s = _study(tmp_path)
    g = tmp_path / "g.json"
    g.write_text(json.dumps({**MODERATE, **gains}), encoding="utf-8")
    _clean_error(tally, ["bounds", s, "--gains", str(g)], tmp_path, "eps = eta3/(2*eta2) must be")


def test_the_largest_accepted_gains_give_a_fails_verdict(tmp_path: Path, tally: Tally) -> None:
    """λ = 1e6, ε tiny: the paper bound underflows its denominator; the check fails, no
    traceback."""
    s = _study(tmp_path)
    g = tmp_path / "g.json"
    gains = {**MODERATE, "eta2": 1e15, "eta3": 1e-300, "lambda": 1e6}
    g.write_text(json.dumps(gains), encoding="utf-8")
    res = run_case(["bounds", s, "--gains", str(g), "--json"], tmp_path, "ok")
    tally.add(res, None)
    assert res.outcome == "ok" and not res.problems, res.describe()
    paper = json.loads(res.stdout)["assessments"][0]["checks"]["paper"]
    assert paper["ok"] is False and paper["margin"] is None and "bound inf" in paper["detail"]


# ---- reference previews ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("section", "key"),
    [
        ('kind = "trapezoid"\nramp_time = 1e-9\ncorner_time = 1e-10', "reference.corner_time"),
        ('kind = "trapezoid"\nramp_time = 1e-300\ncorner_time = 1e-301', "reference.corner_time"),
        ('kind = "trapezoid"\nramp_time = 3e-4\ncorner_time = 1e-4', "reference.corner_time"),
        ('kind = "chirp"\nsweep_time = 1e-6', "reference.sweep_time"),
        ('kind = "chirp"\nsweep_time = 5e-324', "reference.sweep_time"),
        ('kind = "chirp"\nf0 = 999.0\nf1 = 1000.0\nsweep_time = 1e-3', "reference.sweep_time"),
    ],
)
def test_references_too_fast_to_sample_are_refused(
    tmp_path: Path, tally: Tally, section: str, key: str
) -> None:
    s = _study(tmp_path, "\n[reference]\n" + section + "\n")
    for cmd in ("bounds", "simulate"):
        argv = [cmd, s] + (
            ["--controller", "stabc", "--gains", "paper"] if cmd == "simulate" else []
        )
        _clean_error(tally, argv, tmp_path, f"edge.toml: {key}: ", timeout=30.0)


@given(corner=st.floats(min_value=1e-300, max_value=0.01).map(lambda x: float(f"{x:.3g}")))
@EDGE
def test_a_trapezoid_is_accepted_exactly_when_sampled_four_times(
    tmp_path: Path, tally: Tally, corner: float
) -> None:
    s = _study(tmp_path, f'\n[reference]\nkind = "trapezoid"\nramp_time = {3 * corner!r}\n'
                         f"corner_time = {corner!r}\nhold_time = 0.0\n")  # fmt: skip
    res = run_case(["bounds", s], tmp_path, "any", (), 60.0)
    tally.add(res, None)
    assert not res.problems, res.describe()
    if corner >= 2e-4:
        assert res.outcome == "ok", res.describe()
    else:
        assert res.outcome == "clean error" and "reference.corner_time" in res.stderr


# ---- key files ---------------------------------------------------------------------------


def _key_files(root: Path) -> dict[str, str]:
    fifo = root / "key.fifo"
    os.mkfifo(fifo)
    big = root / "big.key"
    big.write_bytes(b"k" * 5000)
    return {
        "/dev/zero": "not a regular file",
        "/dev/urandom": "not a regular file",
        "/dev/null": "not a regular file",
        str(fifo): "not a regular file",
        str(root): "not a regular file",
        str(big): "above the limit of 4096 bytes",
    }


@pytest.mark.parametrize("command", ["verify", "export"])
def test_key_files_that_are_not_small_regular_files(
    tmp_path: Path, tally: Tally, command: str
) -> None:
    s = _study(tmp_path)
    g = tmp_path / "g.json"
    g.write_text(json.dumps(MODERATE), encoding="utf-8")
    for key, why in _key_files(tmp_path).items():
        argv = (
            ["verify", str(tmp_path / "nothing"), "--key-file", key]
            if command == "verify"
            else ["export", "--gains", str(g), "--controller", "stabc", "--study", s,
                  "--out", "x", "--key-file", key]
        )  # fmt: skip
        res = _clean_error(tally, argv, tmp_path, f"--key-file: cannot read {key}: ", timeout=20.0)
        assert why in res.stderr, res.stderr
    assert not (tmp_path / "x").exists()


# ---- strict types and settings without effect --------------------------------------------


@given(
    key=st.sampled_from(
        [
            ("plant", "valve_order"),
            ("sensors", "delay_samples"),
            ("simulation", "substeps"),
            ("uncertainty", "scenarios"),
            ("report", "target_samples"),
        ]
    ),
    value=st.sampled_from(["true", "false", "1.0", "2.0"]),
)
@EDGE
def test_no_bool_or_float_for_an_integer(
    tmp_path: Path, tally: Tally, key: tuple[str, str], value: str
) -> None:
    section, name = key
    text = BASE.replace("[uncertainty]\nscenarios = 2\n", "[uncertainty]\n")
    header = f"[{section}]\n"
    if header in text:  # a table is declared once: the key goes into the existing one
        text = text.replace(header, f"{header}{name} = {value}\n")
    else:
        text += f"\n{header}{name} = {value}\n"
    p = tmp_path / "edge.toml"
    p.write_text(text, encoding="utf-8")
    _clean_error(tally, ["bounds", str(p)], tmp_path, f"edge.toml: {section}.{name}: ")


@pytest.mark.parametrize(
    ("section", "fragment"),
    [
        (
            '[sensors]\nspeed = "difference"\nomega_noise = 0.1',
            "sensors.omega_noise: has no effect",
        ),
        ("[sensors]\nencoder_resolution = 1e-20", "sensors.encoder_resolution: must be 0"),
        ("[sensors]\nencoder_resolution = 5e-324", "sensors.encoder_resolution: must be 0"),
        ("[search.stabc]\nlambda = {low = true, high = 2.0}", "search.stabc.lambda: "),
        ('[search.stabc]\nlambda = {low = 1.0, high = "3"}', "search.stabc.lambda: "),
        ("[search.stabc]\neta3 = [1e5, 1e19]", "search.stabc.eta3: the gain must be <= 1e+18"),
    ],
)
def test_settings_without_effect_or_out_of_range_are_refused(
    tmp_path: Path, tally: Tally, section: str, fragment: str
) -> None:
    s = _study(tmp_path, "\n" + section + "\n")
    _clean_error(tally, ["bounds", s], tmp_path, fragment)
