"""Full-rate traces of one scenario: every sample of the closed-loop recorder, as a table.

The columns come from the recorder (:func:`ehstune.sim.closedloop.record_columns`): each
:data:`TRACE_COLUMNS` entry names the recorder column it copies, and a column whose source the
recorder does not have is left out, and ``theta_r`` (recorded always: θd without a
governor) is written only when a reference governor runs. So a new recorder column appears
in the trace by adding one entry here. ``theta``, ``omega``,
``p1``, ``p2`` are the TRUE plant state; with sensor effects on (SPEC §10) the measurements
the law read follow as ``theta_m``, ``omega_m``, ``p1_m``, ``p2_m``; with a command delay, the
clipped law output ``u_law`` (which acts ``delay_samples`` later) follows ``u``.

:func:`write_trace` writes the table as parquet or CSV, chosen by the file's suffix, atomically
(:mod:`ehstune.fileio`). Units are SI (rad, rad/s, Pa, V, s).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import pandas as pd

from ..controllers import Gains
from ..errors import ConfigError
from ..fileio import atomic_path, check_output, ensure_dir
from .closedloop import record_closed_loop, record_columns
from .governor import Governor
from .memory import check_memory
from .plant import PlantParams
from .reference import Reference
from .scenarios import ScenarioSet
from .sensors import Sensors
from .simulation import Simulation

if TYPE_CHECKING:
    from ..study import Study


class TraceColumn(NamedTuple):
    """One column of a trace file: its name, the recorder column it copies, unit, meaning."""

    name: str
    source: str
    unit: str
    text: str


#: The columns of every trace, in file order (those whose source the recorder has).
TRACE_COLUMNS: tuple[TraceColumn, ...] = (
    TraceColumn("t", "t", "s", "sample time t_k = k·Ts"),
    TraceColumn("theta", "theta_true", "rad", "true angle θ at t_k"),
    TraceColumn("theta_d", "theta_d", "rad", "reference θd(t_k)"),
    TraceColumn("theta_r", "theta_r", "rad", "governed reference the law tracks (governor on)"),
    TraceColumn("omega", "omega_true", "rad/s", "true angular speed ω at t_k"),
    TraceColumn("p1", "p1_true", "Pa", "true chamber pressure P1 at t_k"),
    TraceColumn("p2", "p2_true", "Pa", "true chamber pressure P2 at t_k"),
    TraceColumn("u_cmd", "u_cmd", "V", "law output at t_k, before the ±u_max clip"),
    TraceColumn("u", "u_act", "V", "command acting on the valve during [t_k, t_k+1)"),
    TraceColumn("x_v", "x_v", "V", "spool position at t_k (equals u for an ideal valve)"),
)

#: Added after the base columns when the study's sensor model is on: what the law read.
MEASURED_COLUMNS: tuple[TraceColumn, ...] = (
    TraceColumn("theta_m", "theta", "rad", "measured angle θm the law read at t_k"),
    TraceColumn("omega_m", "omega", "rad/s", "measured speed ωm the law read at t_k"),
    TraceColumn("p1_m", "p1", "Pa", "measured P1 the law read at t_k"),
    TraceColumn("p2_m", "p2", "Pa", "measured P2 the law read at t_k"),
)

#: Added after the base columns when the scenario delays the command (delay_samples > 0).
DELAY_COLUMNS: tuple[TraceColumn, ...] = (
    TraceColumn("u_law", "u", "V", "clipped law output at t_k (acts delay_samples later)"),
)

#: Trace file suffix → format.
TRACE_FORMATS: dict[str, str] = {".parquet": "parquet", ".csv": "csv"}


class Trace(NamedTuple):
    """One scenario's full-rate trace: ``frame`` (n samples × columns, SI) and its origin."""

    frame: pd.DataFrame
    scenario: int  # index in the scenario set
    diverged: bool  # True: the run diverged after the last row (n < the time grid)
    n_steps: int  # samples of the whole time grid


def trace_columns(
    controller: str, sensors: bool = False, delay: bool = False, governed: bool = False
) -> list[str]:
    """Names of the trace columns of ``controller`` (recorder columns it has, see above)."""
    have = set(record_columns(controller))
    cols = [c for c in _spec(sensors, delay, governed) if c.source in have]
    return [c.name for c in cols]


