"""Fuzzed study files: malformed, mistyped or out-of-range TOML → exit 2, one line, no output."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ehstune.cli import main

VALID = {
    "study": {"name": "fz", "trials": 3, "population": 2, "seed": 1},
    "simulation": {"duration": 0.1, "sample_time": 1e-4, "substeps": 1, "t_skip": 0.01},
    "reference": {"amplitude_deg": 17.0, "frequency": 10.0},
    "plant": {"u_max": 10.0, "beta": 1.25e9},
    "uncertainty": {"scenarios": 2, "delta_f": [-0.5, 0.5], "sampling": "sobol"},
    "objectives": {"aggregate": "max"},
    "stability": {"constraint": "lmi", "safety": 1.5},
    "search": {"stabc": {"eta2": [1e3, 1e7, "log"]}, "bsmc": {"k2": 0.0}},
}

#: (section, key, invalid values): each value is out of range or of the wrong type.
BAD_VALUES: list[tuple[str, str, list[object]]] = [
    ("study", "name", ["", "has space", 5, "x" * 80]),
    ("study", "trials", [0, -3, 1.5, "10", True]),
    ("study", "population", [1, 0, "a"]),
    ("study", "seed", [-1, 2**40, 0.5]),
    ("study", "sampler", ["cmaes", 3]),
    ("study", "controllers", [[], ["pid"], ["bsmc", "bsmc"], "bsmc"]),
    ("simulation", "duration", [0.0, -1.0, "10", 1e9, True]),
    ("simulation", "sample_time", [0.0, -1e-4, 1.0, "1e-4"]),
    ("simulation", "substeps", [0, 1.5, 1000]),
    ("simulation", "t_skip", [-0.1, 5.0]),
    ("reference", "amplitude_deg", [0.0, -17.0, 400.0, "17"]),
    ("reference", "frequency", [0.0, -10.0]),
    ("plant", "u_max", [0.0, -10.0, "10"]),
    ("plant", "beta", [0.0, -1.0, [1.0]]),
    ("uncertainty", "scenarios", [-1, 1.5, 10**7]),
    ("uncertainty", "delta_f", [[0.5, -0.5], [0.0], [-2.0, 0.0], "wide", [0, 1, 2]]),
    ("uncertainty", "sampling", ["grid", 1]),
    ("objectives", "aggregate", ["median", "cvar:1.5", "cvar:x", 3]),
    ("objectives", "names", [[], ["speed"], "rms_error_deg"]),
    ("stability", "constraint", ["strict", 1]),
    ("stability", "safety", [0.5, -1.0, "1.5"]),
    ("stability", "delta2", [-1.0, "big"]),
]


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def _dump(d: dict[str, dict[str, object]]) -> str:
    lines = []
    for sec, body in d.items():
        scalars = {k: v for k, v in body.items() if not isinstance(v, dict)}
        lines.append(f"[{sec}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in scalars.items()]
        for k, v in body.items():
            if isinstance(v, dict):
                lines.append(f"[{sec}.{k}]")
                lines += [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


def _bad_value() -> st.SearchStrategy[str]:
    def make(choice: tuple[str, str, list[object]], idx: int) -> str:
        sec, key, values = choice
        d = {s: dict(b) for s, b in VALID.items()}
        d[sec][key] = values[idx % len(values)]
        return _dump(d)

    return st.builds(make, st.sampled_from(BAD_VALUES), st.integers(0, 10))


def _unknown_key() -> st.SearchStrategy[str]:
    def make(sec: str, key: str) -> str:
        d = {s: dict(b) for s, b in VALID.items()}
        d[sec]["zz_" + key] = 1
        return _dump(d)

    ident = st.text("abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=8)
    return st.builds(make, st.sampled_from([s for s in VALID if s != "search"]), ident)


def _malformed() -> st.SearchStrategy[str]:
    def make(cut: int, junk: str) -> str:
        text = _dump(VALID)
        cut = cut % len(text)
        return text[:cut] + "\n[[[" + junk + " = = \n" + text[cut:]

    return st.builds(make, st.integers(0, 10_000), st.text(max_size=10))


def _missing_name() -> st.SearchStrategy[str]:
    d = {s: dict(b) for s, b in VALID.items()}
    del d["study"]["name"]
    return st.just(_dump(d))


@settings(
    max_examples=240, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(text=st.one_of(_bad_value(), _unknown_key(), _malformed(), _missing_name()))
def test_bad_study_files_exit_2(text: str, capsys: pytest.CaptureFixture[str]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bad.toml"
        path.write_text(text, encoding="utf-8")
        results = Path(tmp) / "results"
        code = main(["tune", str(path), "--results", str(results), "--quiet", "--trials", "1"])
        out, err = capsys.readouterr()
        assert code == 2, (text, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in err, err
        assert "bad.toml" in lines[0]
        assert not results.exists() or not any(results.rglob("*"))


def test_valid_base_is_valid() -> None:
    """The fuzzer's base document is valid, so each mutation is what makes it fail."""
    import tomllib

    from ehstune.study import parse_study

    parse_study(tomllib.loads(_dump(VALID)))
