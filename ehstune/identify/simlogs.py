"""Simulated rig logs, for tests and examples: a known plant in closed loop, sensors on.

:func:`simulate_log` runs the kernel's recorder (:mod:`ehstune.sim.trace`) on the study with
the true parameters put in (β, kt, B into ``[plant]``; friction, leakage scale, valve bandwidth
and damping as the one fixed scenario, the valve's stops and rate limit into ``[plant]``,
δ_f = 0), under a controller of the study with its
gains, and keeps what a rig logs: ``t``, the applied command ``u`` and the *measured* θ
(encoder quantisation, θ noise: :func:`encoder`), P1, P2 (pressure noise) of the study's
``[sensors]``. The pressure noise is the scenario's stream, keyed by ``seed`` (the study
seed of the copy).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from ..controllers import Gains, paper_gains
from ..sim.reference import Reference
from ..sim.sensors import Sensors
from ..sim.trace import study_trace
from ..study import Study, parse_study
from .model import PARAMETER_NAMES, VALVE_LIMITS


def truth_study(
    study: Study,
    truth: dict[str, float],
    seed: int = 0,
    duration: float | None = None,
    reference: Reference | None = None,
) -> Study:
    """``study`` with the plant ``truth`` (parameters of :data:`PARAMETER_NAMES` by name;
    missing ones keep the study's start values) as its only scenario, seeded ``seed``."""
    from .identification import start_values

    unknown = set(truth) - set(PARAMETER_NAMES)
    if unknown:
        raise ValueError(f"unknown parameters {sorted(unknown)}")
    v = {**start_values(study), **truth}
    d: dict[str, Any] = study.model_dump(mode="json", by_alias=True)
    d["study"]["seed"] = int(seed)
    d["plant"].update(beta=v["beta"], kt=v["kt"], B=v["B"])
    for n in VALVE_LIMITS:  # the valve's stops and rate limit; +inf: none
        if n in truth:
            d["plant"][n] = v[n] if math.isfinite(v[n]) else None
    fixed = {"leakage_scale": v["leakage_scale"], "friction": v["friction"]}
    if study.plant.valve_order >= 1:
        fixed["valve_bandwidth"] = v["valve_bandwidth"]
    if study.plant.valve_order == 2:
        fixed["valve_damping"] = v["valve_damping"]
    unc = d["uncertainty"]
    d["uncertainty"] = {
        "scenarios": 0,
        "fixed": [fixed],
        "valve_bandwidth": unc["valve_bandwidth"],
        "valve_damping": unc["valve_damping"],
    }
    if duration is not None:
        d["simulation"]["duration"] = float(duration)
        d["simulation"]["t_skip"] = min(d["simulation"]["t_skip"], 0.5 * float(duration))
    if reference is not None:
        d["reference"] = reference.model_dump(mode="json", by_alias=True)
    return parse_study(d)


def simulate_log(
    study: Study,
    truth: dict[str, float],
    seed: int = 0,
    duration: float | None = None,
    gains: Gains | None = None,
    reference: Reference | None = None,
) -> pd.DataFrame:
    """A rig log (columns t, u, theta, p1, p2; SI) of ``study``'s actuator with the true
    parameters ``truth``, in closed loop with ``gains`` (default: the paper's gains of the
    study's first controller), sensor noise keyed by ``seed``."""
    st = truth_study(study, truth, seed, duration, reference)
    g = gains or paper_gains(st.study.controllers[0], st.options(st.study.controllers[0]))
    tr = study_trace(st, g, st.scenario_set(), 0)
    f = tr.frame
    if tr.diverged:
        raise ValueError("the closed loop diverged; pick other gains or a gentler reference")
    m = "_m" if "p1_m" in f.columns else ""
    return pd.DataFrame(
        {
            "t": f["t"],
            "u": f["u"],
            "theta": encoder(f["theta"].to_numpy(), st.sensors, seed),
            "p1": f["p1" + m],
            "p2": f["p2" + m],
        }
    )


def encoder(theta: np.ndarray, sensors: Sensors, seed: int) -> np.ndarray:
    """The logged angle [rad]: θ quantised by the encoder of ``sensors`` with its zero at a
    random fraction of a count, plus ``theta_noise``; both drawn from ``seed``.

    The kernel's encoder has its zero on a count; a rig's zero is anywhere within one, and
    the quantisation error of a run depends on it. Drawing it per seed makes the
    quantisation error differ between simulated runs as it does between rig runs (with a
    fixed zero, every seed has nearly the same quantisation error, which then looks like a
    bias to a coverage test). The law in the loop still reads the kernel's measurement."""
    rng = np.random.default_rng([seed, 0x5E7])
    q = sensors.encoder_resolution
    out = theta.copy()
    if q > 0.0:
        phase = rng.uniform(-0.5, 0.5) * q
        out = q * np.floor((theta + phase) / q + 0.5) - phase
    if sensors.theta_noise > 0.0:
        out = out + sensors.theta_noise * rng.standard_normal(theta.size)
    return out
