"""decision.json: round trip through the writer and the validated reader, and damaged files
(one-line errors naming the file)."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pandas as pd
import pytest
from test_decide import OBJS, ORDER, REQ, row

from ehstune.decide.choose import choose
from ehstune.decide.decisionfile import (
    DECISION_FILE,
    decision_record,
    read_decision,
    write_decision,
)
from ehstune.tune.resultsfiles import UnreadableFile


def a_decision():  # type: ignore[no-untyped-def]
    rows = [
        row("bsmc", 156, 0.102, 20.4, 0.478),
        row("pidf", 83, 0.087, 0.00024, 0.11, val_max_error_deg=math.inf),
        row("pidf", 90, 0.089, 0.001, 0.05, rep=1),
        row("stabc", 4, 0.05, 1.0, 0.7),
    ]
    gains = {("pidf", 83, 0): {"kp": 12.5, "ki": 0.0, "kd": 0.25}}
    d = choose(pd.DataFrame(rows), OBJS, REQ, ORDER, gains, {("pidf", 83, 0): {"rate": 3.0}})
    return replace(
        d,
        margins={"delay_samples": 2.0, "flow_gain_scale": None},
        validation={"scenarios": 256, "corners": 8, "seed": 123, "untrackable": 0},
        digest="abc",
    )


def test_round_trip(tmp_path: Path) -> None:
    d = a_decision()
    assert (d.controller, d.trial, d.verdict) == ("pidf", 83, "equivalent")
    p = write_decision(tmp_path, d)
    assert p == tmp_path / DECISION_FILE
    rec = json.loads(p.read_text())
    assert rec["schema_version"] == 1 and rec["controller"] == "pidf" and rec["trial"] == 83
    assert rec["gains"] == {"kp": 12.5, "ki": 0.0, "kd": 0.25}
    assert rec["validated"]["rms_error_deg"] == 0.087
    assert rec["replicates"]["count"] == 2 and rec["replicates"]["spread"] == [0.087, 0.089]
    assert rec["equivalent"] == [{"controller": "pidf", "trial": 90, "replicate": 1}]
    cand = {(c["controller"], c["trial"]): c for c in rec["candidates"]}
    assert cand[("bsmc", 156)]["dominated_by"] == {
        "controller": "pidf",
        "trial": 83,
        "replicate": 0,
    }
    assert cand[("stabc", 4)]["violations"] == [{"name": "saturation", "value": 0.7, "limit": 0.5}]
    back = read_decision(tmp_path)
    assert back is not None
    # non-finite numbers are written as null and read back as NaN
    assert math.isnan(back.candidate(("pidf", 83, 0)).validated["max_error_deg"])  # type: ignore[union-attr]
    assert decision_record(back) == rec
    assert back.margins == {"delay_samples": 2.0, "flow_gain_scale": None}
    assert read_decision(tmp_path / "elsewhere") is None


def test_no_deployment_round_trip(tmp_path: Path) -> None:
    d = choose(pd.DataFrame([row("bsmc", 1, 0.1, 1.0, 0.9)]), OBJS, REQ, ORDER)
    write_decision(tmp_path, d)
    back = read_decision(tmp_path)
    assert back is not None and back.controller is None and back.verdict == "none"
    assert back.reason == d.reason


@pytest.mark.parametrize(
    ("edit", "why"),
    [
        (lambda r: "{not json", "decision.json:"),
        (lambda r: [1, 2], "must be a JSON object (got list)"),
        (
            lambda r: {**r, "verdict": "maybe"},
            "verdict: Input should be 'clear', 'equivalent' or 'none'",
        ),
        (lambda r: {**r, "trial": "83"}, "trial: Input should be a valid integer"),
        (lambda r: {**r, "trial": 84}, "the chosen point is not a candidate"),
        (lambda r: {**r, "controller": None}, "verdict: 'equivalent' without a chosen controller"),
        (lambda r: {**r, "schema_version": 2}, "schema_version"),
        (lambda r: {**r, "extra": 1}, "extra: Extra inputs are not permitted"),
        (lambda r: {k: v for k, v in r.items() if k != "candidates"}, "candidates: Field required"),
    ],
)
def test_damaged_file_is_one_line(tmp_path: Path, edit, why: str) -> None:  # type: ignore[no-untyped-def]
    write_decision(tmp_path, a_decision())
    p = tmp_path / DECISION_FILE
    new = edit(json.loads(p.read_text()))
    p.write_text(new if isinstance(new, str) else json.dumps(new))
    with pytest.raises(UnreadableFile) as err:
        read_decision(tmp_path)
    msg = str(err.value)
    assert msg.startswith("decision.json: ") and "\n" not in msg
    assert why in msg


def test_nan_text_is_rejected(tmp_path: Path) -> None:
    write_decision(tmp_path, a_decision())
    p = tmp_path / DECISION_FILE
    p.write_text(p.read_text().replace('"rms_error_deg": 0.087', '"rms_error_deg": NaN', 1))
    with pytest.raises(UnreadableFile, match=r"decision\.json"):
        read_decision(tmp_path)
