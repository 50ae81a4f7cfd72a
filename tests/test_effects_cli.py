"""Bad deployment settings are one-line errors with exit status 2 and write nothing."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

BAD = {
    "negative bandwidth": ("[uncertainty]\nvalve_bandwidth = [-10.0, 200.0]\n",
                           "uncertainty.valve_bandwidth"),
    "order 3": ("[plant]\nvalve_order = 3\n", "plant.valve_order"),
    "damping zero": ("[[uncertainty.fixed]]\nvalve_damping = 0.0\n", "valve_damping"),
    "delay negative": ("[sensors]\ndelay_samples = -1\n", "sensors.delay_samples"),
    "delay non-integer": ("[sensors]\ndelay_samples = 1.5\n", "sensors.delay_samples"),
    "delay range non-integer": ("[uncertainty]\ndelay_samples = [0, 1.5]\n",
                                "uncertainty.delay_samples"),
    "resolution negative": ("[sensors]\nencoder_resolution = -1e-5\n",
                            "sensors.encoder_resolution"),
    "unknown speed": ('[sensors]\nspeed = "tacho"\n', "sensors.speed"),
    "delay twice": ("[sensors]\ndelay_samples = 1\n[uncertainty]\ndelay_samples = [0, 1]\n",
                    "delay_samples"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_effect_settings(case: str, tmp_path: Path) -> None:
    body, key = BAD[case]
    study = tmp_path / "bad.toml"
    study.write_text(f'[study]\nname = "bad"\ncontrollers = ["stabc"]\n{body}', encoding="utf-8")
    res = tmp_path / "results"
    r = subprocess.run(
        [sys.executable, "-m", "ehstune", "tune", str(study), "--results", str(res), "--quiet"],
        capture_output=True, text=True, env=os.environ.copy(), timeout=120,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0], r.stderr
    assert r.stdout == ""
    assert not res.exists()
