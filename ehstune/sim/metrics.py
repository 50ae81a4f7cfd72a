"""Metrics (SPEC §4, §11) and their aggregation over a scenario set."""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

MetricName = Literal[
    "rms_error_deg", "max_error_deg", "chattering", "saturation", "peak_command_V", "hf_power",
    "travel",
]  # fmt: skip

#: Metric name → (unit, one-line meaning).
METRICS: dict[str, tuple[str, str]] = {
    "rms_error_deg": ("deg", "RMS tracking error after t_skip"),
    "max_error_deg": ("deg", "maximum |tracking error| after t_skip"),
    "chattering": ("V^2", "mean squared sample-to-sample increment of the applied command"),
    "saturation": ("1", "fraction of samples with |u_cmd| > u_max"),
    "peak_command_V": ("V", "maximum |u_cmd| (before clipping)"),
    "hf_power": ("V^2", "mean square of the high-passed applied command (above hf_cutoff_hz)"),
    "travel": ("V/s", "spool travel per second, sum |x_v,k - x_v,k-1| over the window"),
}
METRIC_NAMES: tuple[str, ...] = tuple(METRICS)
#: The SPEC §4 metrics (files written before the SPEC §11 ones hold only these).
BASE_METRICS: tuple[str, ...] = METRIC_NAMES[:5]


def parse_aggregate(spec: str) -> tuple[str, float]:
    """Parse ``max``, ``mean`` or ``cvar:α`` (0 ≤ α < 1) into (kind, α). Raises ValueError."""
    if spec in ("max", "mean"):
        return spec, 0.0
    if spec.startswith("cvar:"):
        try:
            alpha = float(spec[5:])
        except ValueError:
            raise ValueError(f"cvar level must be a number, got {spec[5:]!r}") from None
        if not 0.0 <= alpha < 1.0:
            raise ValueError("cvar level α must be in [0, 1)")
        return "cvar", alpha
    raise ValueError(f"aggregate must be 'max', 'mean' or 'cvar:α', got {spec!r}")


def aggregate(values: np.ndarray, spec: str = "max") -> np.ndarray:
    """Aggregate metric ``values`` over the last axis (scenarios); +inf if any is +inf.

    ``cvar:α`` is the mean of the worst ⌈(1−α)·S⌉ scenarios. Shape (..., S) → (...).
    """
    kind, alpha = parse_aggregate(spec)
    v = np.asarray(values, dtype=np.float64)
    if kind == "max":
        res = v.max(axis=-1)
    elif kind == "mean":
        res = v.mean(axis=-1)
    else:
        n = v.shape[-1]
        m = max(1, math.ceil((1.0 - alpha) * n - 1e-12))
        res = np.sort(v, axis=-1)[..., n - m :].mean(axis=-1)
    return np.where(np.isinf(v).any(axis=-1), np.inf, res)
