"""Uncertainty scenarios (SPEC §5): fixed entries, a seeded QMC sample, box corners, paper case.

A scenario is (κ_L, F_c, δ_f before, δ_f after, switch time, relative parameter errors).
A constant δ_f has ``switch_time = inf``.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import warnings
from dataclasses import dataclass
from typing import Annotated, Literal, cast

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.stats import qmc

from ..errors import ConfigError
from .plant import RELATIVE_FIELDS

#: Largest random sample of ``[uncertainty].scenarios``.
MAX_RANDOM_SCENARIOS = 65536

Range = Annotated[list[float], Field(min_length=2, max_length=2)]


class FixedScenario(BaseModel):
    """One explicit scenario (``[[uncertainty.fixed]]``)."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    leakage_scale: float = Field(1.0, ge=0.0, le=100.0, allow_inf_nan=False)
    friction: float = Field(0.0, ge=0.0, le=1e4, allow_inf_nan=False)  # rad/s²
    delta_f_before: float = Field(0.0, gt=-1.0, le=10.0, allow_inf_nan=False)
    delta_f_after: float = Field(0.0, gt=-1.0, le=10.0, allow_inf_nan=False)
    switch_time: float | None = Field(None, ge=0.0, allow_inf_nan=False)  # s; None = constant δ_f
    relative: dict[Literal["beta", "kt", "I", "B", "V0"], float] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _check_relative(self) -> FixedScenario:
        for k, v in self.relative.items():
            if not (-0.9 <= v <= 10.0 and math.isfinite(v)):
                raise ValueError(f"relative.{k} must be in [-0.9, 10]")
        return self


