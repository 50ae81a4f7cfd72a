"""Study files (SPEC §7): one schema, validated on load, with errors that name file and key.

A study file is TOML. Every section is optional except ``[study].name``; unknown keys are
errors. :func:`load_study` returns a frozen :class:`Study` or raises :class:`ConfigError`.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    field_serializer,
    model_serializer,
    model_validator,
)

from .controllers import REGISTRY, get, names
from .credentials import redact_url
from .errors import ConfigError
from .inputfiles import read_toml
from .requirements import Requirements, ValidationConfig, effective_requirements
from .searchspace import GOVERNOR_KEY, GainRange, Search
from .sim.governor import Governor
from .sim.memory import batch_bytes, check_memory
from .sim.metrics import METRIC_NAMES, parse_aggregate
from .sim.plant import PlantParams
from .sim.reference import KIND_CODES, ChirpReference, Reference, SineReference
from .sim.scenarios import ScenarioSet, Uncertainty, sample_scenarios
from .sim.sensors import Sensors
from .sim.simulation import Simulation

_FROZEN = ConfigDict(frozen=True, extra="forbid", strict=True)
#: Study names become directory names, optuna study names and C comments: a safe identifier
#: set, matched as a whole (``fullmatch``: ``$`` would accept a trailing newline).
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
#: Suffix of the name of a study's ideal twin (:meth:`Study.without_effects`).
IDEAL_SUFFIX = "-ideal"

#: Largest ``[study] replicates``.
MAX_REPLICATES = 16

Sampler = Literal["nsga2", "tpe", "random", "gp"]


class StudyMeta(BaseModel):
    """The ``[study]`` section."""

    model_config = _FROZEN

    name: str
    seed: int = Field(0, ge=0, le=2**32 - 1)
    trials: int = Field(64, ge=1, le=1_000_000)  # total target per controller
    sampler: Sampler = "nsga2"
    population: int = Field(32, ge=2, le=4096)  # trials asked and evaluated per kernel call
    # independent sampler seeds on the same scenario set and budget (replicate 0: the run)
    replicates: int = Field(1, ge=1, le=MAX_REPLICATES)
    controllers: list[str] = Field(default_factory=lambda: list(names()), min_length=1)
    storage: str | None = None  # optuna storage URL (RDB, journal:///, redis://); default SQLite
    description: str = ""

    @field_serializer("storage")
    def _no_password(self, v: str | None) -> str | None:
        """A dump (study.json, reports) never holds the URL's password."""
        return None if v is None else redact_url(v)

    @model_validator(mode="after")
    def _check(self) -> StudyMeta:
        if not NAME_RE.fullmatch(self.name):
            raise ValueError("name must be 1-64 characters of letters, digits, '_', '.', '-'")
        if len(set(self.controllers)) != len(self.controllers):
            raise ValueError("controllers must not repeat")
        for c in self.controllers:
            if c not in REGISTRY:
                raise ValueError(f"unknown controller {c!r} (registered: {', '.join(names())})")
        return self


WorstPoint = Literal["best", "knee"]


def _best_only() -> list[WorstPoint]:
    return ["best"]


class Adaptive(BaseModel):
    """The ``[adaptive]`` section: worst cases of the box added to the tuning set while tuning
    (:mod:`ehstune.tune.adaptive`)."""

    model_config = _FROZEN

    worst_every: int = Field(0, ge=0, le=10_000)  # generations between searches; 0: off
    worst_max: int = Field(4, ge=1, le=64)  # scenarios added at most, per optuna study
    # front points whose worst case is searched each time
    worst_points: list[WorstPoint] = Field(default_factory=_best_only, min_length=1, max_length=2)
    worst_popsize: int = Field(4, ge=1, le=100)  # differential evolution, per free factor
    worst_maxiter: int = Field(6, ge=1, le=1000)  # differential evolution generations

    @property
    def on(self) -> bool:
        return self.worst_every > 0

    @model_validator(mode="after")
    def _check(self) -> Adaptive:
        if len(set(self.worst_points)) != len(self.worst_points):
            raise ValueError("worst_points must not repeat")
        return self


