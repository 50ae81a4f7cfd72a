"""``decision.json``: the decision of a results directory, for scripts and CI.

Written atomically (:func:`ehstune.fileio.atomic_write_text`) by
:func:`ehstune.decide.run.decide`; read back by :func:`read_decision`, which validates every
field (strict JSON types, known verdicts, keys that name candidates) and turns a damaged file
into a one-line :class:`~ehstune.tune.resultsfiles.UnreadableFile`. The schema is documented
in ``docs/results-format.md``. Numbers that are not finite (a diverged validation, a metric
not measured) are written as ``null``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..errors import ConfigError
from ..fileio import atomic_write_text
from ..inputfiles import MAX_RESULTS_JSON_BYTES, read_json
from ..tune.resultsfiles import UnreadableFile
from .choose import CandidateVerdict, Decision, Key, ReplicateInfo, Violation

DECISION_FILE = "decision.json"
SCHEMA_VERSION = 1

_STRICT = ConfigDict(strict=True, extra="forbid", frozen=True)
Num = float | None


class _KeyRec(BaseModel):
    model_config = _STRICT
    controller: str
    trial: int = Field(ge=0)
    replicate: int = Field(ge=0)


class _ViolationRec(BaseModel):
    model_config = _STRICT
    name: str
    value: Num
    limit: float


class _CandidateRec(_KeyRec):
    layer: int = Field(1, ge=1, le=2)
    deployable: bool
    dominated_by: _KeyRec | None
    violations: list[_ViolationRec]
    validated: dict[str, Num]
    tuning: dict[str, Num]


class _ReplicatesRec(BaseModel):
    model_config = _STRICT
    count: int = Field(ge=1)
    replicates: list[int]
    winners: list[str | None]
    wins_every: bool
    spread: list[float] | None = Field(None, min_length=2, max_length=2)


class DecisionRecord(BaseModel):
    """The schema of ``decision.json`` (see ``docs/results-format.md``)."""

    model_config = _STRICT
    schema_version: Literal[1]
    controller: str | None
    trial: int | None = Field(ge=0)
    replicate: int | None = Field(ge=0)
    gains: dict[str, float] | None
    governor: dict[str, float] | None
    reason: str
    verdict: Literal["clear", "equivalent", "none"]
    decided_by: str = ""
    requirements: dict[str, Any]
    statistic: str
    minimise: str
    validated: dict[str, Num]
    tuning: dict[str, Num]
    margins: dict[str, Num] | None
    equivalent: list[_KeyRec]
    replicates: _ReplicatesRec
    validation: dict[str, Any]
    digest: str = ""
    candidates: list[_CandidateRec]


def _n(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _f(x: float | None) -> float:
    return math.nan if x is None else float(x)


def _key(k: Key) -> dict[str, Any]:
    return {"controller": k[0], "trial": int(k[1]), "replicate": int(k[2])}


def _nums(d: dict[str, float] | None) -> dict[str, float | None]:
    return {k: _n(v) for k, v in (d or {}).items()}


def decision_record(d: Decision) -> dict[str, Any]:
    """The JSON object of ``decision.json`` for ``d``."""
    r = d.replicates
    return {
        "schema_version": SCHEMA_VERSION,
        "controller": d.controller,
        "trial": d.trial,
        "replicate": d.replicate,
        "gains": d.gains,
        "governor": d.governor,
        "reason": d.reason,
        "verdict": d.verdict,
        "decided_by": d.decided_by,
        "requirements": d.requirements,
        "statistic": d.statistic,
        "minimise": d.minimise,
        "validated": _nums(d.validated),
        "tuning": _nums(d.tuning),
        "margins": None if d.margins is None else _nums(d.margins),  # type: ignore[arg-type]
        "equivalent": [_key(k) for k in d.equivalent],
        "replicates": {
            "count": r.count,
            "replicates": list(r.replicates),
            "winners": list(r.winners),
            "wins_every": r.wins_every,
            "spread": None if r.spread is None else [float(r.spread[0]), float(r.spread[1])],
        },
        "validation": d.validation,
        "digest": d.digest,
        "candidates": [
            {
                **_key(c.key),
                "layer": c.layer,
                "deployable": c.deployable,
                "dominated_by": None if c.dominated_by is None else _key(c.dominated_by),
                "violations": [
                    {"name": v.name, "value": _n(v.value), "limit": v.limit} for v in c.violations
                ],
                "validated": _nums(c.validated),
                "tuning": _nums(c.tuning),
            }
            for c in d.candidates
        ],
    }


def write_decision(results_dir: str | Path, d: Decision) -> Path:
    """Write ``decision.json`` into ``results_dir`` atomically; returns its path."""
    text = json.dumps(decision_record(d), indent=2, allow_nan=False) + "\n"
    return atomic_write_text(Path(results_dir) / DECISION_FILE, text)


def _kt(k: _KeyRec) -> Key:
    return (k.controller, k.trial, k.replicate)


def _fs(d: dict[str, float | None]) -> dict[str, float]:
    return {k: _f(v) for k, v in d.items()}


def decision_from_record(rec: DecisionRecord) -> Decision:
    """The :class:`Decision` of a validated record."""
    r = rec.replicates
    return Decision(
        controller=rec.controller,
        trial=rec.trial,
        replicate=rec.replicate,
        gains=rec.gains,
        governor=rec.governor,
        reason=rec.reason,
        verdict=rec.verdict,
        decided_by=rec.decided_by,
        requirements=dict(rec.requirements),
        statistic=rec.statistic,
        minimise=rec.minimise,
        validated=_fs(rec.validated),
        tuning=_fs(rec.tuning),
        margins=None if rec.margins is None else dict(rec.margins),
        equivalent=tuple(_kt(k) for k in rec.equivalent),
        replicates=ReplicateInfo(
            count=r.count,
            replicates=tuple(r.replicates),
            winners=tuple(r.winners),
            wins_every=r.wins_every,
            spread=None if r.spread is None else (r.spread[0], r.spread[1]),
        ),
        validation=dict(rec.validation),
        digest=rec.digest,
        candidates=tuple(
            CandidateVerdict(
                controller=c.controller,
                trial=c.trial,
                replicate=c.replicate,
                layer=c.layer,
                deployable=c.deployable,
                dominated_by=None if c.dominated_by is None else _kt(c.dominated_by),
                violations=tuple(Violation(v.name, _f(v.value), v.limit) for v in c.violations),
                validated=_fs(c.validated),
                tuning=_fs(c.tuning),
            )
            for c in rec.candidates
        ),
    )


def _why(err: ValidationError) -> str:
    e = err.errors(include_url=False)[0]
    key = ".".join(str(p) for p in e["loc"])
    got = repr(e.get("input"))
    got = got if len(got) <= 40 else got[:37] + "..."
    return f"{key + ': ' if key else ''}{e['msg']} (got {got})"


def read_decision(results_dir: str | Path) -> Decision | None:
    """``decision.json`` of ``results_dir`` as a :class:`Decision`; ``None`` when there is
    none; :class:`~ehstune.tune.resultsfiles.UnreadableFile` (one line) when it is damaged."""
    path = Path(results_dir) / DECISION_FILE
    if not path.exists() and not path.is_symlink():
        return None
    try:
        data = read_json(path, path.name, MAX_RESULTS_JSON_BYTES)
    except ConfigError as err:
        raise UnreadableFile(
            path, f"{err.key}: {err.message}" if err.key else err.message
        ) from None
    if not isinstance(data, dict):
        raise UnreadableFile(path, f"must be a JSON object (got {type(data).__name__})")
    try:
        rec = DecisionRecord.model_validate(data)
    except ValidationError as err:
        raise UnreadableFile(path, _why(err)) from None
    keys = {(c.controller, c.trial, c.replicate) for c in rec.candidates}
    if rec.controller is not None:
        if rec.trial is None or (rec.controller, rec.trial, rec.replicate or 0) not in keys:
            raise UnreadableFile(path, "controller/trial: the chosen point is not a candidate")
        if rec.verdict == "none":
            raise UnreadableFile(path, "verdict: 'none' with a chosen controller")
    elif rec.verdict != "none":
        raise UnreadableFile(path, f"verdict: {rec.verdict!r} without a chosen controller")
    return decision_from_record(rec)