class Uncertainty(BaseModel):
    """The ``[uncertainty]`` section: how the scenario set is built."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    scenarios: int = Field(16, ge=0, le=MAX_RANDOM_SCENARIOS)  # random count
    sampling: Literal["sobol", "lhs"] = "sobol"
    leakage_scale: Range = Field(default_factory=lambda: [0.0, 2.0])
    friction: Range = Field(default_factory=lambda: [0.0, 50.0])  # rad/s²
    delta_f: Range = Field(default_factory=lambda: [-0.5, 0.5])
    corners: bool = False
    paper_case: bool = False
    relative: dict[Literal["beta", "kt", "I", "B", "V0"], float] = Field(default_factory=dict)
    fixed: list[FixedScenario] = Field(default_factory=list)

    @model_validator(mode="after")
    def _check(self) -> Uncertainty:
        for name, lo_hi, lo_min, hi_max in (
            ("leakage_scale", self.leakage_scale, 0.0, 100.0),
            ("friction", self.friction, 0.0, 1e4),
            ("delta_f", self.delta_f, -0.99, 10.0),
        ):
            lo, hi = lo_hi
            if not (math.isfinite(lo) and math.isfinite(hi) and lo_min <= lo <= hi <= hi_max):
                raise ValueError(
                    f"{name} must be [low, high] with {lo_min} <= low <= high <= {hi_max}"
                )
        for k, r in self.relative.items():
            if not (0.0 <= r <= 0.9):
                raise ValueError(f"relative.{k} must be a half-width in [0, 0.9]")
        if self.scenarios == 0 and not (self.fixed or self.corners or self.paper_case):
            raise ValueError(
                "the scenario set is empty: set scenarios > 0, fixed, corners or paper_case"
            )
        return self

    def size(self) -> int:
        """Number of scenarios :func:`sample_scenarios` builds, without building them."""
        corners = 2 ** (3 + len(self.relative)) if self.corners else 0
        return len(self.fixed) + int(self.paper_case) + corners + self.scenarios


@dataclass(frozen=True)
class ScenarioSet:
    """Columns of a scenario set, each shape (S,). Relative errors have shape (S, 5)."""

    leakage_scale: np.ndarray
    friction: np.ndarray  # rad/s²
    delta_f_before: np.ndarray
    delta_f_after: np.ndarray
    switch_time: np.ndarray  # s, inf for constant δ_f
    relative: np.ndarray  # (S, 5) in the order of RELATIVE_FIELDS
    source: tuple[str, ...]  # "fixed", "sobol", "lhs", "corner", "paper"
    seed: int

    def __len__(self) -> int:
        return int(self.leakage_scale.shape[0])

    def to_frame(self) -> pd.DataFrame:
        """One row per scenario, one column per field (relative errors as ``rel_<name>``)."""
        df = pd.DataFrame(
            {
                "leakage_scale": self.leakage_scale,
                "friction": self.friction,
                "delta_f_before": self.delta_f_before,
                "delta_f_after": self.delta_f_after,
                "switch_time": self.switch_time,
                "source": list(self.source),
            }
        )
        for j, name in enumerate(RELATIVE_FIELDS):
            df[f"rel_{name}"] = self.relative[:, j]
        df.index.name = "scenario"
        return df

    def record(self, i: int) -> dict[str, object]:
        """Scenario ``i`` as JSON-ready fields (switch_time ``None`` when δ_f is constant)."""
        sw = float(self.switch_time[i])
        rel = {
            n: float(self.relative[i, j])
            for j, n in enumerate(RELATIVE_FIELDS)
            if self.relative[i, j] != 0.0
        }
        return {
            "leakage_scale": float(self.leakage_scale[i]),
            "friction": float(self.friction[i]),
            "delta_f_before": float(self.delta_f_before[i]),
            "delta_f_after": float(self.delta_f_after[i]),
            "switch_time": sw if math.isfinite(sw) else None,
            "relative": rel,
            "source": self.source[i],
        }

    def digest(self) -> str:
        """SHA-256 of the numeric content: identifies the set in results and exported gains."""
        h = hashlib.sha256()
        for a in (
            self.leakage_scale,
            self.friction,
            self.delta_f_before,
            self.delta_f_after,
            self.switch_time,
            self.relative,
        ):
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        return h.hexdigest()

    def subset(self, idx: list[int] | np.ndarray) -> ScenarioSet:
        """The scenarios at ``idx``, in that order."""
        ix = np.asarray(idx, dtype=np.int64)
        return ScenarioSet(
            self.leakage_scale[ix],
            self.friction[ix],
            self.delta_f_before[ix],
            self.delta_f_after[ix],
            self.switch_time[ix],
            self.relative[ix],
            tuple(self.source[i] for i in ix),
            self.seed,
        )

    @classmethod
    def from_frame(cls, df: pd.DataFrame, seed: int = 0, source: str | None = None) -> ScenarioSet:
        """Inverse of :meth:`to_frame`; validates columns, dtypes and value ranges (those of
        :class:`FixedScenario`) and raises :class:`ConfigError` naming the column."""
        _check_frame(df, source)
        rel = np.column_stack([df[f"rel_{n}"].to_numpy(float) for n in RELATIVE_FIELDS])
        return cls(
            df["leakage_scale"].to_numpy(float),
            df["friction"].to_numpy(float),
            df["delta_f_before"].to_numpy(float),
            df["delta_f_after"].to_numpy(float),
            df["switch_time"].to_numpy(float),
            rel,
            tuple(str(x) for x in df["source"]),
            seed,
        )


#: Column → (low, high, low open) of a stored scenario set, as in :class:`FixedScenario`.
_FRAME_RANGES: dict[str, tuple[float, float, bool]] = {
    "leakage_scale": (0.0, 100.0, False),
    "friction": (0.0, 1e4, False),
    "delta_f_before": (-1.0, 10.0, True),
    "delta_f_after": (-1.0, 10.0, True),
    **{f"rel_{n}": (-0.9, 10.0, False) for n in RELATIVE_FIELDS},
}


def _check_frame(df: pd.DataFrame, source: str | None) -> None:
    from pandas.api import types as pt

    def bad(col: str, msg: str) -> ConfigError:
        return ConfigError(col, msg, source)

    if len(df) == 0:
        raise bad("", "the scenario set is empty")
    for col in (*_FRAME_RANGES, "switch_time", "source"):
        if col not in df.columns:
            raise bad(col, "required column is missing")
    for col, (lo, hi, open_lo) in _FRAME_RANGES.items():
        s = df[col]
        if not pt.is_numeric_dtype(s) or pt.is_bool_dtype(s):
            raise bad(col, f"expected numeric values (dtype {s.dtype})")
        x = s.to_numpy(float)
        inside = (x > lo if open_lo else x >= lo) & (x <= hi)  # False for NaN
        if not inside.all():
            v, br = x[~inside][0], "(" if open_lo else "["
            raise bad(col, f"values must be in {br}{lo:g}, {hi:g}] (got {v!r})")
    sw = df["switch_time"]
    if not pt.is_numeric_dtype(sw) or pt.is_bool_dtype(sw) or not (sw.to_numpy(float) >= 0).all():
        raise bad("switch_time", "values must be >= 0 s (inf for a constant delta_f)")
    if not df["source"].map(lambda v: isinstance(v, str)).all():
        raise bad("source", "expected string values")


PAPER_CASE = FixedScenario(
    leakage_scale=1.0, friction=50.0, delta_f_before=0.5, delta_f_after=-0.5, switch_time=5.0
)


def _rows_from_fixed(items: list[FixedScenario], source: str) -> list[tuple[list[float], str]]:
    rows = []
    for f in items:
        rel = [cast(dict[str, float], f.relative).get(n, 0.0) for n in RELATIVE_FIELDS]
        rows.append(
            (
                [
                    f.leakage_scale,
                    f.friction,
                    f.delta_f_before,
                    f.delta_f_after,
                    math.inf if f.switch_time is None else f.switch_time,
                    *rel,
                ],
                source,
            )
        )
    return rows


def sample_scenarios(u: Uncertainty, seed: int | np.random.Generator) -> ScenarioSet:
    """Build the scenario set of ``u``: fixed entries, paper case, corners, then the QMC sample.

    The same integer ``seed`` always gives the same set. Random scenarios have a constant δ_f.
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    seed_int = int(seed) if not isinstance(seed, np.random.Generator) else -1
    rows = _rows_from_fixed(list(u.fixed), "fixed")
    if u.paper_case:
        rows += _rows_from_fixed([PAPER_CASE], "paper")
    rel_names = [n for n in RELATIVE_FIELDS if n in u.relative]
    lows = [u.leakage_scale[0], u.friction[0], u.delta_f[0]] + [-u.relative[n] for n in rel_names]
    highs = [u.leakage_scale[1], u.friction[1], u.delta_f[1]] + [u.relative[n] for n in rel_names]

    def add(points: np.ndarray, source: str) -> None:
        for p in points:
            rel = [0.0] * len(RELATIVE_FIELDS)
            for j, n in enumerate(rel_names):
                rel[RELATIVE_FIELDS.index(n)] = float(p[3 + j])
            rows.append(
                ([float(p[0]), float(p[1]), float(p[2]), float(p[2]), math.inf, *rel], source)
            )

    if u.corners:
        add(np.array(list(itertools.product(*zip(lows, highs, strict=True)))), "corner")
    if u.scenarios > 0:
        d = len(lows)
        engine: qmc.QMCEngine
        if u.sampling == "sobol":
            engine = qmc.Sobol(d, scramble=True, seed=rng)
        else:
            engine = qmc.LatinHypercube(d, seed=rng)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # Sobol balance warning for n != 2^m
            unit = engine.random(u.scenarios)
        span = np.array(highs) - np.array(lows)
        add(np.array(lows) + unit * span, u.sampling)
    a = np.array([r for r, _ in rows], dtype=np.float64)
    return ScenarioSet(
        a[:, 0].copy(),
        a[:, 1].copy(),
        a[:, 2].copy(),
        a[:, 3].copy(),
        a[:, 4].copy(),
        a[:, 5:].copy(),
        tuple(s for _, s in rows),
        seed_int,
    )
