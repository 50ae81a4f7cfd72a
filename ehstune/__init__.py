"""ehstune: gain tuning for robust sliding-mode control of electro-hydraulic servo actuators.

The public API is listed in ``__all__``; everything else is private.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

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
from .errors import ConfigError, EhstuneError
from .export import GainsFile, GainsFileError, load_gains_file
from .gainsio import resolve_gains
from .objectives import METRIC_NAMES, aggregate
from .plant import PlantParams
from .reference import Reference
from .scenarios import FixedScenario, ScenarioSet, Uncertainty, sample_scenarios
from .simulation import BatchResult, Simulation, SimulationResult, run_batch, simulate_study
from .stability import (
    CheckResult,
    LmiResult,
    PerturbationBounds,
    check_all,
    check_lmi,
    constraint_values,
    estimate_bounds,
    estimate_study_bounds,
)
from .study import Study, load_study, parse_study

__version__ = "0.1.0"

#: Heavy parts (optuna, casadi, SALib, matplotlib) load on first use: name → module.
_LAZY: dict[str, str] = {
    "LimitGrid": "limit", "LimitResult": "limit", "compute_limit": "limit",
    "solve_limit": "limit", "SensitivityResult": "sensitivity",
    "sobol_sensitivity": "sensitivity", "WorstResult": "worst", "find_worst": "worst",
    "TuneOptions": "tuning", "TuneSummary": "tuning", "tune": "tuning",
    "Results": "results", "load_results": "results", "write_report": "report_render",
    "build_report_data": "report",
    "Controller": "deploy",
}  # fmt: skip

if TYPE_CHECKING:
    from .deploy import Controller
    from .limit import LimitGrid, LimitResult, compute_limit, solve_limit
    from .report import build_report_data
    from .report_render import write_report
    from .results import Results, load_results
    from .sensitivity import SensitivityResult, sobol_sensitivity
    from .tuning import TuneOptions, TuneSummary, tune
    from .worst import WorstResult, find_worst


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