class Objectives(BaseModel):
    """The ``[objectives]`` section: metrics to minimise and their aggregation."""

    model_config = _FROZEN

    names: list[Literal[METRIC_NAMES]] = Field(  # type: ignore[valid-type]
        default_factory=lambda: ["rms_error_deg", "chattering", "saturation"], min_length=1
    )
    aggregate: str = "max"
    hf_cutoff_hz: float = Field(50.0, gt=0.0, le=1e7, allow_inf_nan=False)  # f_c of hf_power
    # "exclude": aggregate over the trackable scenarios only (flow ratio <= 1,
    # ehstune.analysis.flowbudget.counted); "include": over all of them
    untrackable: Literal["include", "exclude"] = "include"

    @model_validator(mode="after")
    def _check(self) -> Objectives:
        parse_aggregate(self.aggregate)
        if len(set(self.names)) != len(self.names):
            raise ValueError("names must not repeat")
        return self


Bound = float | Literal["auto"]


class StabilityConfig(BaseModel):
    """The ``[stability]`` section: constraint mode and perturbation bounds (SPEC §6)."""

    model_config = _FROZEN

    constraint: Literal["paper", "lmi", "both", "off"] = "lmi"
    delta0: Bound = "auto"  # rad/s², bound on |d1|
    delta1: Bound = "auto"  # rad^½/s², |d21| ≤ δ1·|s2|^½; "auto" = 0 (s2 = 0 on the reference)
    delta2: Bound = "auto"  # rad/s⁴, bound on |ḋ22|
    D2: Bound = "auto"  # rad/s³, bound on |d2|
    safety: float = Field(1.5, ge=1.0, le=100.0, allow_inf_nan=False)

    @model_validator(mode="after")
    def _check(self) -> StabilityConfig:
        for k in ("delta0", "delta1", "delta2", "D2"):
            v = getattr(self, k)
            if v != "auto" and not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{k} must be 'auto' or a finite number >= 0")
        return self


class ReportConfig(BaseModel):
    """The ``[report]`` section: the recommended point of each front and the decision rules.

    ``target_rms_deg``: tracking target [deg] whose share of the uncertainty box the decision
    estimates from ``target_samples`` QMC scenarios (none: not estimated). A point is not
    deployable when it saturates ``max_saturation`` or more of the samples (the study's
    aggregate over its scenarios) or reverses the valve rail to rail (|Δu| ≥ 1.8·u_max in one
    sample) more than ``max_rail_reversal_hz`` times per second. Recommended points whose
    objectives differ by less than ``tie_tolerance`` (relative) count as equal.
    """

    model_config = _FROZEN

    decision: Literal["knee", "high_tradeoff", "pseudo_weights"] = "knee"
    weights: list[float] | None = None  # for pseudo_weights, one per objective
    target_rms_deg: float | None = Field(None, gt=0.0, allow_inf_nan=False)
    target_samples: int = Field(256, ge=16, le=65536)
    max_saturation: float = Field(0.5, gt=0.0, le=1.0, allow_inf_nan=False)
    max_rail_reversal_hz: float = Field(100.0, gt=0.0, allow_inf_nan=False)
    tie_tolerance: float = Field(0.05, ge=0.0, lt=1.0, allow_inf_nan=False)
    # tune the ideal twin for the transfer gap; None: when the study has deployment effects
    transfer: bool | None = None

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler) -> dict[str, object]:
        """An unset ``transfer`` is not written out, so earlier results keep their bytes."""
        d: dict[str, object] = handler(self)
        if d.get("transfer") is None:
            d.pop("transfer", None)
        return d

    @model_validator(mode="after")
    def _check(self) -> ReportConfig:
        if self.weights is not None and (
            not self.weights or any(not (math.isfinite(w) and w >= 0) for w in self.weights)
        ):
            raise ValueError("weights must be finite and >= 0")
        return self


