"""Search spaces of a study file: ``[search.<controller>]`` and ``[search.governor]``.

A range is a number (fixed), ``[low, high]`` or ``[low, high, "log"]``; a gain a section
leaves out keeps its controller spec's default range. Each section is validated against the
registered controller spec (or the governor's searchable parameters) and raises ValueError
with the key path; :mod:`ehstune.study` turns those into one-line ConfigErrors.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    ValidationError,
    model_serializer,
    model_validator,
)

from .controllers import REGISTRY, ControllerSpec, get, names
from .sim.governor import SEARCHABLE as GOV_SEARCHABLE
from .sim.governor import Governor

_FROZEN = ConfigDict(frozen=True, extra="forbid", strict=True)


def _as_range(v: Any) -> Any:
    if isinstance(v, GainRange | dict):
        return v
    if isinstance(v, bool):
        raise ValueError("expected a number or [low, high] or [low, high, 'log']")
    if isinstance(v, int | float):
        return {"low": float(v), "high": float(v), "log": False}
    if isinstance(v, list) and len(v) in (2, 3):
        if len(v) == 3 and v[2] != "log":
            raise ValueError("the third element of a range must be 'log'")
        if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v[:2]):
            raise ValueError("range bounds must be numbers")
        return {"low": float(v[0]), "high": float(v[1]), "log": len(v) == 3}
    raise ValueError("expected a number or [low, high] or [low, high, 'log']")


class GainRange(BaseModel):
    """A search range; ``low == high`` is a fixed value (strict: no bool or string for a
    bound, no number for ``log``)."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    low: float
    high: float
    log: bool = False

    @model_validator(mode="after")
    def _check(self) -> GainRange:
        if not (math.isfinite(self.low) and math.isfinite(self.high)):
            raise ValueError("range bounds must be finite")
        if self.low > self.high:
            raise ValueError("the low bound must not exceed the high bound")
        if self.log and self.low <= 0.0:
            raise ValueError("a log range needs low > 0")
        return self

    @property
    def fixed(self) -> bool:
        return self.low == self.high

    @model_serializer
    def _dump(self) -> float | list[float | str]:
        """Serialise in the study-file form: a number, [low, high] or [low, high, "log"]."""
        if self.fixed:
            return self.low
        return [self.low, self.high, "log"] if self.log else [self.low, self.high]


RangeField = Annotated[GainRange, BeforeValidator(_as_range)]


def _default_range(spec: ControllerSpec, name: str) -> GainRange:
    g = next(x for x in spec.gains if x.name == name)
    lo, hi, scale = g.search
    return GainRange(low=lo, high=hi, log=scale == "log")


class ControllerSearch(BaseModel):
    """One ``[search.<controller>]`` section: a range per gain (default: the spec's) and the
    controller's options. Validated against the registered spec of ``controller``."""

    model_config = _FROZEN

    controller: str
    ranges: dict[str, GainRange]
    options: dict[str, str]

    @model_serializer
    def _dump(self) -> dict[str, Any]:
        """The study-file form: gain ranges by name, then the options."""
        return {**{k: r._dump() for k, r in self.ranges.items()}, **self.options}


def _search_section(controller: str, raw: Any) -> ControllerSearch:
    if isinstance(raw, ControllerSearch):
        return raw
    if not isinstance(raw, dict):
        raise ValueError(f"search.{controller} must be a table")
    spec = get(controller)
    known = {*spec.gain_names, *(o.name for o in spec.options)}
    for k in raw:
        if k not in known:
            raise ValueError(
                f"search.{controller}.{k}: unknown key (gains: {', '.join(spec.gain_names)}"
                + (
                    f"; options: {', '.join(o.name for o in spec.options)})"
                    if spec.options
                    else ")"
                )
            )
    ranges = {}
    for g in spec.gains:
        if g.name not in raw:
            ranges[g.name] = _default_range(spec, g.name)
            continue
        try:
            r = GainRange.model_validate(_as_range(raw[g.name]))
        except (ValueError, ValidationError) as err:
            msg = err.errors()[0]["msg"] if isinstance(err, ValidationError) else str(err)
            raise ValueError(
                f"search.{controller}.{g.name}: {msg.removeprefix('Value error, ')}"
            ) from None
        if (r.low < g.low) if g.inclusive else (r.low <= g.low):
            rel = ">=" if g.inclusive else ">"
            raise ValueError(
                f"search.{controller}.{g.name}: the gain must be {rel} {g.low:g}, "
                f"so low must be {rel} {g.low:g}"
            )
        if r.high > g.high:
            raise ValueError(
                f"search.{controller}.{g.name}: the gain must be <= {g.high:g}, "
                f"so high must be <= {g.high:g}"
            )
        ranges[g.name] = r
    options = {}
    for o in spec.options:
        v = raw.get(o.name, o.default)
        if v not in o.choices:
            raise ValueError(
                f"search.{controller}.{o.name}: expected one of {', '.join(o.choices)} (got {v!r})"
            )
        options[o.name] = v
    return ControllerSearch(controller=controller, ranges=ranges, options=options)


def _governor_search(raw: Any) -> ControllerSearch:
    """``[search.governor]``: a range or a fixed value per searchable governor parameter; the
    parameters not given keep their ``[governor]`` value (checked against the section by the
    study)."""
    if isinstance(raw, ControllerSearch):
        return raw
    if not isinstance(raw, dict):
        raise ValueError("search.governor must be a table")
    ranges = {}
    for k, v in raw.items():
        if k not in GOV_SEARCHABLE:
            raise ValueError(
                f"search.governor.{k}: unknown key (parameters: {', '.join(GOV_SEARCHABLE)})"
            )
        try:
            r = GainRange.model_validate(_as_range(v))
            for end in (r.low, r.high):
                Governor.model_validate({"kind": "rate", k: end})
        except ValidationError as err:
            msg = err.errors()[0]["msg"]
            raise ValueError(f"search.governor.{k}: {msg.removeprefix('Value error, ')}") from None
        except ValueError as err:
            raise ValueError(f"search.governor.{k}: {err}") from None
        ranges[k] = r
    return ControllerSearch(controller=GOVERNOR_KEY, ranges=ranges, options={})


def _search(v: Any) -> Any:
    if v is None:
        return {}
    if not isinstance(v, dict):
        raise ValueError("[search] must be a table of [search.<controller>] sections")
    out = {}
    for name, raw in v.items():
        if name == GOVERNOR_KEY:
            out[name] = _governor_search(raw)
            continue
        if name not in REGISTRY:
            raise ValueError(
                f"search.{name}: unknown controller (registered: {', '.join(names())})"
            )
        out[name] = _search_section(name, raw)
    return out


Search = Annotated[dict[str, ControllerSearch], BeforeValidator(_search)]
#: The ``[search]`` section of the governor's parameters (no controller may take the name).
GOVERNOR_KEY = "governor"
