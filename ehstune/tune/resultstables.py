"""Validated readers of the report's CSV tables, ``fronts.csv`` and ``dominance.csv``
(formats: ``docs/results-format.md``), in the manner of :mod:`.resultsfiles`.

Both files are optional: a reader returns ``None`` when the file is absent and raises
:class:`~.resultsfiles.UnreadableFile` (one line: the file and why) when it is damaged: not
UTF-8, too large, not a CSV table, a missing or repeated column, a row of the wrong length,
a cell that is not what its column holds. Numbers are finite, or empty / ``nan`` for NaN (a
gain column of another controller's rows, the diagonal of the dominance matrix); a
stability margin may also be ±inf.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd

from .resultsfiles import UnreadableFile, csv_rows

FRONTS_FILE = "fronts.csv"
DOMINANCE_FILE = "dominance.csv"
_BOOLEANS = {"True": True, "False": False, "true": True, "false": False}

Cell = Callable[[str, str, int, Path], Any]


def _number(text: str, col: str, line: int, path: Path) -> float:
    if text.strip() in ("", "nan", "NaN"):
        return math.nan
    try:
        x = float(text)
    except ValueError:
        raise UnreadableFile(path, f"line {line}: {col}: not a number ({text[:40]!r})") from None
    if not math.isfinite(x):
        raise UnreadableFile(path, f"line {line}: {col}: not a finite number ({text[:40]!r})")
    return x


def _margin(text: str, col: str, line: int, path: Path) -> float:
    """A stability margin: a number, NaN or ±inf (a check that holds for any gain)."""
    if text.strip() in ("inf", "-inf"):
        return float(text)
    return _number(text, col, line, path)


def _integer(text: str, col: str, line: int, path: Path) -> int:
    try:
        return int(text)
    except ValueError:
        raise UnreadableFile(path, f"line {line}: {col}: not an integer ({text[:40]!r})") from None


def _boolean(text: str, col: str, line: int, path: Path) -> bool:
    if text not in _BOOLEANS:
        raise UnreadableFile(path, f"line {line}: {col}: not True or False ({text[:40]!r})")
    return _BOOLEANS[text]


def _name(text: str, col: str, line: int, path: Path) -> str:
    if not text.strip():
        raise UnreadableFile(path, f"line {line}: {col}: empty")
    return text


def _kind(kinds: dict[str, Cell], col: str) -> Cell:
    return kinds.get(col, _margin if col.startswith("margin_") else _number)


def _read_table(
    path: Path, required: tuple[str, ...], kinds: dict[str, Cell]
) -> pd.DataFrame | None:
    """The CSV table at ``path``: a header holding ``required``, each cell parsed by the
    reader of its column in ``kinds`` (numbers for the others); None when absent."""
    rows = csv_rows(path, "empty (expected a header row)")
    if rows is None:
        return None
    header = rows[0]
    missing = [c for c in required if c not in header]
    if missing:
        raise UnreadableFile(path, f"header: missing column {', '.join(missing)}")
    if len(set(header)) != len(header) or not all(h.strip() for h in header):
        raise UnreadableFile(path, "header: a column name is empty or repeated")
    table: dict[str, list[Any]] = {c: [] for c in header}
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise UnreadableFile(path, f"line {i}: {len(row)} fields, expected {len(header)}")
        for col, cell in zip(header, row, strict=True):
            table[col].append(_kind(kinds, col)(cell, col, i, path))
    frame = pd.DataFrame(table)
    for col in header:
        if _kind(kinds, col) in (_number, _margin):
            frame[col] = frame[col].astype(float)
    return frame


def read_fronts(results_dir: str | Path) -> pd.DataFrame | None:
    """``fronts.csv``: ``controller`` (a name), ``trial`` (an integer), ``recommended`` and
    ``is_paper`` (booleans), every other column a number (``margin_<check>`` may be ±inf);
    ``None`` when absent,
    :class:`UnreadableFile` when damaged."""
    kinds: dict[str, Cell] = {
        "controller": _name, "trial": _integer, "recommended": _boolean, "is_paper": _boolean
    }  # fmt: skip
    frame = _read_table(
        Path(results_dir) / FRONTS_FILE, ("controller", "trial", "recommended"), kinds
    )
    if frame is not None and len(frame) == 0:  # typed columns, as pandas reads an empty table
        frame = frame.astype({"trial": int, "recommended": bool})
    return frame


def read_dominance(results_dir: str | Path) -> pd.DataFrame | None:
    """``dominance.csv``: ``controller`` (a name), ``hypervolume`` and one column per
    dominated controller (numbers, empty on the diagonal); ``None`` when absent,
    :class:`UnreadableFile` when damaged."""
    path = Path(results_dir) / DOMINANCE_FILE
    return _read_table(path, ("controller", "hypervolume"), {"controller": _name})
