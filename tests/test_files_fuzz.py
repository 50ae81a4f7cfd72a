"""Hostile file inputs of ``export`` and ``verify``: one-line errors, never a traceback, and
nothing written outside the target."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ehstune.cli import main
from ehstune.deploy.exportdir import export_from_gains
from ehstune.study import parse_study

SMALL = {
    "study": {"name": "fuzz", "seed": 0, "controllers": ["stabc"]},
    "simulation": {"duration": 0.1, "t_skip": 0.02},
    "uncertainty": {
        "scenarios": 0,
        "fixed": [
            {"leakage_scale": 1.0, "friction": 0.0, "delta_f_before": 0.0, "delta_f_after": 0.0}
        ],
    },
}
SMALL_TOML = """[study]
name = "fuzz"
controllers = ["stabc"]
[simulation]
duration = 0.1
t_skip = 0.02
[uncertainty]
scenarios = 0
[[uncertainty.fixed]]
leakage_scale = 1.0
friction = 0.0
delta_f_before = 0.0
delta_f_after = 0.0
"""
GAINS = {"c": 200.0, "k1": 200.0, "eta1": 80.0, "eta2": 2e5, "eta3": 2e7, "lambda": 1.5}

JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda kids: (
        st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4)
    ),
    max_leaves=12,
)
HOSTILE_TEXTS = [
    '{"c": ' + "1" * 5000 + "}",  # beyond Python's int-from-string limit
    '{"c": ' + "[" * 100_000 + "]" * 100_000 + "}",  # nesting beyond the recursion limit
    '{"schema_version": 1, "gains": ' + "[" * 50_000 + "]" * 50_000 + "}",
    " " * (1 << 21) + "{}",  # larger than any gains file
    "\x00\xff\xfe",
    '{"c": NaN, "k1": Infinity}',
    "[]",
    '{"schema_version": true}',
]


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("fz")
    (tmp / "g.json").write_text(json.dumps(GAINS))
    (tmp / "small.toml").write_text(SMALL_TOML)
    export_from_gains(tmp / "g.json", "stabc", tmp / "export", study=parse_study(SMALL))
    return tmp


def _check_export(base: Path, work: Path, text: str, capsys: Any) -> None:
    src = work / "in.json"
    src.write_text(text, encoding="utf-8", errors="surrogatepass")
    out = work / "out"
    rc = main(["export", "--gains", str(src), "--controller", "stabc", "--study",
               str(base / "small.toml"), "--out", str(out)])  # fmt: skip
    err = capsys.readouterr().err.strip()
    if rc == 0:  # valid gains after all: a whole export
        assert (out / "ehstune-export.json").is_file()
        shutil.rmtree(out)
    else:
        assert rc == 2 and "\n" not in err and "Traceback" not in err and "error:" in err, err
        assert not out.exists()
    assert sorted(p.name for p in work.iterdir()) == ["in.json"]  # nothing else written


@pytest.mark.parametrize("text", HOSTILE_TEXTS, ids=range(len(HOSTILE_TEXTS)))
def test_hostile_gains_files_give_one_line_errors(
    base: Path, tmp_path: Path, text: str, capsys: Any
) -> None:
    _check_export(base, tmp_path, text, capsys)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=JSON)
def test_fuzzed_gains_files_never_trace_back(
    base: Path, tmp_path_factory: pytest.TempPathFactory, data: Any, capsys: Any
) -> None:
    work = tmp_path_factory.mktemp("w")
    _check_export(base, work, json.dumps(data), capsys)


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(edit=st.sampled_from(["replace", "set"]), key=st.text(max_size=6), value=JSON)
def test_fuzzed_export_gains_json_fails_verify_cleanly(
    base: Path, tmp_path_factory: pytest.TempPathFactory, edit: str, key: str, value: Any,
    capsys: Any,
) -> None:  # fmt: skip
    d = tmp_path_factory.mktemp("v") / "e"
    shutil.copytree(base / "export", d)
    data = json.loads((d / "gains.json").read_text())
    if edit == "replace":
        data = value
    else:
        data[key or "gains"] = value
    (d / "gains.json").write_text(json.dumps(data))
    rc = main(["verify", str(d), "--samples", "100"])
    out = capsys.readouterr()
    assert rc == 1 and "Traceback" not in out.err
    assert "FAIL  gains file" in out.out