class Study(BaseModel):
    """A whole validated study file."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True, populate_by_name=True)

    study: StudyMeta
    simulation: Simulation = Field(default_factory=Simulation)
    reference: Reference = Field(default_factory=SineReference)
    plant: PlantParams = Field(default_factory=PlantParams)
    sensors: Sensors = Field(default_factory=Sensors)
    uncertainty: Uncertainty = Field(default_factory=Uncertainty)
    objectives: Objectives = Field(default_factory=Objectives)
    stability: StabilityConfig = Field(default_factory=StabilityConfig)
    governor: Governor = Field(default_factory=Governor)
    adaptive: Adaptive = Field(default_factory=Adaptive)
    search: Search = Field(default_factory=dict)
    report: ReportConfig = Field(default_factory=ReportConfig)
    requirements: Requirements = Field(default_factory=Requirements)
    validation: ValidationConfig = Field(default_factory=ValidationConfig)

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler) -> dict[str, object]:
        """``[requirements]`` and ``[validation]`` left at their defaults are not written out,
        so study dumps (``study.json``) of studies without them keep their bytes."""
        d: dict[str, object] = handler(self)
        for key, default in (("requirements", Requirements()), ("validation", ValidationConfig())):
            if getattr(self, key) == default:
                d.pop(key, None)
        return d

    @model_validator(mode="before")
    @classmethod
    def _fill_search(cls, data: Any) -> Any:
        """Every controller of the study gets a ``[search.<name>]`` section (spec defaults)."""
        if not isinstance(data, dict):
            return data
        meta = data.get("study")
        ctrls = meta.get("controllers") if isinstance(meta, dict) else None
        if ctrls is None and isinstance(meta, dict):
            ctrls = list(names())
        search = data.get("search", {})
        if not isinstance(search, dict) or not isinstance(ctrls, list):
            return data
        extra: dict[str, dict[str, Any]] = {
            c: {} for c in ctrls if isinstance(c, str) and c in REGISTRY and c not in search
        }
        return {**data, "search": {**search, **extra}} if extra else data

    @model_validator(mode="before")
    @classmethod
    def _fill_sweep(cls, data: Any) -> Any:
        """A chirp without ``sweep_time`` sweeps over the simulation's duration."""
        if not isinstance(data, dict):
            return data
        ref, sim = data.get("reference"), data.get("simulation", {})
        if not (isinstance(ref, dict) and ref.get("kind") == "chirp" and "sweep_time" not in ref):
            return data
        dur = sim.get("duration", Simulation().duration) if isinstance(sim, dict) else None
        if not isinstance(dur, float | int) or isinstance(dur, bool):
            return data  # [simulation] reports its own error
        return {**data, "reference": {**ref, "sweep_time": float(dur)}}

    @model_validator(mode="before")
    @classmethod
    def _ideal_loop(cls, data: Any) -> Any:
        """``[simulation] effects = false``: the ideal valve and exact, immediate sensors."""
        if not isinstance(data, dict):
            return data
        sim = data.get("simulation")
        if not (isinstance(sim, dict) and sim.get("effects") is False):
            return data
        plant = data.get("plant", {})
        if isinstance(plant, dict):
            valve = ("valve_order", "spool_limit", "valve_rate_limit")
            plant = {k: v for k, v in plant.items() if k not in valve}
        return {**data, "plant": plant, "sensors": {}}

    @model_validator(mode="after")
    def _check(self) -> Study:
        if self.uncertainty.delay_samples is not None and self.sensors.delay_samples != 0:
            raise ValueError(
                "uncertainty.delay_samples: give delay_samples in [sensors] or in "
                "[uncertainty], not both"
            )
        if self.sensors.omega_noise > 0.0 and self.sensors.speed == "difference":
            raise ValueError(
                'sensors.omega_noise: has no effect with speed = "difference" (the speed is '
                "then the filtered difference of the encoder angle); set omega_noise = 0 or "
                'speed = "exact"'
            )
        ref, dur = self.reference, self.simulation.duration
        if isinstance(ref, ChirpReference) and ref.frequency_at(dur) <= 0.0:
            raise ValueError(
                f"reference.f1: the chirp's frequency reaches {ref.frequency_at(dur):.4g} rad/s "
                f"at the end of the run ({dur:g} s); it must stay > 0"
            )
        ref.check_sampling(dur, self.simulation.sample_time)
        if not self.simulation.effects and (
            self.plant.valve_order or self.sensors.active or self.sensors.delay_samples
        ):
            raise ValueError(
                "simulation.effects = false turns the valve and the sensors off; "
                "build the study from a file or with Study.without_effects()"
            )
        if self.tunes_twin and len(self.study.name) + len(IDEAL_SUFFIX) > 64:
            raise ValueError(
                f"study.name must be at most {64 - len(IDEAL_SUFFIX)} characters when the "
                f"ideal twin is tuned (its name ends in {IDEAL_SUFFIX!r}; or set "
                "[report] transfer = false)"
            )
        if self.governor_ranges() and not self.governor.on:
            raise ValueError('search.governor: searching needs [governor] kind = "rate"')
        w = self.report.weights
        if w is not None and len(w) != len(self.objectives.names):
            raise ValueError(
                f"report.weights has {len(w)} entries for {len(self.objectives.names)} objectives"
            )
        n, pop = self.uncertainty.size(), self.study.population
        try:
            check_memory(
                batch_bytes(pop, n),
                f"a tuning round of population {pop} × {n} scenarios",
                "uncertainty.scenarios",
            )
        except ConfigError as err:
            raise ValueError(f"uncertainty.scenarios must fit in memory: {err.message}") from None
        return self

    @property
    def name(self) -> str:
        return self.study.name

    def effective_requirements(self, requirements: Requirements | None = None) -> Requirements:
        """``requirements`` (default the study's ``[requirements]``) with every default filled
        from this study (:func:`effective_requirements`)."""
        r = self.report
        return effective_requirements(
            self.requirements if requirements is None else requirements,
            list(self.objectives.names),
            r.max_saturation,
            r.max_rail_reversal_hz,
            r.tie_tolerance,
            self.sensors.encoder_resolution,
        )

    def scenario_set(self) -> ScenarioSet:
        """The study's scenario set, seeded by ``[study].seed`` (common random numbers).

        With ``[simulation] effects = false`` the deployment factors are sampled as the file
        gives them and then set to their defaults, so the leakage, friction and Δf of every
        scenario are those of the same study with its effects."""
        scen = sample_scenarios(self.uncertainty, self.study.seed, self.sensors.delay_samples)
        return scen if self.simulation.effects else scen.without_effects()

    @property
    def has_effects(self) -> bool:
        """Whether any SPEC §10 effect is on: a dynamic valve, sensor models, a delay or a
        load torque in some scenario."""
        if not self.simulation.effects:
            return False
        if self.plant.valve_order or self.sensors.active or self.sensors.delay_samples:
            return True
        u = self.uncertainty
        delays = [u.effect_range("delay_samples", 0)[1]] + [
            float(f.delay_samples) for f in u.fixed if f.delay_samples is not None
        ]
        torques = [*u.effect_range("load_torque"), *(f.load_torque or 0.0 for f in u.fixed)]
        return max(delays) > 0 or any(t != 0.0 for t in torques)

    @property
    def tunes_twin(self) -> bool:
        """Whether ``ehstune tune`` also tunes the ideal twin (``[report] transfer``, by
        default on when the study has deployment effects)."""
        on = self.report.transfer
        return self.has_effects and (on is None or on)

    def without_effects(self) -> Study:
        """The study's ideal twin: the same study named ``<name>-ideal`` with
        ``[simulation] effects = false`` (same seed, controllers, objectives, budget and
        scenarios, every deployment effect off) and no twin of its own."""
        d = self.model_dump(mode="json", by_alias=True)
        d["study"]["name"] = self.name + IDEAL_SUFFIX
        d["simulation"]["effects"] = False
        d["report"]["transfer"] = False
        d["adaptive"]["worst_every"] = 0  # its box search would simulate the effects it drops
        return parse_study(d)

    def with_meta(self, **update: Any) -> Study:
        """The study with ``[study]`` keys replaced (``trials``, ``seed``: the overrides of
        ``ehstune tune``), validated like the file; :class:`ConfigError` names the key alone
        (``trials``) so that the CLI can name its flag."""
        meta = {**self.study.model_dump(), **update}
        try:
            return Study.model_validate({**dict(self), "study": StudyMeta.model_validate(meta)})
        except ValidationError as err:
            e = config_error(err)
            raise ConfigError(e.key.removeprefix("study."), e.message) from None

    def governor_ranges(self) -> dict[str, GainRange]:
        """Governor parameter → search range (``[search.governor]``; empty: none searched)."""
        sec = self.search.get(GOVERNOR_KEY)
        return dict(sec.ranges) if sec is not None else {}

    def ranges(self, controller: str) -> dict[str, GainRange]:
        """Gain name (SPEC §3.4) → search range of ``controller``."""
        return dict(self.search[controller].ranges)

    def options(self, controller: str) -> dict[str, str]:
        """The controller options of ``[search.<controller>]`` (e.g. the STABC's cross term);
        none for a controller this installation does not have (stored trials only)."""
        if controller in self.search:
            return dict(self.search[controller].options)
        if controller not in REGISTRY:
            return {}
        return get(controller).default_options()


