"""The exported gains file (``gains.json``): schema, canonical serialisation, SHA-256, loading.

The file is one JSON object (schema version :data:`SCHEMA_VERSION`, documented in docs/export.md).
Its ``sha256`` is the SHA-256 of the *canonical serialisation* of every other field: the
validated content as JSON with keys sorted, no whitespace, ASCII only, numbers in Python's
shortest round-trip form. Loading rejects, each with its own message, a missing or unknown
field, a wrong ``schema_version``, a non-finite or out-of-range value, inconsistent derived
values and a checksum mismatch. Building an export directory is :mod:`ehstune.deploy.exportdir`.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
from collections.abc import Mapping
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    field_validator,
    model_serializer,
)

from ..controllers import REGISTRY, Gains, g_floor, get, names
from ..errors import ConfigError
from ..fileio import atomic_write_text
from ..inputfiles import parse_json, read_bytes, read_text
from ..sim.governor import Governor
from ..sim.metrics import BASE_METRICS, METRIC_NAMES, MetricName, parse_aggregate
from ..sim.plant import PlantParams
from ..sim.reference import Reference
from ..sim.sensors import Sensors
from ..sim.simulation import Simulation
from ..study import config_error

SCHEMA_VERSION = 2  # 2: ``options`` (the controller options) replaces ``cross_term``
GAINS_FILE = "gains.json"

_FROZEN = ConfigDict(frozen=True, extra="forbid", strict=True)
_Finite = Annotated[float, Field(allow_inf_nan=False)]
_Hex64 = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]
_Signature = Annotated[str, Field(pattern=r"^hmac-sha256:[0-9a-f]{64}$")]
#: Environment variable holding the signing key (the key itself, UTF-8 text).
SIGNING_KEY_ENV = "EHSTUNE_SIGNING_KEY"
MIN_KEY_BYTES = 16
_MAX_KEY_FILE_BYTES = 4096


class GainsFileError(ConfigError):
    """A gains file is unreadable, malformed, inconsistent or was modified after export."""


class Evaluation(BaseModel):
    """Where the objectives were computed: time grid, reference, aggregation, scenario count.

    The scenario set itself is ``scenarios.parquet`` beside the gains file; its SHA-256 is
    ``provenance.scenario_digest``.
    """

    model_config = _FROZEN

    simulation: Simulation
    reference: Reference
    aggregate: str
    n_scenarios: int = Field(ge=1, le=65536)
    # SPEC §10/§11; absent (None) in files of ideal studies, which keeps their checksums
    sensors: Sensors | None = None
    hf_cutoff_hz: float | None = Field(None, gt=0.0, allow_inf_nan=False)
    # "exclude": the objectives count the scenarios with a flow ratio <= 1 only
    # ([objectives] untrackable); absent (None): every scenario, which keeps older checksums
    untrackable: Literal["exclude"] | None = None

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        d: dict[str, Any] = handler(self)
        opt = ("sensors", "hf_cutoff_hz", "untrackable")
        return {k: v for k, v in d.items() if not (k in opt and v is None)}

    def sensor_model(self) -> Sensors:
        return Sensors() if self.sensors is None else self.sensors

    def cutoff_hz(self) -> float:
        return 50.0 if self.hf_cutoff_hz is None else self.hf_cutoff_hz

    @field_validator("aggregate")
    @classmethod
    def _agg(cls, v: str) -> str:
        parse_aggregate(v)
        return v


class ObjectivesAtExport(BaseModel):
    """Aggregated metrics of the exported gains over the scenario set (``None`` = diverged)."""

    model_config = _FROZEN

    names: list[MetricName] = Field(min_length=1)  # the study's objectives
    values: dict[str, _Finite | None]  # every metric of METRIC_NAMES (older files: §4's)
    diverged: bool

    @field_validator("values")
    @classmethod
    def _all(cls, v: dict[str, float | None]) -> dict[str, float | None]:
        if not set(BASE_METRICS) <= set(v) <= set(METRIC_NAMES):
            raise ValueError(f"must hold the metrics {', '.join(METRIC_NAMES)}")
        return v


class Margin(BaseModel):
    """One stability check at export: margin (positive when it holds), verdict, explanation.

    ``margin`` is ``None`` when not finite (+inf when a bound is 0, NaN when a solver failed).
    """

    model_config = _FROZEN

    margin: _Finite | None
    ok: bool
    detail: str


def _finite_json(v: Any, key: str = "") -> None:
    if isinstance(v, float) and not math.isfinite(v):
        raise ValueError(f"{key or 'value'} must be a finite number (got {v!r})")
    if isinstance(v, dict):
        for k, x in v.items():
            _finite_json(x, f"{key}.{k}" if key else str(k))
    if isinstance(v, list):
        for i, x in enumerate(v):
            _finite_json(x, f"{key}[{i}]")


class StabilityAtExport(BaseModel):
    """Perturbation bounds (SPEC §6, from ``ehstune.analysis.stability``) and the margins."""

    model_config = _FROZEN

    bounds: dict[str, Any] | None
    margins: dict[str, Margin] | None
    note: str  # why margins are missing, if they are

    @field_validator("bounds")
    @classmethod
    def _bounds(cls, v: dict[str, Any] | None) -> dict[str, Any] | None:
        _finite_json(v)
        return v


class Provenance(BaseModel):
    """Where the gains come from. ``study``/``controller_study``/``trial`` are null without one."""

    model_config = _FROZEN

    study: str | None
    controller_study: str | None  # optuna study name, ``<study>/<controller>[/r<R>]``
    trial: int | None = Field(ge=0)
    seed: int  # seed of the scenario set (-1 when it was drawn from a Generator)
    scenario_digest: _Hex64  # ScenarioSet.digest() of scenarios.parquet
    ehstune_version: str
    git_commit: str | None
    created_utc: str  # ISO 8601, UTC

    @field_validator("created_utc")
    @classmethod
    def _utc(cls, v: str) -> str:
        t = datetime.fromisoformat(v)
        if t.utcoffset() is None or t.utcoffset().total_seconds() != 0:  # type: ignore[union-attr]
            raise ValueError("must be an ISO 8601 UTC time (…+00:00)")
        return v


class GainsFile(BaseModel):
    """A validated exported gains file (schema version 2). Every value is SI."""

    model_config = _FROZEN

    schema_version: Literal[2]
    controller: str  # a registered controller
    options: dict[str, str]  # the controller's options (e.g. the STABC cross term), may be {}
    gains: dict[str, _Finite]  # the spec's free gains, then its derived ones (e.g. STABC eps)
    sample_time: float = Field(gt=0.0, le=1.0, allow_inf_nan=False)  # s
    plant: PlantParams  # nominal; the law uses A, I, B, V01, V02, Ps, Pr, kt, beta, u_max
    g_floor: float = Field(gt=0.0, allow_inf_nan=False)  # derived: controllers.g_floor(plant)
    evaluation: Evaluation
    objectives: ObjectivesAtExport
    stability: StabilityAtExport
    provenance: Provenance
    sha256: _Hex64
    #: Optional keyed seal ``hmac-sha256:<hex>`` over the same canonical bytes as ``sha256``.
    signature: _Signature | None = None
    #: The reference governor in front of the law (its ``[governor]`` table with the exported
    #: trial's parameters); absent when off, which keeps the files of plain exports as they were.
    governor: Governor | None = None

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        d: dict[str, Any] = handler(self)
        if d.get("governor", 0) is None:
            del d["governor"]
        return d

    def governor_on(self) -> Governor | None:
        """The governor, when one is on."""
        return self.governor if self.governor is not None and self.governor.on else None

    def content(self) -> dict[str, Any]:
        """Everything but ``sha256`` and ``signature``, as JSON-ready data in file order."""
        return self.model_dump(mode="json", exclude={"sha256", "signature"})

    def canonical_bytes(self) -> bytes:
        """The canonical serialisation the checksum is taken over."""
        return canonical_json(self.content())

    def compute_sha256(self) -> str:
        return hashlib.sha256(self.canonical_bytes()).hexdigest()

    def to_json(self) -> str:
        """The file text: indented JSON in schema order, newline-terminated."""
        skip = {"signature"} if self.signature is None else set()
        data = self.model_dump(mode="json", exclude=skip)
        return json.dumps(data, indent=2, allow_nan=False) + "\n"

    @field_validator("controller")
    @classmethod
    def _registered(cls, v: str) -> str:
        if v not in REGISTRY:
            raise ValueError(f"unknown controller {v!r} (registered: {', '.join(names())})")
        return v

    def law_gains(self) -> Gains:
        """The gain object of the simulator (``controllers``) for these gains."""
        spec = get(self.controller)
        free = {k: v for k, v in self.gains.items() if k in spec.gain_names}
        return spec.make_gains(free, self.options)

    def simulation(self) -> Simulation:
        return self.evaluation.simulation


def canonical_json(data: Any) -> bytes:
    """Sorted keys, no whitespace, ASCII, no NaN: the bytes hashed for ``sha256``."""
    text = json.dumps(
        data, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False
    )
    return text.encode("ascii")


def gains_table(gains: Gains) -> dict[str, float]:
    """The ``gains`` object of a gains file: free gains in spec order, then the derived ones."""
    d = gains.to_dict()
    return {n: float(d[n]) for n in gains.spec.all_gain_names}


def make_gains_file(**fields: Any) -> GainsFile:
    """Validate ``fields`` (all but ``sha256``) and seal them with their checksum."""
    draft = GainsFile.model_validate({**fields, "sha256": "0" * 64})
    _check_consistency(draft, None)
    return draft.model_copy(update={"sha256": draft.compute_sha256()})


def _err(key: str, message: str, source: str | None) -> GainsFileError:
    return GainsFileError(key, message, source)


def _check_consistency(gf: GainsFile, source: str | None) -> None:
    """Gains valid for the controller, derived values equal to their recomputation."""
    ctl = gf.controller
    spec = get(ctl)
    expected = list(spec.all_gain_names)
    for name in expected:
        if name not in gf.gains:
            raise _err(f"gains.{name}", "required key is missing", source)
    for name in gf.gains:
        if name not in expected:
            raise _err(
                f"gains.{name}", f"unknown key (gains of {ctl}: {', '.join(expected)})", source
            )
    want = spec.default_options()
    for name, value in gf.options.items():
        if name not in want:
            have = ", ".join(want) or "none"
            raise _err(f"options.{name}", f"not an option of {ctl} (options: {have})", source)
        choices = next(o.choices for o in spec.options if o.name == name)
        if value not in choices:
            raise _err(f"options.{name}", f"must be one of {', '.join(choices)}", source)
    for name in want:
        if name not in gf.options:
            raise _err(f"options.{name}", "required key is missing", source)
    try:
        gains = gf.law_gains()
    except ValidationError as err:
        e = config_error(err, source)
        key = "gains" if not e.key else f"gains.{e.key}"
        raise _err(key, e.message, source) from None
    values = gains.to_dict()
    for d in spec.derived:
        if gf.gains[d.name] != values[d.name]:
            raise _err(
                f"gains.{d.name}",
                f"derived value must equal {d.formula} = {values[d.name]!r}",
                source,
            )
    if gf.g_floor != g_floor(gf.plant):
        raise _err(
            "g_floor", f"derived value must equal g_floor(plant) = {g_floor(gf.plant)!r}", source
        )
    if gf.evaluation.simulation.sample_time != gf.sample_time:
        raise _err("evaluation.simulation.sample_time", "must equal sample_time", source)
    names = set(gf.objectives.names)
    if len(names) != len(gf.objectives.names):
        raise _err("objectives.names", "names must not repeat", source)


def parse_gains_file(text: str, source: str | None = None) -> GainsFile:
    """Validate the text of a gains file; raises :class:`GainsFileError`."""
    data = parse_json(text, source, GainsFileError)
    if not isinstance(data, dict):
        raise _err("", "a gains file must be a JSON object", source)
    if "schema_version" not in data:
        raise _err(
            "schema_version", "required key is missing (not an exported gains file?)", source
        )
    version = data["schema_version"]
    if type(version) is not int or version != SCHEMA_VERSION:  # not 2.0, nor True
        raise _err(
            "schema_version",
            f"unsupported schema version {version!r} (this ehstune reads version {SCHEMA_VERSION})",
            source,
        )
    try:
        gf = GainsFile.model_validate(data)
    except ValidationError as err:
        e = config_error(err, source)
        raise _err(e.key, e.message, source) from None
    _check_consistency(gf, source)
    actual = gf.compute_sha256()
    if actual != gf.sha256:
        raise _err(
            "sha256",
            f"checksum mismatch: the content was modified after export "
            f"(file says {gf.sha256[:12]}…, content hashes to {actual[:12]}…)",
            source,
        )
    return gf


def load_gains_file(path: str | Path) -> GainsFile:
    """Read and validate ``path`` (a gains file, or an export directory holding one)."""
    p = Path(path)
    if p.is_dir():
        p = p / GAINS_FILE
    return parse_gains_file(read_text(p, "gains file", error=GainsFileError), str(p))


def write_gains_file(gf: GainsFile, path: str | Path) -> Path:
    """Write ``gf`` (already sealed) to ``path`` atomically; returns the path."""
    if gf.compute_sha256() != gf.sha256:
        raise ValueError("the gains file is not sealed (sha256 does not match its content)")
    return atomic_write_text(path, gf.to_json())


def _hmac(gf: GainsFile, key: bytes) -> str:
    return "hmac-sha256:" + hmac.new(key, gf.canonical_bytes(), hashlib.sha256).hexdigest()


def sign_gains_file(gf: GainsFile, key: bytes) -> GainsFile:
    """``gf`` with ``signature`` = HMAC-SHA256 of its canonical bytes under ``key``."""
    _check_key(key, "key")
    return gf.model_copy(update={"signature": _hmac(gf, key)})


def signature_ok(gf: GainsFile, key: bytes) -> bool:
    """Whether ``gf`` carries a signature made with ``key`` (constant-time comparison)."""
    return gf.signature is not None and hmac.compare_digest(gf.signature, _hmac(gf, key))


def check_seal(gf: GainsFile, key: bytes | None, source: str | None = None) -> None:
    """Refuse to use ``gf`` again under ``key`` unless ``key`` sealed it: an unsigned file, an
    edit re-checksummed after signing (its sha256 holds, its HMAC does not) or a file signed
    under another key raise :class:`GainsFileError` (key ``signature``). No key: nothing to
    check beyond the checksum that loading verified."""
    if key is None:
        return
    if gf.signature is None:
        raise _err(
            "signature",
            "not signed, so the key cannot vouch for it: export the results directory or "
            "the flat gains with the key instead",
            source,
        )
    if not signature_ok(gf, key):
        raise _err(
            "signature",
            "HMAC-SHA256 does not match the key: edited after it was signed, or signed under "
            "another key; export refused",
            source,
        )


def _check_key(key: bytes, name: str) -> bytes:
    if len(key) < MIN_KEY_BYTES:
        raise ConfigError(name, f"a signing key needs at least {MIN_KEY_BYTES} bytes")
    return key


def signing_key(key_file: str | Path | None, environ: Mapping[str, str]) -> bytes | None:
    """The signing key: the bytes of ``key_file`` (trailing newline dropped), else the value
    of ``EHSTUNE_SIGNING_KEY`` in ``environ``, else None. Keys under 16 bytes are refused."""
    if key_file is not None:
        try:  # a regular file only, read with the cap: never a FIFO or a device
            data = read_bytes(key_file, "key file", _MAX_KEY_FILE_BYTES)
        except ConfigError as err:
            why = err.message.removeprefix("cannot read key file").lstrip(": ")
            raise ConfigError("key_file", f"cannot read {key_file}: {why}") from None
        return _check_key(data.rstrip(b"\r\n"), "key_file")
    value = environ.get(SIGNING_KEY_ENV)
    if value:
        return _check_key(value.encode("utf-8"), SIGNING_KEY_ENV)
    return None
