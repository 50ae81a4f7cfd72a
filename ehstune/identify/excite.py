"""Excitation experiments for identification: a reference and a command dither (SPEC §12).

A rig runs the experiment under its existing controller: the controller tracks the
*reference* θ_ref(t) (low band, 0.5 Hz to :attr:`ExciteOptions.ref_max_hz`: it moves the
load through the stroke, so friction, B and the flow gain show), and the *dither* u_d(t)
[V] is added to the controller's command before the ±u_max clip (high band, from
``dither_min_hz`` to twice the hydraulic natural frequency: it shakes the valve and the oil
column, so β, the leakage and the valve's dynamics show).

- ``multisine``: reference of 8 log-spaced sines (Schroeder phases), dither of 16;
- ``chirp``: a linear chirp for both, over the whole duration;
- ``prbs``: the multisine reference and a pseudo-random binary dither (a maximum-length
  shift-register sequence), clocked at twice the dither's top frequency.

The reference's amplitudes are scaled so that its peak speed needs at most
:attr:`ExciteOptions.flow_share` of the valve's flow at half the supply pressure, and so
that the stroke is respected. :func:`excite` then checks the experiment on the study's own
model: the closed loop with the study's controller that saturates least (its paper gains),
or with the controller and gains the rig actually runs (``gains``, ``excite --gains``),
tracking the reference (the kernel's recorder), and the dither replayed open loop on top of that
loop's command, re-started from its state every 0.1 s. If the angle leaves
``stroke_share`` of the stroke, the spool or the command saturates on more than
``max_saturation`` of the samples, amplitudes are scaled by 0.7 and the check repeats.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field
from scipy.signal import max_len_seq

from ..controllers import Gains, paper_gains
from ..errors import ConfigError
from ..fileio import atomic_path, check_output, ensure_dir
from ..sim.reference import ChirpReference, Component, MultisineReference, Reference
from ..sim.trace import Trace, study_trace
from ..study import Study
from .identification import start_values
from .model import PlantModel
from .segments import segment_starts
from .simlogs import truth_study

Kind = Literal["multisine", "chirp", "prbs"]
KINDS: tuple[str, ...] = ("multisine", "chirp", "prbs")


class ExciteOptions(BaseModel):
    """Settings of :func:`excite` (SI units, frequencies in Hz)."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    ref_min_hz: float = Field(0.5, gt=0.0, allow_inf_nan=False)
    ref_max_hz: float = Field(4.0, gt=0.0, le=100.0, allow_inf_nan=False)
    dither_min_hz: float = Field(20.0, gt=0.0, allow_inf_nan=False)
    dither_share: float = Field(0.1, ge=0.0, le=0.5, allow_inf_nan=False)  # of u_max
    flow_share: float = Field(0.6, gt=0.0, le=1.0, allow_inf_nan=False)
    stroke_share: float = Field(0.8, gt=0.0, lt=1.0, allow_inf_nan=False)
    max_saturation: float = Field(0.05, ge=0.0, le=1.0, allow_inf_nan=False)  # added by the dither
    attempts: int = Field(6, ge=1, le=20)


@dataclass(frozen=True)
class Experiment:
    """An excitation experiment: ``frame`` (t [s], theta_ref [rad], omega_ref [rad/s],
    u_dither [V]) and the check on the study's model."""

    frame: pd.DataFrame
    reference: Reference
    kind: str
    seed: int
    controller: str  # the controller whose closed loop checked it
    check: dict[str, float]
    given_gains: bool = False  # checked with the caller's gains (else the paper's)


def _log_freqs(lo: float, hi: float, n: int) -> np.ndarray:
    return np.geomspace(lo, hi, n)


def _schroeder(n: int) -> np.ndarray:
    k = np.arange(1, n + 1)
    return -np.pi * k * (k - 1) / n


def _reference(
    study: Study, kind: str, duration: float, o: ExciteOptions, gain: float
) -> Reference:
    p = study.plant
    cap = p.kt * p.u_max * math.sqrt(0.5 * (p.Ps - p.Pr)) / p.A  # rad/s at full valve
    amp_max = o.stroke_share * 0.5 * p.theta_limit  # rad, half the allowed stroke: margin
    if kind == "chirp":
        w1 = 2 * math.pi * o.ref_max_hz
        a = min(amp_max, o.flow_share * cap / w1, math.radians(45.0)) * gain
        return ChirpReference(
            amplitude_deg=math.degrees(a), f0=2 * math.pi * o.ref_min_hz, f1=w1, sweep_time=duration
        )
    w = 2 * math.pi * _log_freqs(o.ref_min_hz, o.ref_max_hz, 8)
    amps = np.ones(8) / w  # equal speed share per component
    amps *= (
        min(
            amp_max / amps.sum(),
            o.flow_share * cap / (amps * w).sum(),
            math.radians(45.0) / amps.sum(),
        )
        * gain
    )
    ph = np.degrees(_schroeder(8)) % 360.0
    return MultisineReference(
        components=[
            Component(amplitude_deg=math.degrees(x), frequency=float(f), phase_deg=float(q))
            for x, f, q in zip(amps, w, ph, strict=True)
        ]
    )


