"""A TOML writer for the plain data a validated study dumps to (tables, arrays, scalars).

Only what :meth:`ehstune.study.Study.model_dump` produces: nested dicts become ``[tables]``,
lists of dicts ``[[arrays of tables]]``, ``None`` is left out (the key's default), floats are
written with ``repr`` (they read back bit for bit). Non-finite floats are refused.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

_BARE = re.compile(r"[A-Za-z0-9_-]+")


def _key(k: str) -> str:
    return k if _BARE.fullmatch(k) else json.dumps(k, ensure_ascii=False)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"TOML has no value for {v!r} here")
        return repr(float(v))
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        items = [f"{_key(k)} = {_value(x)}" for k, x in v.items() if x is not None]
        return "{ " + ", ".join(items) + " }" if items else "{}"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _is_table_list(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _emit(prefix: str, d: dict[str, Any], out: list[str]) -> None:
    for k, v in d.items():
        if v is None or isinstance(v, dict) or _is_table_list(v):
            continue
        out.append(f"{_key(k)} = {_value(v)}")
    for k, v in d.items():
        name = f"{prefix}.{_key(k)}" if prefix else _key(k)
        if isinstance(v, dict):
            out += ["", f"[{name}]"]
            _emit(name, v, out)
        elif _is_table_list(v):
            for item in v:
                out += ["", f"[[{name}]]"]
                _emit(name, item, out)


def dumps(d: dict[str, Any], header: str = "") -> str:
    """TOML text of ``d``; ``header`` lines are written first as comments."""
    out = [f"# {line}" if line else "#" for line in header.splitlines()]
    _emit("", d, out)
    return "\n".join(out).lstrip("\n") + "\n"
