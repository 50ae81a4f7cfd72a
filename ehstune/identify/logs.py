"""Rig logs (SPEC §12): reading and validating one experiment per CSV or Parquet file.

A log has ``t`` [s], ``u`` [V] (the command applied to the valve, after the clip) and
``theta`` [rad], optionally ``omega`` [rad/s], ``p1``, ``p2`` [Pa]; other columns are ignored.
Every defect is a one-line :class:`LogError` naming the file and the column: a missing
required column, a value that is not a finite number, a decreasing or non-uniform ``t``, a
log shorter than :data:`MIN_DURATION_S`, a sample time other than the study's (unless
resampling is asked for, :mod:`ehstune.identify.resample`), and units
that are evidently off (degrees for ``theta``, bar for ``p1``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import ConfigError

#: Columns every log has, and those it may have (SPEC §12).
REQUIRED_COLUMNS: tuple[str, ...] = ("t", "u", "theta")
OPTIONAL_COLUMNS: tuple[str, ...] = ("omega", "p1", "p2")
#: Shortest usable log [s].
MIN_DURATION_S = 0.2
#: Largest relative deviation of a sample interval from the log's mean interval.
UNIFORM_TOLERANCE = 1e-3
#: Largest log file read [bytes] (a 10 kHz log of an hour is ~2 GB of CSV; refuse beyond).
MAX_LOG_BYTES = 512 * 1024 * 1024


class LogError(ConfigError):
    """A log file is unreadable or not a usable log (one line: file, column, what)."""


@dataclass(frozen=True)
class RigLog:
    """One validated experiment, SI units; every array has shape (n,).

    ``omega``, ``p1``, ``p2`` are None when the log does not have them; ``ts`` [s] is the
    sample interval, ``source`` the file it came from."""

    source: str
    t: np.ndarray
    u: np.ndarray
    theta: np.ndarray
    omega: np.ndarray | None
    p1: np.ndarray | None
    p2: np.ndarray | None
    ts: float
    resampled_from: float | None = None  # s, the file's sample time when resampled

    @property
    def n(self) -> int:
        return int(self.t.size)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    @property
    def has_pressures(self) -> bool:
        return self.p1 is not None and self.p2 is not None

    def channel(self, name: str) -> np.ndarray | None:
        """The measured channel ``name`` (theta, omega, p1, p2), None when not logged."""
        return {"theta": self.theta, "omega": self.omega, "p1": self.p1, "p2": self.p2}[name]

    def describe(self) -> dict[str, object]:
        """JSON-ready summary for identification.json's ``logs``/``validation`` lists."""
        return {
            "file": self.source,
            "samples": self.n,
            "duration_s": self.duration,
            "sample_time_s": self.ts,
            "columns": ["t", "u", "theta"]
            + [c for c in OPTIONAL_COLUMNS if self.channel(c) is not None],
            **({"resampled_from_s": self.resampled_from} if self.resampled_from else {}),
        }


def _frame(path: Path) -> pd.DataFrame:
    src = str(path)
    if not path.is_file():
        raise LogError("", "no such log file", src)
    if path.stat().st_size > MAX_LOG_BYTES:
        raise LogError("", f"larger than {MAX_LOG_BYTES} bytes", src)
    suffix = path.suffix.lower()
    try:
        if suffix == ".parquet":
            return pd.read_parquet(path)
        if suffix == ".csv":
            return pd.read_csv(path)
    except Exception as err:  # any reader failure is a damaged file: one line, no traceback
        raise LogError("", f"cannot read the log ({type(err).__name__}: {err})", src) from None
    raise LogError(
        "", f"unsupported log format {suffix or path.name!r} (use .csv or .parquet)", src
    )


def _column(df: pd.DataFrame, name: str, src: str) -> np.ndarray:
    try:
        a = pd.to_numeric(df[name], errors="raise").to_numpy(dtype=np.float64)
    except (ValueError, TypeError):
        raise LogError(name, "holds a value that is not a number", src) from None
    bad = ~np.isfinite(a)
    if bad.any():
        k = int(np.argmax(bad))
        raise LogError(name, f"is not finite (NaN or inf) at row {k}", src)
    return a