def _key_path(loc: tuple[int | str, ...]) -> str:
    parts: list[str] = []
    for p in loc:
        if parts == ["reference"] and p in KIND_CODES:
            continue  # the tag pydantic puts into the path of a reference kind's key
        if isinstance(p, int):
            parts.append(f"[{p}]")
        elif p in ("function-after", "function-before") or "[" in p:
            continue
        else:
            parts.append(("." if parts else "") + ("lambda" if p == "lambda_" else p))
    return "".join(parts)


_NAMED_MSG = re.compile(r"^([A-Za-z_]\w*(?:\.\w+)*) (?=must )")
_PATH_MSG = re.compile(r"^([A-Za-z_]\w*(?:\.\w+)+): ")


def _refine_key(key: str, msg: str, section: Any) -> tuple[str, str]:
    """A section-level check ("leakage_scale must be ...") names one of the section's keys:
    move that key into the key path and show the offending value."""
    p = _PATH_MSG.match(msg)
    if p:  # "search.stabc.eta2: message" names its own key path
        return p.group(1), msg[p.end() :]
    m = _NAMED_MSG.match(msg)
    if not m or not isinstance(section, dict):
        return key, msg
    value: Any = section
    for part in m.group(1).split("."):
        if not isinstance(value, dict) or part not in value:
            return key, msg
        value = value[part]
    rest = msg[m.end() :]
    shown = "" if isinstance(value, dict) or "got " in rest else f" (got {repr(value)[:60]})"
    return f"{key}.{m.group(1)}" if key else m.group(1), rest + shown


