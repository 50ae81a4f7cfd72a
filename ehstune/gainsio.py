"""Reading gain sets from the command line and from files.

A gains file given to ``--gains`` is a flat JSON object ``{name: value}`` with the SPEC §3.4
names. Richer exported gains files are handled by :mod:`ehstune.deploy.gainsfile`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

from pydantic import ValidationError

from .controllers import GAIN_NAMES, PAPER_GAINS, Controller, Gains, make_gains
from .errors import ConfigError


def _validated(
    controller: Controller, values: dict[str, float], cross_term: str, src: str
) -> Gains:
    if "eps" in values:
        raise ConfigError("eps", "eps is derived from eta2 and eta3 and cannot be given", src)
    unknown = sorted(set(values) - set(GAIN_NAMES[controller]))
    if unknown:
        raise ConfigError(
            unknown[0],
            f"not a gain of {controller} (gains: {', '.join(GAIN_NAMES[controller])})",
            src,
        )
    try:
        return make_gains(controller, values, cross_term)
    except ValidationError as err:
        first = err.errors()[0]
        key = ".".join(str(p) for p in first["loc"]) or "gains"
        raise ConfigError(
            key.replace("lambda_", "lambda"), first["msg"].removeprefix("Value error, "), src
        ) from None


def read_flat_gains(path: str | Path) -> dict[str, float]:
    """Read a flat ``{name: value}`` JSON object of finite numbers; raises ConfigError."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError("", f"cannot read gains file ({err})", str(p)) from None
    except json.JSONDecodeError as err:
        raise ConfigError("", f"invalid JSON: {err}", str(p)) from None
    if not isinstance(data, dict):
        raise ConfigError("", "a gains file must be a JSON object {name: value}", str(p))
    if "schema_version" in data and isinstance(data.get("gains"), dict):
        data = data["gains"]  # an exported gains file: its flat gain table
        data = {k: v for k, v in data.items() if k != "eps"}
    out: dict[str, float] = {}
    for k, v in data.items():
        try:
            ok = not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v)
        except OverflowError:  # an integer too large for a float
            ok = False
        if not ok:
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
    controller: Controller, source: str | None, sets: Sequence[str] = (), cross_term: str = "paper"
) -> Gains:
    """Gains from ``source`` (``"paper"``, a JSON file, or None = paper) with ``NAME=VALUE``
    overrides applied on top. Raises ConfigError for anything invalid."""
    if source is None or source == "paper":
        base = dict(PAPER_GAINS[controller])
        src = "the paper's gains"
    else:
        base = read_flat_gains(source)
        src = str(source)
    base.update(parse_assignments(sets))
    return _validated(controller, base, cross_term, src)
