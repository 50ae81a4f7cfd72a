"""Uncertainty scenarios (SPEC §5): fixed entries, a seeded QMC sample, box corners, paper case.

A scenario is (κ_L, F_c, δ_f before, δ_f after, switch time, relative parameter errors) and
its deployment factors (SPEC §10: valve bandwidth and damping, load torque and time, delay),
plus the key of its sensor-noise stream. A constant δ_f has ``switch_time = inf``.
"""

from __future__ import annotations

import dataclasses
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
from .noise import noise_key
from .plant import RELATIVE_FIELDS
from .sensors import MAX_DELAY

#: Largest random sample of ``[uncertainty].scenarios``.
MAX_RANDOM_SCENARIOS = 65536

Range = Annotated[list[float], Field(min_length=2, max_length=2)]
#: A deployment factor: a number (fixed) or [low, high] (randomised like leakage).
Factor = float | Range
IntFactor = int | Annotated[list[int], Field(min_length=2, max_length=2)]

#: Deployment factors of a scenario (SPEC §10) → (SPEC default, lowest, highest allowed).
EFFECT_FACTORS: dict[str, tuple[float, float, float]] = {
    "valve_bandwidth": (150.0, 1e-3, 1e6),  # Hz
    "valve_damping": (0.7, 1e-6, 100.0),  # 1
    "load_torque": (0.0, -1e6, 1e6),  # N·m
    "load_time": (0.0, 0.0, 1e6),  # s
    "delay_samples": (0.0, 0.0, float(MAX_DELAY)),  # samples
}


def _factor_range(name: str, v: Factor | IntFactor) -> tuple[float, float]:
    """[low, high] of a factor given as a number or a range; raises ValueError naming it."""
    lo, hi = (float(v), float(v)) if isinstance(v, int | float) else (float(v[0]), float(v[1]))
    _, lo_min, hi_max = EFFECT_FACTORS[name]
    strict = name in ("valve_bandwidth", "valve_damping")
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi and hi <= hi_max) or (
        lo <= 0.0 if strict else lo < lo_min
    ):
        rel = ">" if strict else ">="
        bound = 0.0 if strict else lo_min
        raise ValueError(
            f"{name} must be a number or [low, high] with low {rel} {bound:g}, "
            f"low <= high <= {hi_max:g}"
        )
    return lo, hi


