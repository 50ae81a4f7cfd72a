"""Regenerate the SIMULATED logs of this example (not rig data): python make_logs.py.

The plant differs from rig.toml's guesses: β 0.9e9 Pa, kt 2.5e-8, B 60 N·m·s/rad,
F_c 35 rad/s², κ_L 1.4, valve bandwidth 120 Hz. Each run tracks a multisine reference of
`ehstune excite` under the study's first controller (paper gains), noise seeded per run.
"""

from __future__ import annotations

from pathlib import Path

import ehstune

TRUTH = {"beta": 0.9e9, "kt": 2.5e-8, "B": 60.0, "friction": 35.0, "leakage_scale": 1.4,
         "valve_bandwidth": 120.0}  # fmt: skip

here = Path(__file__).resolve().parent
study = ehstune.load_study(here / "rig.toml")
for i, seed in enumerate((1, 2, 3), start=1):
    ref = ehstune.excite(study, "multisine", 1.0, seed=seed).reference
    log = ehstune.simulate_log(study, TRUTH, seed=seed, duration=1.0, reference=ref)
    log.to_parquet(here / "logs" / f"run{i}.parquet", index=False)
    print(f"run{i}.parquet: {len(log)} samples")