def _check_time(
    t: np.ndarray, src: str, sample_time: float | None, resample: bool = False
) -> float:
    if t.size < 3:
        raise LogError("t", f"has {t.size} samples; a log needs at least 3", src)
    dt = np.diff(t)
    if (dt <= 0.0).any():
        k = int(np.argmax(dt <= 0.0))
        raise LogError(
            "t", f"does not increase at row {k + 1} ({t[k]:.9g} → {t[k + 1]:.9g} s)", src
        )
    ts = float((t[-1] - t[0]) / (t.size - 1))
    dev = np.abs(dt - ts) / ts
    if (dev > UNIFORM_TOLERANCE).any():
        k = int(np.argmax(dev > UNIFORM_TOLERANCE))
        raise LogError(
            "t",
            f"is not uniformly sampled (interval {dt[k]:.6g} s at row {k + 1}, mean {ts:.6g} s)",
            src,
        )
    if t[-1] - t[0] < MIN_DURATION_S:
        raise LogError(
            "t", f"spans {t[-1] - t[0]:.4g} s; a log needs at least {MIN_DURATION_S} s", src
        )
    off = sample_time is not None and abs(ts - sample_time) > UNIFORM_TOLERANCE * sample_time
    if off and not resample:
        raise LogError(
            "t",
            f"sample time {ts:.6g} s differs from the study's simulation.sample_time "
            f"{sample_time:.6g} s (pass --resample, or set the study's sample time)",
            src,
        )
    return ts


def _check_units(
    name: str, a: np.ndarray, src: str, theta_limit: float | None, ps: float | None
) -> None:
    """Units evidently off: θ beyond the stroke (degrees?), pressures far below supply (bar?)."""
    if name == "theta" and theta_limit is not None and np.abs(a).max() > theta_limit:
        raise LogError(
            name,
            f"reaches {np.abs(a).max():.4g}, beyond the stroke ±{theta_limit:.4g} rad "
            "(theta is in radians; degrees?)",
            src,
        )
    if name in ("p1", "p2") and ps is not None and np.abs(a).max() < 1e-3 * ps:
        raise LogError(
            name,
            f"peaks at {np.abs(a).max():.4g}, below 1/1000 of the supply pressure "
            f"{ps:.4g} Pa (pressures are in Pa; bar or MPa?)",
            src,
        )


def read_log(
    path: str | Path,
    sample_time: float | None = None,
    theta_limit: float | None = None,
    supply_pressure: float | None = None,
    resample: bool = False,
) -> RigLog:
    """Read and validate the log ``path`` (.csv with a header row, or .parquet).

    ``sample_time`` [s]: the study's, which the log must have (None: any) unless
    ``resample``: then a faster log is decimated to it (:mod:`ehstune.identify.resample`);
    ``theta_limit`` [rad] and ``supply_pressure`` [Pa]: for the units check (None: none).
    Raises :class:`LogError` naming the file and the column."""
    p = Path(path)
    src = str(p)
    df = _frame(p)
    for c in REQUIRED_COLUMNS:
        if c not in df.columns:
            raise LogError(c, "required column is missing (a log needs t, u, theta)", src)
    t = _column(df, "t", src)
    ts = _check_time(t, src, sample_time, resample)
    cols: dict[str, np.ndarray | None] = {}
    for c in ("u", "theta", *OPTIONAL_COLUMNS):
        cols[c] = _column(df, c, src) if c in df.columns else None
        if cols[c] is not None:
            _check_units(c, cols[c], src, theta_limit, supply_pressure)  # type: ignore[arg-type]
    if (cols["p1"] is None) != (cols["p2"] is None):
        missing = "p2" if cols["p2"] is None else "p1"
        raise LogError(missing, "is missing while the other pressure is logged (give both)", src)
    u, theta = cols["u"], cols["theta"]
    assert u is not None and theta is not None
    log = RigLog(src, t - t[0], u, theta, cols["omega"], cols["p1"], cols["p2"], ts)
    if resample and sample_time is not None:
        from .resample import resample as to_study_rate

        log = to_study_rate(log, sample_time)
    return log


def read_logs(
    paths: list[str] | list[Path],
    sample_time: float | None = None,
    theta_limit: float | None = None,
    supply_pressure: float | None = None,
    resample: bool = False,
) -> list[RigLog]:
    """:func:`read_log` of every path, in order."""
    return [read_log(p, sample_time, theta_limit, supply_pressure, resample) for p in paths]