def column_units() -> dict[str, str]:
    """Trace column name → unit, for every column a trace may have."""
    return {c.name: c.unit for c in (*TRACE_COLUMNS, *MEASURED_COLUMNS, *DELAY_COLUMNS)}


def _spec(sensors: bool, delay: bool, governed: bool) -> tuple[TraceColumn, ...]:
    out: list[TraceColumn] = []
    for c in TRACE_COLUMNS:
        if c.name == "theta_r" and not governed:
            continue
        out.append(c)
        if delay and c.name == "u":
            out.extend(DELAY_COLUMNS)
    return (*out, *(MEASURED_COLUMNS if sensors else ()))


def check_trace_path(path: str | Path) -> Path:
    """``path`` as a Path, or ConfigError (key ``trace``) unless it ends in .parquet or .csv."""
    p = Path(path)
    if p.suffix.lower() not in TRACE_FORMATS:
        raise ConfigError(
            "trace", f"unsupported trace format {p.suffix or p.name!r} (use .parquet or .csv)"
        )
    return p


def check_scenario_index(index: int, scenarios: ScenarioSet) -> int:
    """``index`` if it names a scenario of ``scenarios``, else ConfigError (key ``scenario``)."""
    n = len(scenarios)
    if not 0 <= index < n:
        raise ConfigError("scenario", f"{index} is not a scenario index of the set (0 to {n - 1})")
    return index


def record_trace(
    plant: PlantParams,
    gains: Gains,
    scenarios: ScenarioSet,
    index: int,
    sim: Simulation,
    ref: Reference,
    sensors: Sensors,
    hf_cutoff_hz: float = 50.0,
    governor: Governor | None = None,
) -> Trace:
    """Every sample of scenario ``index`` with ``gains`` (the recorder's run, SPEC §10 effects
    of ``plant``, ``sensors`` and the scenario included) as a :class:`Trace`.

    ``plant``, ``sim``, ``ref``, ``sensors`` are a study's ``plant``, ``simulation``,
    ``reference`` and ``sensors``; ``governor`` the reference governor in front of the law
    (none or off: the law tracks θd, and the trace has no ``theta_r``). A diverged run keeps
    the samples before the divergence.
    """
    check_scenario_index(index, scenarios)
    rec_cols = record_columns(gains.kind)
    check_memory(
        sim.n_steps * 8 * (len(rec_cols) + len(TRACE_COLUMNS) + 5),
        f"a full-rate trace of {sim.n_steps} samples",
        "trace",
    )
    raw, diverged = record_closed_loop(
        plant, gains, scenarios, index, sim, ref, sensors=sensors, hf_cutoff_hz=hf_cutoff_hz,
        governor=governor,
    )  # fmt: skip
    delay = bool(scenarios.effect("delay_samples")[index] > 0)
    pos = {n: j for j, n in enumerate(rec_cols)}
    governed = governor is not None and governor.on
    cols = [c for c in _spec(sensors.active, delay, governed) if c.source in pos]
    frame = pd.DataFrame({c.name: np.ascontiguousarray(raw[:, pos[c.source]]) for c in cols})
    return Trace(frame, index, diverged, sim.n_steps)


def study_trace(
    study: Study,
    gains: Gains,
    scenarios: ScenarioSet,
    index: int,
    governor: Governor | None = None,
) -> Trace:
    """:func:`record_trace` with the settings of ``study``, on ``scenarios`` (its set, or the
    set stored with its results); ``governor`` replaces the study's ``[governor]`` (a trial's
    tuned parameters)."""
    st = study
    return record_trace(
        st.plant, gains, scenarios, index, st.simulation, st.reference, st.sensors,
        st.objectives.hf_cutoff_hz, st.governor if governor is None else governor,
    )  # fmt: skip


def write_trace(frame: pd.DataFrame, path: str | Path) -> Path:
    """Write ``frame`` to ``path`` as parquet or CSV (by suffix), atomically; returns the path.

    CSV floats are written with 17 significant digits, so they read back bit for bit. The path
    follows :func:`ehstune.fileio.check_output` (no symlink, no file of a results or export
    directory).
    """
    p = check_output(check_trace_path(path), what="a trace")
    ensure_dir(p.parent)
    with atomic_path(p) as tmp:
        if TRACE_FORMATS[p.suffix.lower()] == "parquet":
            frame.to_parquet(tmp, index=False)
        else:
            frame.to_csv(tmp, index=False, float_format="%.17g")
    return p
