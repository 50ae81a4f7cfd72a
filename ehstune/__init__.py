"""ehstune: gain tuning for robust sliding-mode control of electro-hydraulic servo actuators.

The public API is listed in ``__all__``; everything else is private.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .analysis.stability import (
    CheckResult,
    LmiResult,
    PerturbationBounds,
    check_all,
    check_lmi,
    constraint_values,
    estimate_bounds,
    estimate_study_bounds,
)
from .controllers import (
    CONTROLLERS,
    GAIN_NAMES,
    PAPER_GAINS,
    BsmcGains,
    Gains,
    StabcGains,
    make_gains,
    paper_gains,
)
from .deploy.gainsfile import GainsFile, GainsFileError, load_gains_file
from .errors import ConfigError, EhstuneError, Interrupted
from .gainsio import resolve_gains
from .sim.metrics import METRIC_NAMES, aggregate
from .sim.plant import PlantParams
from .sim.reference import Reference
from .sim.scenarios import FixedScenario, ScenarioSet, Uncertainty, sample_scenarios
from .sim.simulation import BatchResult, Simulation, SimulationResult, run_batch, simulate_study
from .study import Study, load_study, parse_study

__version__ = "0.1.0"

#: Heavy parts (optuna, casadi, SALib, matplotlib) load on first use: name → module.
_LAZY: dict[str, str] = {
    "LimitGrid": "analysis.limit", "LimitResult": "analysis.limit",
    "compute_limit": "analysis.limit", "solve_limit": "analysis.limit",
    "SensitivityResult": "analysis.sensitivity", "sobol_sensitivity": "analysis.sensitivity",
    "WorstResult": "analysis.worst", "find_worst": "analysis.worst",
    "TuneOptions": "tune.runner", "TuneSummary": "tune.runner", "tune": "tune.runner",
    "Results": "tune.results", "load_results": "tune.results", "write_report": "report.render",
    "build_report_data": "report.data",
    "Controller": "deploy.runtime",
}  # fmt: skip

if TYPE_CHECKING:
    from .analysis.limit import LimitGrid, LimitResult, compute_limit, solve_limit
    from .analysis.sensitivity import SensitivityResult, sobol_sensitivity
    from .analysis.worst import WorstResult, find_worst
    from .deploy.runtime import Controller
    from .report.data import build_report_data
    from .report.render import write_report
    from .tune.results import Results, load_results
    from .tune.runner import TuneOptions, TuneSummary, tune


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'ehstune' has no attribute {name!r}")


__all__ = [
    "CONTROLLERS",
    "GAIN_NAMES",
    "METRIC_NAMES",
    "PAPER_GAINS",
    "BatchResult",
    "BsmcGains",
    "CheckResult",
    "ConfigError",
    "Controller",
    "EhstuneError",
    "FixedScenario",
    "Gains",
    "GainsFile",
    "GainsFileError",
    "Interrupted",
    "LimitGrid",
    "LimitResult",
    "LmiResult",
    "PerturbationBounds",
    "PlantParams",
    "Reference",
    "Results",
    "ScenarioSet",
    "SensitivityResult",
    "Simulation",
    "SimulationResult",
    "StabcGains",
    "Study",
    "TuneOptions",
    "TuneSummary",
    "Uncertainty",
    "WorstResult",
    "__version__",
    "aggregate",
    "build_report_data",
    "check_all",
    "check_lmi",
    "compute_limit",
    "constraint_values",
    "estimate_bounds",
    "estimate_study_bounds",
    "find_worst",
    "load_gains_file",
    "load_results",
    "load_study",
    "make_gains",
    "paper_gains",
    "parse_study",
    "resolve_gains",
    "run_batch",
    "sample_scenarios",
    "simulate_study",
    "sobol_sensitivity",
    "solve_limit",
    "tune",
    "write_report",
]