def config_error(err: ValidationError, source: str | None = None) -> ConfigError:
    """Turn the first pydantic error into a one-line :class:`ConfigError` naming the key."""
    first = err.errors()[0]
    key = _key_path(tuple(first["loc"]))
    msg = first["msg"]
    if first["type"] == "extra_forbidden":
        msg = "unknown key"
    elif first["type"] == "missing":
        msg = "required key is missing"
    elif first["type"] == "union_tag_invalid":  # an unknown kind of a discriminated section
        ctx = first.get("ctx", {})
        key = f"{key}.{str(ctx.get('discriminator', 'kind')).strip(chr(39))}"
        msg = f"must be one of {ctx.get('expected_tags', '?')} (got {ctx.get('tag')!r})"
    msg = msg.removeprefix("Value error, ")
    key, msg = _refine_key(key, msg, first.get("input"))
    if (
        first["type"] not in ("extra_forbidden", "missing")
        and not isinstance(first.get("input"), dict | list | type(None))
        and "got " not in msg  # the validator's own message already shows the value
    ):
        shown = repr(first["input"])
        msg += f" (got {shown[:60]})"
    return ConfigError(key, " ".join(msg.split()), source)


def parse_study(data: dict[str, Any], source: str | None = None) -> Study:
    """Validate a study mapping (as read from TOML); raises :class:`ConfigError`."""
    try:
        return Study.model_validate(data)
    except ValidationError as err:
        raise config_error(err, source) from None


def load_study(path: str | Path) -> Study:
    """Read and validate a study TOML file; raises :class:`ConfigError` with file and key.

    The file goes through :func:`ehstune.inputfiles.read_toml` (size, UTF-8, depth, integer
    and finiteness limits)."""
    p = Path(path)
    return parse_study(read_toml(p, "study file"), str(p))
