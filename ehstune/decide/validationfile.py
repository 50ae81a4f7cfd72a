"""``validation.parquet``: the cache of the validation re-simulations (format in
``docs/results-format.md``).

One row per (candidate, scenario): the candidate's key (``controller``, ``replicate``,
``trial``, ``gains_key``), ``scenario`` (the row of the validation set, or −1 for a point a
worst-case search found, described by ``scenario_json``), ``source`` (``set`` or
``search:<metric>``), every metric, ``diverged`` and ``rail_reversal_hz`` (NaN unless measured
on that scenario). The parquet schema metadata holds ``{"schema_version", "digest"}`` under
:data:`META_KEY`; a file with another digest is for other settings and is recomputed.

:func:`read_cache` never raises for a damaged file: it returns ``None`` and a one-line note.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import pandas as pd

from ..errors import one_line
from ..fileio import atomic_path
from ..sim.metrics import METRIC_NAMES

VALIDATION_FILE = "validation.parquet"
META_KEY = b"ehstune_validation"
SCHEMA_VERSION = 1
#: Largest cache file the reader accepts [bytes].
MAX_CACHE_BYTES = 1 << 30
KEY_COLUMNS = ("controller", "replicate", "trial", "gains_key")
COLUMNS: tuple[str, ...] = (
    *KEY_COLUMNS, "scenario", "source", "scenario_json", *METRIC_NAMES, "diverged",
    "rail_reversal_hz",
)  # fmt: skip
_KINDS = {
    "controller": "str", "replicate": "int", "trial": "int", "gains_key": "str",
    "scenario": "int", "source": "str", "scenario_json": "str", "diverged": "bool",
    "rail_reversal_hz": "float", **dict.fromkeys(METRIC_NAMES, "float"),
}  # fmt: skip


def empty_cache() -> pd.DataFrame:
    """A cache frame without rows, with the columns and dtypes of the file."""
    dt: dict[str, str] = {"str": "object", "int": "int64", "bool": "bool", "float": "float64"}
    return pd.DataFrame({c: pd.Series([], dtype=dt[_KINDS[c]]) for c in COLUMNS})


def _check(df: pd.DataFrame) -> str | None:
    """Why ``df`` is not a cache frame (None: it is)."""
    from pandas.api import types as pt

    for c in COLUMNS:
        if c not in df.columns:
            return f"column {c!r} is missing"
        s, kind = df[c], _KINDS[c]
        ok = {
            "str": lambda s: bool(s.map(lambda v: isinstance(v, str)).all()),
            "int": lambda s: pt.is_integer_dtype(s),
            "bool": lambda s: pt.is_bool_dtype(s),
            "float": lambda s: pt.is_float_dtype(s),
        }[kind](s)
        if not ok:
            return f"column {c!r} has dtype {s.dtype} (expected {kind})"
    if len(df) and not (df["scenario"] >= -1).all():
        return "column 'scenario' holds values below -1"
    src = df["source"]
    if len(df) and not (src.eq("set") | src.str.startswith("search:")).all():
        return "column 'source' holds values other than 'set' and 'search:<metric>'"
    if len(df) and (df["scenario"].eq(-1) & df["scenario_json"].eq("")).any():
        return "a searched scenario (scenario -1) without scenario_json"
    return None


def read_cache(path: Path, digest: str) -> tuple[pd.DataFrame | None, str | None]:
    """(cache frame, note): the frame when ``path`` holds a valid cache for ``digest``; else
    None with a one-line note (None when the file is simply absent)."""
    import pyarrow.parquet as pq

    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None, None
    except OSError as err:
        return None, one_line(f"{path}: unreadable ({err.strerror}); recomputed")
    if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_CACHE_BYTES:
        return None, f"{path}: not a regular file of at most {MAX_CACHE_BYTES} bytes; recomputed"
    try:
        table = pq.read_table(path)
        meta = json.loads((table.schema.metadata or {}).get(META_KEY, b"null"))
        df = table.to_pandas()
    except Exception as err:  # pyarrow raises many types for a damaged file
        msg = " ".join(str(err).split())[:120]
        return None, one_line(f"{path}: damaged ({err.__class__.__name__}: {msg}); recomputed")
    if not isinstance(meta, dict) or meta.get("schema_version") != SCHEMA_VERSION:
        return None, f"{path}: no validation metadata of schema {SCHEMA_VERSION}; recomputed"
    if meta.get("digest") != digest:
        return None, f"{path}: computed for other settings or scenarios; recomputed"
    why = _check(df)
    if why is not None:
        return None, one_line(f"{path}: damaged ({why}); recomputed")
    return df[list(COLUMNS)].reset_index(drop=True), None


def write_cache(path: Path, df: pd.DataFrame, digest: str) -> Path:
    """Write the cache frame ``df`` with ``digest`` in its metadata, atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df[list(COLUMNS)].reset_index(drop=True), preserve_index=False)
    meta = dict(table.schema.metadata or {})
    meta[META_KEY] = json.dumps({"schema_version": SCHEMA_VERSION, "digest": digest}).encode()
    table = table.replace_schema_metadata(meta)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return path
