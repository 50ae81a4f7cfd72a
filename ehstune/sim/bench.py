"""Kernel throughput benchmark (``ehstune bench``): closed-loop scenario-steps per second."""

from __future__ import annotations

import time
from typing import NamedTuple

import numba
from pydantic import ValidationError

from ..controllers import Controller, make_gains
from ..errors import ConfigError
from .plant import PlantParams
from .reference import Reference
from .scenarios import Uncertainty, sample_scenarios
from .simulation import Simulation, run_batch

#: Moderate gains that track the default random set without diverging.
BENCH_GAINS: dict[Controller, dict[str, float]] = {
    "stabc": {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e5, "eta3": 1e7, "lambda": 1.0475},
    "bsmc": {"c": 200.0, "k1": 200.0, "eta1": 70.0, "eta2": 1e6},
}


class BenchResult(NamedTuple):
    scenario_steps_per_s: float
    scenarios: int
    steps: int
    threads: int
    compile_s: float
    best_s: float
    controller: str

    def to_dict(self) -> dict[str, object]:
        return self._asdict()


def benchmark(
    scenarios: int = 256,
    duration: float = 10.0,
    controller: Controller = "stabc",
    repeats: int = 3,
    seed: int = 0,
) -> BenchResult:
    """Time the kernel on the paper's plant with ``scenarios`` random scenarios.

    ``compile_s`` is the first call on a tiny batch (JIT compile or cache load); the figure is
    the best of ``repeats`` timed calls.
    """
    plant, ref = PlantParams(), Reference()
    try:  # the metric window is irrelevant here; t_skip = 0 admits any duration > Ts
        sim = Simulation(duration=duration, t_skip=0.0)
    except ValidationError as err:
        msg = err.errors()[0]["msg"].removeprefix("Value error, ")
        raise ConfigError("duration", f"{msg} (got {duration!r})") from None
    gains = [make_gains(controller, BENCH_GAINS[controller])]
    scen = sample_scenarios(Uncertainty(scenarios=scenarios), seed)
    t0 = time.perf_counter()
    run_batch(plant, gains, scen.subset([0]), Simulation(duration=0.01, t_skip=0.0), ref)
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        run_batch(plant, gains, scen, sim, ref)
        best = min(best, time.perf_counter() - t0)
    steps = sim.n_steps
    return BenchResult(
        scenarios * steps / best,
        scenarios,
        steps,
        numba.get_num_threads(),
        compile_s,
        best,
        controller,
    )
