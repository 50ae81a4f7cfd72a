"""Reading gain sets from the command line and from files.

A gains file given to ``--gains`` is a flat JSON object ``{name: value}`` with the SPEC §3.4
names. Richer exported gains files are handled by :mod:`ehstune.deploy.gainsfile`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

from pydantic import ValidationError

from .controllers import Gains, UnknownController, get
from .errors import ConfigError
from .inputfiles import read_json


def _validated(
    controller: str, values: dict[str, float], options: Mapping[str, str] | None, src: str
) -> Gains:
    spec = get(controller)
    for d in spec.derived:
        if d.name in values:
            raise ConfigError(d.name, f"{d.name} is derived ({d.formula}) and cannot be given", src)
    unknown = sorted(set(values) - set(spec.gain_names))
    if unknown:
        raise ConfigError(
            unknown[0], f"not a gain of {controller} (gains: {', '.join(spec.gain_names)})", src
        )
    try:
        return spec.make_gains(values, options)
    except ValidationError as err:
        first = err.errors()[0]
        key = ".".join(str(p) for p in first["loc"]) or "gains"
        raise ConfigError(
            key.replace("lambda_", "lambda"), first["msg"].removeprefix("Value error, "), src
        ) from None


#: Largest gains file read (an exported gains.json is about 5 kB).
MAX_GAINS_FILE_BYTES = 1 << 20


def read_flat_gains(path: str | Path) -> dict[str, float]:
    """Read a flat ``{name: value}`` JSON object of finite numbers; raises ConfigError."""
    p = Path(path)
    data = read_json(p, "gains file")
    if not isinstance(data, dict):
        raise ConfigError("", "a gains file must be a JSON object {name: value}", str(p))
    if "schema_version" in data and isinstance(data.get("gains"), dict):
        data = data["gains"]  # an exported gains file: its flat gain table
        data = {k: v for k, v in data.items() if k != "eps"}
    out: dict[str, float] = {}
    for k, v in data.items():
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ConfigError(str(k), f"must be a finite number (got {str(v)[:40]})", str(p))
        out[str(k)] = float(v)
    return out


def parse_assignments(items: Sequence[str]) -> dict[str, float]:
    """Parse ``NAME=VALUE`` strings into a mapping; raises ConfigError naming the bad item."""
    out: dict[str, float] = {}
    for item in items:
        name, sep, val = item.partition("=")
        if not sep or not name:
            raise ConfigError("sets", f"expected NAME=VALUE, got {item!r}")
        try:
            x = float(val)
        except ValueError:
            raise ConfigError(f"sets {name}", f"not a number: {val!r}") from None
        if not math.isfinite(x):
            raise ConfigError(f"sets {name}", "must be finite")
        out[name.strip()] = x
    return out


def resolve_gains(
    controller: str,
    source: str | None,
    sets: Sequence[str] = (),
    options: Mapping[str, str] | None = None,
) -> Gains:
    """Gains from ``source`` (``"paper"``, a JSON file, or None = paper) with ``NAME=VALUE``
    overrides applied on top and the controller ``options``. Raises ConfigError for anything
    invalid (a controller without paper gains and ``source`` paper included)."""
    try:
        spec = get(controller)
    except UnknownController as err:
        raise ConfigError("controller", str(err)) from None
    if source is None or source == "paper":
        if spec.paper is None:
            raise ConfigError("gains", f"{controller} has no paper gains; give a gains file")
        base = dict(spec.paper)
        src = "the paper's gains"
    else:
        base = read_flat_gains(source)
        src = str(source)
    base.update(parse_assignments(sets))
    return _validated(controller, base, options, src)


def parse_options(items: Sequence[str]) -> dict[str, str]:
    """``NAME=VALUE`` controller options (``--option``); raises ConfigError naming the item."""
    out: dict[str, str] = {}
    for item in items:
        name, sep, val = item.partition("=")
        if not sep or not name.strip() or not val.strip():
            raise ConfigError("--option", f"expected NAME=VALUE, got {item!r}")
        out[name.strip()] = val.strip()
    return out


def check_options(controller: str, options: Mapping[str, str], key: str = "--option") -> None:
    """ConfigError unless every option is one of ``controller``'s with an allowed value."""
    spec = get(controller)
    known = {o.name: o for o in spec.options}
    for k, v in options.items():
        if k not in known:
            have = ", ".join(known) or "none"
            raise ConfigError(key, f"{k!r} is not an option of {controller} (options: {have})")
        if v not in known[k].choices:
            raise ConfigError(key, f"{k} must be one of {', '.join(known[k].choices)} (got {v!r})")


def guess_controller(names: set[str], candidates: Sequence[str]) -> str | None:
    """The first of ``candidates`` whose gains are exactly what ``names`` can be: every name
    one of its gains, every gain without a default present."""
    for c in candidates:
        spec = get(c)
        required = {g.name for g in spec.gains if g.default is None}
        if names <= set(spec.gain_names) and required <= names:
            return c
    return None
