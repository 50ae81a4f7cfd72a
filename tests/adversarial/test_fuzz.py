"""Hypothesis fuzzing of every command's file inputs: study TOML, flat gains JSON, the files of a
results directory and an export directory's gains.json. Whatever the bytes, the command exits
0 or 2 (verify: 0, 1 or 2) with one line on stderr for an error, no traceback, no hang, nothing
written outside the workspace's allowed paths and nothing lost."""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ehstune.controllers import names as controller_names
from ehstune.deploy.gainsfile import canonical_json

from .harness import Result, Tally, run_case
from .workspace import STUDY_TOML

R = "results/adv"
E = "export/stabc"
FUZZ = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    derandomize=True,
)

HOSTILE_TOML = [
    "nan", "inf", "-inf", "1e999", "9" * 5000, str(2**64), "-0.0", "0", "1e-30", "1e300",
    '"\\n"', '""', "[]", "{}", "[" * 40 + "]" * 40, "true", '"x"', "1979-05-27T07:32:00Z",
]  # fmt: skip
JSON_SCALARS = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**80), max_value=2**80)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8)
)
JSON_VALUES = st.recursive(
    JSON_SCALARS,
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=8,
)


@contextmanager
def workspace(pristine: Path) -> Iterator[Path]:
    with tempfile.TemporaryDirectory(prefix="adv-fuzz-") as tmp:
        ws = Path(tmp) / "ws"
        shutil.copytree(pristine, ws, symlinks=True)
        yield ws


def _judge(res: Result, tally: Tally) -> None:
    tally.add(res, None)
    assert not res.problems, res.describe()


@st.composite
def study_texts(draw: st.DrawFn) -> bytes:
    """The valid study with some values replaced by hostile ones, or bytes inserted/cut."""
    lines = STUDY_TOML.splitlines()
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(lines) - 1))
        if "=" in lines[i]:
            key = lines[i].split("=")[0]
            lines[i] = key + "= " + draw(st.sampled_from(HOSTILE_TOML))
    data = "\n".join(lines).encode()
    if draw(st.booleans()):
        pos = draw(st.integers(0, len(data)))
        data = data[:pos] + draw(st.binary(max_size=6)) + data[pos:]
    if draw(st.integers(0, 5)) == 0:
        data = data[: draw(st.integers(0, len(data)))]
    return data


@FUZZ
@given(text=study_texts())
def test_fuzz_study_file(text: bytes, pristine: Path, tally: Tally) -> None:
    with workspace(pristine) as ws:
        (ws / "fz.toml").write_bytes(text)
        _judge(run_case(["bounds", str(ws / "fz.toml")], ws, "any", timeout=60), tally)


@FUZZ
@given(
    data=st.dictionaries(
        st.sampled_from(["c", "k1", "eta1", "eta2", "eta3", "lambda", "eps", "x"]),
        JSON_VALUES,
        max_size=6,
    )
    | JSON_VALUES,
    raw=st.booleans(),
)
def test_fuzz_gains_file(data: Any, raw: bool, pristine: Path, tally: Tally) -> None:
    with workspace(pristine) as ws:
        text = json.dumps(data)
        if raw:  # the same value inside a structurally broken document
            text = text[: max(1, len(text) // 2)]
        (ws / "fz.json").write_text(text, encoding="utf-8")
        argv = ["simulate", str(ws / "study.toml"), "--controller", "stabc", "--gains"]
        _judge(run_case([*argv, str(ws / "fz.json")], ws, "any", timeout=60), tally)


def _edit(doc: Any, path: list[int], value: Any) -> Any:
    """Replace the node reached by the index choices in ``path`` with ``value``."""
    if not path or not isinstance(doc, dict | list) or not doc:
        return value
    keys = list(doc) if isinstance(doc, dict) else list(range(len(doc)))
    k = keys[path[0] % len(keys)]
    doc[k] = _edit(doc[k], path[1:], value)
    return doc


@FUZZ
@given(
    target=st.sampled_from(["study.json", "trials.parquet", "scenarios.parquet"]),
    path=st.lists(st.integers(0, 50), max_size=5),
    value=JSON_VALUES,
    flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), max_size=6),
)
def test_fuzz_results_dir(
    target: str, path: list[int], value: Any, flips: list[tuple[float, int]], pristine: Path,
    tally: Tally
) -> None:  # fmt: skip
    with workspace(pristine) as ws:
        p = ws / R / target
        if target == "study.json":
            p.write_text(json.dumps(_edit(json.loads(p.read_text()), path, value)))
        else:
            b = bytearray(p.read_bytes())
            for pos, x in flips or [(0.5, 0xFF)]:
                b[int(pos * len(b))] ^= x
            p.write_bytes(bytes(b))
        argv = ["worst", str(ws / R), "--popsize", "1", "--maxiter", "1"]
        allow = tuple(f"{R}/worst_{c}.json" for c in controller_names())
        _judge(run_case(argv, ws, "any", allow=allow, timeout=60), tally)


@pytest.mark.slow
@settings(
    max_examples=20,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    derandomize=True,
)
@given(path=st.lists(st.integers(0, 50), min_size=1, max_size=4), value=JSON_VALUES,
       reseal=st.booleans())  # fmt: skip
def test_fuzz_export_gains(
    path: list[int], value: Any, reseal: bool, pristine: Path, tally: Tally
) -> None:
    with workspace(pristine) as ws:
        p = ws / E / "gains.json"
        doc = _edit(json.loads(p.read_text()), path, value)
        if reseal and isinstance(doc, dict):  # anyone can re-seal an edited file
            body = {k: v for k, v in doc.items() if k != "sha256"}
            try:
                doc["sha256"] = hashlib.sha256(canonical_json(body)).hexdigest()
            except (TypeError, ValueError):
                pass
        p.write_text(json.dumps(doc))
        argv = ["export", "--gains", str(p), "--controller", "stabc", "--out", "out"]
        _judge(run_case(argv, ws, "any", allow=("out",), timeout=120), tally)
