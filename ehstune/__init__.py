"""ehstune: gain tuning for robust sliding-mode control of electro-hydraulic servo actuators.

The public API is listed in ``__all__``; everything else is private.
"""

from __future__ import annotations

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
from .limit import LimitGrid, LimitResult, compute_limit, solve_limit
from .objectives import METRIC_NAMES, aggregate
from .plant import PlantParams
from .reference import Reference
from .scenarios import FixedScenario, ScenarioSet, Uncertainty, sample_scenarios
from .sensitivity import SensitivityResult, sobol_sensitivity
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
from .worst import WorstResult, find_worst

__version__ = "0.1.0"

__all__ = [
    "CONTROLLERS",
    "GAIN_NAMES",
    "METRIC_NAMES",
    "PAPER_GAINS",
    "BatchResult",
    "BsmcGains",
    "CheckResult",
    "ConfigError",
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
    "ScenarioSet",
    "SensitivityResult",
    "Simulation",
    "SimulationResult",
    "StabcGains",
    "Study",
    "Uncertainty",
    "WorstResult",
    "__version__",
    "aggregate",
    "check_all",
    "check_lmi",
    "compute_limit",
    "constraint_values",
    "estimate_bounds",
    "estimate_study_bounds",
    "find_worst",
    "load_gains_file",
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
]