def _dither(
    study: Study, kind: str, t: np.ndarray, o: ExciteOptions, gain: float, seed: int
) -> np.ndarray:
    ts = study.simulation.sample_time
    f_hi = min(2.0 * study.plant.hydraulic_frequency_hz(), 0.2 / ts)
    amp = o.dither_share * study.plant.u_max * gain
    if amp == 0.0:
        return np.zeros_like(t)
    if kind == "chirp":
        w0, w1 = 2 * math.pi * o.dither_min_hz, 2 * math.pi * f_hi
        return amp * np.sin(w0 * t + 0.5 * (w1 - w0) / t[-1] * t * t)
    if kind == "prbs":
        clock = max(round(1.0 / (2.0 * f_hi * ts)), 1)
        nbits = max(math.ceil(math.log2(t.size / clock + 1)), 4)
        seq = max_len_seq(
            nbits, state=np.random.default_rng(seed).integers(0, 2, nbits) | (np.arange(nbits) == 0)
        )[0]
        return amp * (2.0 * np.repeat(seq, clock)[: t.size] - 1.0)
    f = _log_freqs(o.dither_min_hz, f_hi, 16)
    rng = np.random.default_rng(seed)
    d = sum(
        np.sin(2 * math.pi * fi * t + ph)
        for fi, ph in zip(f, _schroeder(16) + rng.uniform(0, 0.1, 16), strict=True)
    )
    return amp * d / np.max(np.abs(d))


def _loop(st: Study, gains: tuple[str, Gains] | None = None) -> tuple[str, Trace]:
    """The closed loop of ``gains`` (controller, gains), or of the study's controller (paper
    gains) that saturates least."""
    if gains is not None:
        return gains[0], study_trace(st, gains[1], st.scenario_set(), 0)
    best: tuple[float, str, Trace] | None = None
    for c in st.study.controllers:
        try:
            g = paper_gains(c, st.options(c))
        except ValueError:  # a controller without paper gains
            continue
        tr = study_trace(st, g, st.scenario_set(), 0)
        sat = (
            1.0 + float(tr.diverged)
            if tr.diverged
            else float((np.abs(tr.frame["u"]) >= st.plant.u_max).mean())
        )
        if best is None or sat < best[0]:
            best = (sat, c, tr)
    if best is None:
        raise ConfigError(
            "study", "none of the study's controllers has paper gains to check the experiment with"
        )
    return best[1], best[2]


def _check(
    study: Study,
    ref: Reference,
    dither: np.ndarray,
    duration: float,
    gains: tuple[str, Gains] | None = None,
) -> tuple[str, dict[str, float]]:
    st = truth_study(study, {}, study.study.seed, duration, ref)
    controller, tr = _loop(st, gains)
    f = tr.frame
    n = len(f)
    u = f["u"].to_numpy()
    u_tot = np.clip(u + dither[:n], -st.plant.u_max, st.plant.u_max)
    model = PlantModel.of(st.plant, st.simulation.sample_time, st.simulation.substeps)
    starts = segment_starts(n, st.simulation.sample_time, 0.1)
    x = np.zeros((starts.size - 1, 6))
    cols = ["theta", "omega", "p1", "p2"]
    x[:, :4] = f[cols].to_numpy()[starts[:-1]]
    if "x_v" in f.columns:
        x[:, 4] = f["x_v"].to_numpy()[starts[:-1]]
    y = model.simulate(start_values(st), u_tot, starts, x)
    sat = (np.abs(u + dither[:n]) > st.plant.u_max) & (np.abs(u) < st.plant.u_max)
    return controller, {
        "diverged": float(tr.diverged or not np.isfinite(y).all()),
        "max_theta_share_of_stroke": float(np.nanmax(np.abs(y[:, 0])) / st.plant.theta_limit),
        "saturated_share": float(sat.mean()),
        "peak_command_V": float(np.abs(u).max()),
        "loop_saturated_share": float((np.abs(u) >= st.plant.u_max).mean()),
        "rms_tracking_error_deg": float(
            np.degrees(np.sqrt(np.mean((f["theta"] - f["theta_d"]) ** 2)))
        ),
    }


def excite(
    study: Study,
    kind: str,
    duration: float,
    seed: int = 0,
    options: ExciteOptions | None = None,
    gains: tuple[str, Gains] | None = None,
) -> Experiment:
    """An experiment of ``kind`` over ``duration`` s at the study's sample time, checked on
    the study's model (see the module docstring) under the study's controllers with their
    paper gains, or under ``gains`` = (controller, gains), the loop the rig runs;
    ConfigError when no amplitude passes."""
    o = options or ExciteOptions()
    if kind not in KINDS:
        raise ConfigError("kind", f"must be one of {', '.join(KINDS)} (got {kind!r})")
    if not (0.2 <= duration <= 600.0):
        raise ConfigError("duration", f"must be in [0.2, 600] s (got {duration:g})")
    ts = study.simulation.sample_time
    t = np.arange(round(duration / ts) + 1) * ts
    gain, check = 1.0, dict[str, float]()
    for _ in range(o.attempts):
        ref = _reference(study, kind, duration, o, gain)
        d = _dither(study, kind, t, o, gain, seed)
        controller, check = _check(study, ref, d, duration, gains)
        if (
            not check["diverged"]
            and check["max_theta_share_of_stroke"] <= o.stroke_share
            and check["saturated_share"] <= o.max_saturation
        ):
            th = ref.evaluate(t)
            frame = pd.DataFrame({"t": t, "theta_ref": th[0], "omega_ref": th[1], "u_dither": d})
            chk = {**check, "amplitude_gain": gain}
            return Experiment(frame, ref, kind, seed, controller, chk, gains is not None)
        gain *= 0.7
    raise ConfigError(
        "duration",
        "no experiment amplitude stays inside the stroke and the valve limits on the "
        f"study's model ({check})",
    )


def write_experiment(exp: Experiment, path: str | Path) -> Path:
    """Write ``exp.frame`` as CSV (17 significant digits) to ``path``, atomically."""
    out = check_output(path, what="excite")
    ensure_dir(out.parent)
    with atomic_path(out) as tmp:
        exp.frame.to_csv(tmp, index=False, float_format="%.17g")
    return out
