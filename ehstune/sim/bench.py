"""Kernel throughput benchmark (``ehstune bench``): closed-loop scenario-steps per second."""

from __future__ import annotations

import time
from typing import NamedTuple

import numba
from pydantic import ValidationError

from ..controllers import get, names
from ..errors import ConfigError
from .memory import batch_bytes, check_memory
from .plant import PlantParams
from .reference import SineReference
from .scenarios import MAX_RANDOM_SCENARIOS, Uncertainty, sample_scenarios
from .sensors import Sensors
from .simulation import Simulation, run_batch

#: ``--effects``: every SPEC §10 effect on, at the paper rig's levels (2nd-order valve of
#: 150-250 Hz, 10" encoder, speed by difference, θ and 1 bar pressure noise, 1-sample delay,
#: a 10 N·m load step at 1/4 of the run).
EFFECT_SENSORS = Sensors(
    encoder_resolution=4.848e-5, speed="difference", theta_noise=1e-5, pressure_noise=1e5,
    delay_samples=1,
)  # fmt: skip


class BenchResult(NamedTuple):
    scenario_steps_per_s: float
    scenarios: int
    steps: int
    threads: int
    compile_s: float
    best_s: float
    controller: str
    effects_steps_per_s: float | None = None  # all effects on, same run (``--effects``)
    effects_best_s: float | None = None

    def to_dict(self) -> dict[str, object]:
        return self._asdict()


def benchmark(
    scenarios: int = 256,
    duration: float = 10.0,
    controller: str | None = None,
    repeats: int = 3,
    seed: int = 0,
    effects: bool = False,
) -> BenchResult:
    """Time the kernel on the paper's plant with ``scenarios`` random scenarios.

    ``compile_s`` is the first call on a tiny batch (JIT compile or cache load); the figure is
    the best of ``repeats`` timed calls. ``controller`` (default: the first registered) runs
    its spec's ``example`` gains. With ``effects`` the same run is timed again with every
    deployment effect on (:data:`EFFECT_SENSORS`), the two timings interleaved.
    """
    if isinstance(scenarios, bool) or not isinstance(scenarios, int) or scenarios < 1:
        raise ConfigError("scenarios", f"must be an integer >= 1 (got {scenarios!r})")
    check_memory(batch_bytes(1, scenarios), f"a bench of {scenarios} scenarios", "scenarios")
    if scenarios > MAX_RANDOM_SCENARIOS:
        raise ConfigError("scenarios", f"at most {MAX_RANDOM_SCENARIOS} (got {scenarios})")
    spec = get(controller if controller is not None else names()[0])
    if spec.example is None:
        raise ConfigError("controller", f"{spec.name} has no example gains to benchmark")
    plant, ref = PlantParams(), SineReference()
    try:  # the metric window is irrelevant here; t_skip = 0 admits any duration > Ts
        sim = Simulation(duration=duration, t_skip=0.0)
    except ValidationError as err:
        msg = err.errors()[0]["msg"].removeprefix("Value error, ")
        raise ConfigError("duration", f"{msg} (got {duration!r})") from None
    gains = [spec.make_gains(spec.example)]
    scen = sample_scenarios(Uncertainty(scenarios=scenarios), seed)
    t0 = time.perf_counter()
    run_batch(plant, gains, scen.subset([0]), Simulation(duration=0.01, t_skip=0.0), ref)
    compile_s = time.perf_counter() - t0
    fx_plant = PlantParams(valve_order=2)
    u_fx = Uncertainty(
        scenarios=scenarios, valve_bandwidth=[150.0, 250.0], valve_damping=[0.5, 0.9],
        load_torque=10.0, load_time=duration / 4.0,
    )  # fmt: skip
    fx_scen = sample_scenarios(u_fx, seed, EFFECT_SENSORS.delay_samples)
    if effects:
        tiny = Simulation(duration=0.01, t_skip=0.0)
        run_batch(fx_plant, gains, fx_scen.subset([0]), tiny, ref, sensors=EFFECT_SENSORS)
    best = best_fx = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        run_batch(plant, gains, scen, sim, ref)
        best = min(best, time.perf_counter() - t0)
        if effects:
            t0 = time.perf_counter()
            run_batch(fx_plant, gains, fx_scen, sim, ref, sensors=EFFECT_SENSORS)
            best_fx = min(best_fx, time.perf_counter() - t0)
    steps = sim.n_steps
    return BenchResult(
        scenarios * steps / best,
        scenarios,
        steps,
        numba.get_num_threads(),
        compile_s,
        best,
        spec.name,
        scenarios * steps / best_fx if effects else None,
        best_fx if effects else None,
    )
