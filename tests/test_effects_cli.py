"""Bad deployment settings are one-line errors with exit status 2 and write nothing."""

from __future__ import annotations

from pathlib import Path

import pytest
from tuning_helpers import assert_bad_study_rejected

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
    assert_bad_study_rejected(tmp_path, body, key)