class FixedScenario(BaseModel):
    """One explicit scenario (``[[uncertainty.fixed]]``)."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    leakage_scale: float = Field(1.0, ge=0.0, le=100.0, allow_inf_nan=False)
    friction: float = Field(0.0, ge=0.0, le=1e4, allow_inf_nan=False)  # rad/s²
    delta_f_before: float = Field(0.0, gt=-1.0, le=10.0, allow_inf_nan=False)
    delta_f_after: float = Field(0.0, gt=-1.0, le=10.0, allow_inf_nan=False)
    switch_time: float | None = Field(None, ge=0.0, allow_inf_nan=False)  # s; None = constant δ_f
    relative: dict[Literal["beta", "kt", "I", "B", "V0"], float] = Field(default_factory=dict)
    # SPEC §10 factors; None: the low end of the study's [uncertainty] value (the delay: the
    # [sensors] delay_samples when [uncertainty] does not give one)
    valve_bandwidth: float | None = None  # Hz
    valve_damping: float | None = None
    load_torque: float | None = None  # N·m
    load_time: float | None = None  # s
    delay_samples: int | None = None

    @model_validator(mode="after")
    def _check_relative(self) -> FixedScenario:
        for k, v in self.relative.items():
            if not (-0.9 <= v <= 10.0 and math.isfinite(v)):
                raise ValueError(f"relative.{k} must be in [-0.9, 10]")
        for name in EFFECT_FACTORS:
            v = getattr(self, name)
            if v is not None:
                _factor_range(name, v)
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
    valve_bandwidth: Factor = 150.0  # Hz (SPEC §10)
    valve_damping: Factor = 0.7
    load_torque: Factor = 0.0  # N·m
    load_time: Factor = 0.0  # s
    delay_samples: IntFactor | None = None  # samples; None: [sensors] delay_samples

    def effect_range(self, name: str, delay: int = 0) -> tuple[float, float]:
        """[low, high] of a deployment factor (``delay``: [sensors] delay_samples)."""
        v = getattr(self, name)
        return _factor_range(name, delay if v is None else v)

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
        for name in EFFECT_FACTORS:
            if getattr(self, name) is not None:
                _factor_range(name, getattr(self, name))
        if self.scenarios == 0 and not (self.fixed or self.corners or self.paper_case):
            raise ValueError(
                "the scenario set is empty: set scenarios > 0, fixed, corners or paper_case"
            )
        return self

    def size(self) -> int:
        """Number of scenarios :func:`sample_scenarios` builds, without building them."""
        corners = 2 ** (3 + len(self.relative)) if self.corners else 0
        return len(self.fixed) + int(self.paper_case) + corners + self.scenarios


EFFECT_NAMES: tuple[str, ...] = tuple(EFFECT_FACTORS)


@dataclass(frozen=True)
class ScenarioSet:
    """Columns of a scenario set, each shape (S,). Relative errors have shape (S, 5).

    ``effects`` (S, 5) holds the SPEC §10 factors in :data:`EFFECT_NAMES` order (default: the
    SPEC defaults); ``noise_seed`` (S,) uint64 the keys of the scenarios' noise streams
    (default: derived from ``seed`` and the row index, :func:`ehstune.sim.noise.noise_key`).
    """

    leakage_scale: np.ndarray
    friction: np.ndarray  # rad/s²
    delta_f_before: np.ndarray
    delta_f_after: np.ndarray
    switch_time: np.ndarray  # s, inf for constant δ_f
    relative: np.ndarray  # (S, 5) in the order of RELATIVE_FIELDS
    source: tuple[str, ...]  # "fixed", "sobol", "lhs", "corner", "paper"
    seed: int
    effects: np.ndarray | None = None  # (S, 5), EFFECT_NAMES order
    noise_seed: np.ndarray | None = None  # (S,) uint64

    def __post_init__(self) -> None:
        n = len(self)
        if self.effects is None:
            dflt = [EFFECT_FACTORS[k][0] for k in EFFECT_NAMES]
            object.__setattr__(self, "effects", np.tile(np.array(dflt), (n, 1)))
        if self.noise_seed is None:
            base = max(self.seed, 0)
            keys = np.array([noise_key(base, i) for i in range(n)], dtype=np.uint64)
            object.__setattr__(self, "noise_seed", keys)

    def __len__(self) -> int:
        return int(self.leakage_scale.shape[0])

    @property
    def fx(self) -> np.ndarray:
        """The deployment factors, (S, 5) in :data:`EFFECT_NAMES` order."""
        assert self.effects is not None
        return self.effects

    @property
    def keys(self) -> np.ndarray:
        """The noise keys, (S,) uint64."""
        assert self.noise_seed is not None
        return self.noise_seed

    def effect(self, name: str) -> np.ndarray:
        """Column ``name`` of :data:`EFFECT_NAMES`, shape (S,)."""
        return self.fx[:, EFFECT_NAMES.index(name)]

    @property
    def has_effects(self) -> bool:
        """Whether any scenario has a deployment factor other than its SPEC default."""
        dflt = np.array([EFFECT_FACTORS[k][0] for k in EFFECT_NAMES])
        return bool(np.any(self.fx != dflt))

    def to_frame(self) -> pd.DataFrame:
        """One row per scenario, one column per field (relative errors as ``rel_<name>``;
        the noise key bit-cast to int64, which every table format stores)."""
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
        for j, name in enumerate(EFFECT_NAMES):
            df[name] = self.fx[:, j]
        df["noise_seed"] = self.keys.view(np.int64)
        df.index.name = "scenario"
        return df

    def record(self, i: int) -> dict[str, object]:
        """Scenario ``i`` as JSON-ready fields (switch_time ``None`` when δ_f is constant);
        the deployment factors only when the set has any."""
        sw = float(self.switch_time[i])
        rel = {
            n: float(self.relative[i, j])
            for j, n in enumerate(RELATIVE_FIELDS)
            if self.relative[i, j] != 0.0
        }
        out: dict[str, object] = {
            "leakage_scale": float(self.leakage_scale[i]),
            "friction": float(self.friction[i]),
            "delta_f_before": float(self.delta_f_before[i]),
            "delta_f_after": float(self.delta_f_after[i]),
            "switch_time": sw if math.isfinite(sw) else None,
            "relative": rel,
            "source": self.source[i],
        }
        if self.has_effects:
            out.update({n: float(self.fx[i, j]) for j, n in enumerate(EFFECT_NAMES)})
            out["delay_samples"] = int(self.fx[i, EFFECT_NAMES.index("delay_samples")])
        return out

    def digest(self) -> str:
        """SHA-256 of the numeric content: identifies the set in results and exported gains.

        The deployment factors and noise keys enter only when the set has deployment factors,
        so the digests of ideal sets are those of earlier versions."""
        h = hashlib.sha256()
        cols = [
            self.leakage_scale,
            self.friction,
            self.delta_f_before,
            self.delta_f_after,
            self.switch_time,
            self.relative,
        ]
        if self.has_effects:
            cols += [self.fx, self.keys.view(np.float64)]
        for a in cols:
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        return h.hexdigest()

    def subset(self, idx: list[int] | np.ndarray) -> ScenarioSet:
        """The scenarios at ``idx``, in that order (with their noise keys)."""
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
            self.fx[ix],
            self.keys[ix],
        )

    def without_effects(self) -> ScenarioSet:
        """The same scenarios (leakage, friction, Δf, parameter errors, noise keys) with every
        deployment factor at its SPEC §10 default: the scenario set of the study's ideal loop."""
        return dataclasses.replace(self, effects=None)  # __post_init__ fills the defaults

    @classmethod
    def from_frame(cls, df: pd.DataFrame, seed: int = 0, source: str | None = None) -> ScenarioSet:
        """Inverse of :meth:`to_frame` (frames without deployment columns get the defaults);
        validates columns, dtypes and value ranges (those of :class:`FixedScenario`) and
        raises :class:`ConfigError` naming the column."""
        _check_frame(df, source)
        rel = np.column_stack([df[f"rel_{n}"].to_numpy(float) for n in RELATIVE_FIELDS])
        fx = keys = None
        if all(n in df for n in EFFECT_NAMES):
            fx = np.column_stack([df[n].to_numpy(float) for n in EFFECT_NAMES])
        if "noise_seed" in df:
            keys = df["noise_seed"].to_numpy(np.int64).view(np.uint64)
        return cls(
            df["leakage_scale"].to_numpy(float),
            df["friction"].to_numpy(float),
            df["delta_f_before"].to_numpy(float),
            df["delta_f_after"].to_numpy(float),
            df["switch_time"].to_numpy(float),
            rel,
            tuple(str(x) for x in df["source"]),
            seed,
            fx,
            keys,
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
    for col, (_, lo, hi) in EFFECT_FACTORS.items():  # deployment factors, when stored
        if col not in df.columns:
            continue
        s = df[col]
        if not pt.is_numeric_dtype(s) or pt.is_bool_dtype(s):
            raise bad(col, f"expected numeric values (dtype {s.dtype})")
        x = s.to_numpy(float)
        low_ok = x > 0.0 if col in ("valve_bandwidth", "valve_damping") else x >= lo
        ok = low_ok & (x <= hi)
        if col == "delay_samples":
            ok &= x == np.round(x)
        if not ok.all():
            raise bad(col, f"value out of range (got {float(x[~ok][0])!r})")
    if "noise_seed" in df.columns and not pt.is_integer_dtype(df["noise_seed"]):
        raise bad("noise_seed", f"expected integer values (dtype {df['noise_seed'].dtype})")


PAPER_CASE = FixedScenario(
    leakage_scale=1.0, friction=50.0, delta_f_before=0.5, delta_f_after=-0.5, switch_time=5.0
)


def _rows_from_fixed(
    items: list[FixedScenario], source: str, fx_low: list[float]
) -> list[tuple[list[float], str]]:
    rows = []
    for f in items:
        rel = [cast(dict[str, float], f.relative).get(n, 0.0) for n in RELATIVE_FIELDS]
        fx = [
            float(v) if (v := getattr(f, n)) is not None else lo
            for n, lo in zip(EFFECT_NAMES, fx_low, strict=True)
        ]
        rows.append(
            (
                [
                    f.leakage_scale,
                    f.friction,
                    f.delta_f_before,
                    f.delta_f_after,
                    math.inf if f.switch_time is None else f.switch_time,
                    *rel,
                    *fx,
                ],
                source,
            )
        )
    return rows


def sample_scenarios(
    u: Uncertainty, seed: int | np.random.Generator, delay_samples: int = 0
) -> ScenarioSet:
    """Build the scenario set of ``u``: fixed entries, paper case, corners, then the QMC sample.

    The same integer ``seed`` always gives the same set. Random scenarios have a constant δ_f.
    A deployment factor given as a range is one more QMC dimension (after the relative
    errors); ``delay_samples`` is sampled as an integer, each value of [low, high] with equal
    share. ``delay_samples`` here is the ``[sensors]`` value, used when ``u`` gives none.
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    seed_int = int(seed) if not isinstance(seed, np.random.Generator) else -1
    fx_rng = [u.effect_range(n, delay_samples) for n in EFFECT_NAMES]
    fx_low = [lo for lo, _ in fx_rng]
    rows = _rows_from_fixed(list(u.fixed), "fixed", fx_low)
    if u.paper_case:
        rows += _rows_from_fixed([PAPER_CASE], "paper", fx_low)
    rel_names = [n for n in RELATIVE_FIELDS if n in u.relative]
    fx_free = [j for j, (lo, hi) in enumerate(fx_rng) if hi > lo]
    lows = [u.leakage_scale[0], u.friction[0], u.delta_f[0]] + [-u.relative[n] for n in rel_names]
    highs = [u.leakage_scale[1], u.friction[1], u.delta_f[1]] + [u.relative[n] for n in rel_names]
    lows += [fx_rng[j][0] for j in fx_free]
    highs += [fx_rng[j][1] for j in fx_free]
    n_base = 3 + len(rel_names)
    i_delay = EFFECT_NAMES.index("delay_samples")

    def add(points: np.ndarray, source: str) -> None:
        for p in points:
            rel = [0.0] * len(RELATIVE_FIELDS)
            for j, n in enumerate(rel_names):
                rel[RELATIVE_FIELDS.index(n)] = float(p[3 + j])
            fx = list(fx_low)
            for c, j in enumerate(fx_free):
                fx[j] = float(p[n_base + c])
            fx[i_delay] = float(round(fx[i_delay]))
            rows.append(
                ([float(p[0]), float(p[1]), float(p[2]), float(p[2]), math.inf, *rel, *fx], source)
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
        if i_delay in fx_free:  # an integer factor: equal shares of [low, high]
            c = n_base + fx_free.index(i_delay)
            lo, hi = fx_rng[i_delay]
            unit[:, c] = np.minimum(np.floor(unit[:, c] * (hi - lo + 1.0)), hi - lo) / max(
                hi - lo, 1.0
            )
        span = np.array(highs) - np.array(lows)
        add(np.array(lows) + unit * span, u.sampling)
    a = np.array([r for r, _ in rows], dtype=np.float64)
    n_rel = len(RELATIVE_FIELDS)
    return ScenarioSet(
        a[:, 0].copy(),
        a[:, 1].copy(),
        a[:, 2].copy(),
        a[:, 3].copy(),
        a[:, 4].copy(),
        a[:, 5 : 5 + n_rel].copy(),
        tuple(s for _, s in rows),
        seed_int,
        a[:, 5 + n_rel :].copy(),
    )
