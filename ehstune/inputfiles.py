"""One safe reader for every JSON and TOML input (studies, gains files, results files).

Every failure is a one-line :class:`~ehstune.errors.InputFileError` (or the subclass the caller
asks for) naming the file and, where there is one, the key. The limits:

- the file must be a regular file of at most ``max_bytes`` (:data:`MAX_INPUT_BYTES` = 1 MiB for
  study and gains files, :data:`MAX_RESULTS_JSON_BYTES` for JSON written by ehstune itself);
- the text must be valid UTF-8;
- nesting at most :data:`MAX_DEPTH` levels of arrays and tables;
- integers must fit 64 bits (TOML's own limit; it also keeps Python's 4300-digit int-str
  limit from raising a bare ``ValueError``);
- floats must be finite: NaN/Infinity literals (and overflowing literals such as ``1e999``) are
  refused wherever they occur, since no input of ehstune has a use for them.
"""

from __future__ import annotations

import json
import math
import os
import re
import stat
import tomllib
from pathlib import Path
from typing import Any

from .errors import ConfigError, InputFileError

#: Largest study or gains file [bytes].
MAX_INPUT_BYTES = 1 << 20
#: Largest JSON file of a results or export directory (``study.json``, ``limit.json``) [bytes].
MAX_RESULTS_JSON_BYTES = 16 << 20
#: Deepest nesting of arrays and tables (ehstune's own files need 6).
MAX_DEPTH = 32
#: Integers must lie in the signed 64-bit range, as in TOML.
INT_MIN, INT_MAX = -(2**63), 2**63 - 1


class _BigInt:
    """Placeholder for a JSON integer literal too long to convert (its digit count)."""

    __slots__ = ("digits",)

    def __init__(self, digits: int) -> None:
        self.digits = digits


def _size(n: int) -> str:
    return f"{n / (1 << 20):.3g} MiB" if n >= 1 << 20 else f"{n} bytes"


def read_bytes(
    path: str | Path,
    what: str,
    max_bytes: int = MAX_INPUT_BYTES,
    error: type[ConfigError] = InputFileError,
) -> bytes:
    """The bytes of the regular file ``path`` (at most ``max_bytes``, read with that cap
    whatever its size says); a FIFO, a device or a directory is refused without reading or
    blocking. ``what`` names the kind of file in messages ("key file")."""
    p = str(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except (OSError, ValueError) as err:
        raise error("", f"cannot read {what} ({err.__class__.__name__}: {err})", p) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise error("", f"cannot read {what}: not a regular file", p)
        if st.st_size > max_bytes:
            raise error(
                "", f"{what} is {_size(st.st_size)}, above the limit of {_size(max_bytes)}", p
            )
        chunks, total = [], 0
        while total <= max_bytes:
            b = os.read(fd, max_bytes + 1 - total)
            if not b:
                break
            chunks.append(b)
            total += len(b)
    except OSError as err:
        raise error("", f"cannot read {what} ({err.__class__.__name__}: {err})", p) from None
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if len(data) > max_bytes:
        raise error("", f"{what} is above the limit of {_size(max_bytes)}", p)
    return data


def read_text(
    path: str | Path,
    what: str,
    max_bytes: int = MAX_INPUT_BYTES,
    error: type[ConfigError] = InputFileError,
) -> str:
    """The UTF-8 text of the regular file ``path`` (at most ``max_bytes``, see
    :func:`read_bytes`); ``what`` names the kind of file in messages ("study file")."""
    p = str(path)
    data = read_bytes(path, what, max_bytes, error)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        bad = data[err.start : err.start + 1].hex()
        raise error("", f"not valid UTF-8 (byte 0x{bad} at offset {err.start})", p) from None


def _join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def check_tree(data: Any, source: str | None, error: type[ConfigError] = InputFileError) -> None:
    """Refuse nesting deeper than :data:`MAX_DEPTH`, integers outside 64 bits and non-finite
    floats anywhere in parsed JSON/TOML ``data``, naming the key. Iterative (no recursion)."""
    stack: list[tuple[Any, str, int]] = [(data, "", 0)]
    while stack:
        v, key, depth = stack.pop()
        if isinstance(v, dict | list):
            if depth >= MAX_DEPTH:
                raise error(key, f"nested deeper than {MAX_DEPTH} levels", source)
            items = v.items() if isinstance(v, dict) else enumerate(v)
            stack.extend((x, _join(key, k), depth + 1) for k, x in items)
        elif isinstance(v, _BigInt):
            raise error(key, f"integer too large ({v.digits} digits; at most 64 bits)", source)
        elif isinstance(v, int) and not isinstance(v, bool) and not INT_MIN <= v <= INT_MAX:
            raise error(key, "integer too large (at most 64 bits)", source)
        elif isinstance(v, float) and not math.isfinite(v):
            raise error(key, f"Input should be a finite number (got {v!r})", source)


def _parse_int(text: str) -> int | _BigInt:
    return int(text) if len(text) <= 40 else _BigInt(len(text.lstrip("-")))


def parse_json(
    text: str, source: str | None = None, error: type[ConfigError] = InputFileError
) -> Any:
    """Parse JSON text under the limits of this module."""
    try:
        data = json.loads(text, parse_int=_parse_int)
    except json.JSONDecodeError as err:
        raise error("", f"invalid JSON: {err}", source) from None
    except RecursionError:
        raise error("", f"invalid JSON: nested deeper than {MAX_DEPTH} levels", source) from None
    check_tree(data, source, error)
    return data


_LONG_DIGITS = re.compile(r"[0-9_]{1000,}")
_TABLE = re.compile(r"^[ \t]*\[\[?[ \t]*([^\]\n]+?)[ \t]*\]", re.MULTILINE)


def _toml_key_at(text: str, pos: int) -> str:
    """Best-effort dotted key of the ``key = value`` line holding ``pos``."""
    start = text.rfind("\n", 0, pos) + 1
    key = text[start:pos].partition("=")[0].strip().strip("\"'")
    tables = [m.group(1).strip() for m in _TABLE.finditer(text, 0, start)]
    return _join(tables[-1], key) if tables else key


def parse_toml(
    text: str, source: str | None = None, error: type[ConfigError] = InputFileError
) -> dict[str, Any]:
    """Parse TOML text under the limits of this module."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise error("", f"invalid TOML: {' '.join(str(err).split())}", source) from None
    except RecursionError:
        raise error("", f"invalid TOML: nested deeper than {MAX_DEPTH} levels", source) from None
    except ValueError:  # int() of a literal beyond Python's int-str digit limit
        m = _LONG_DIGITS.search(text)
        key = _toml_key_at(text, m.start()) if m else ""
        digits = len(m.group(0).replace("_", "")) if m else 0
        raise error(key, f"integer too large ({digits} digits; at most 64 bits)", source) from None
    check_tree(data, source, error)
    return data


def read_json(
    path: str | Path,
    what: str,
    max_bytes: int = MAX_INPUT_BYTES,
    error: type[ConfigError] = InputFileError,
) -> Any:
    """Read and parse the JSON file ``path`` (see :func:`read_text` and :func:`parse_json`)."""
    return parse_json(read_text(path, what, max_bytes, error), str(path), error)


def read_toml(
    path: str | Path,
    what: str,
    max_bytes: int = MAX_INPUT_BYTES,
    error: type[ConfigError] = InputFileError,
) -> dict[str, Any]:
    """Read and parse the TOML file ``path`` (see :func:`read_text` and :func:`parse_toml`)."""
    return parse_toml(read_text(path, what, max_bytes, error), str(path), error)
