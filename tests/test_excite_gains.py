"""``ehstune excite --gains``: the experiment is checked under the loop the rig runs."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

from ehstune.gainsio import resolve_gains
from ehstune.identify.excite import excite
from ehstune.study import parse_study
from tests.test_identify import STUDY


def test_excite_checks_under_the_given_gains(tmp_path: Path) -> None:
    st = parse_study(tomllib.loads(STUDY))
    base = excite(st, "prbs", 0.4)
    paper = excite(st, "prbs", 0.4, gains=("stabc", resolve_gains("stabc", "paper")))
    assert not base.given_gains and paper.given_gains and paper.controller == "stabc"
    assert paper.check == base.check  # the paper's gains are the default loop
    soft = tmp_path / "soft.json"  # a tenth of the paper's surface gain: a slower loop
    soft.write_text(json.dumps({"c": 200.0, "k1": 20.0, "eta1": 7.0, "eta2": 1e9, "eta3": 5e7,
                                "lambda": 1.0475}))  # fmt: skip
    mine = excite(st, "prbs", 0.4, gains=("stabc", resolve_gains("stabc", str(soft))))
    assert mine.check["rms_tracking_error_deg"] != base.check["rms_tracking_error_deg"]
    assert mine.check["max_theta_share_of_stroke"] <= 0.8  # still inside the stroke
