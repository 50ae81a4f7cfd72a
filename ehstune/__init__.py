"""ehstune: gain tuning for robust sliding-mode control of electro-hydraulic servo actuators.

The public API is listed in ``__all__``; everything else is private.
"""

from __future__ import annotations

import sys
import types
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
    ControllerSpec,
    Gain,
    Gains,
    controller_style,
    make_gains,
    paper_gains,
    registered,
)
from .controllers import get as get_controller
from .controllers import names as controller_names
from .controllers import register as register_controller
from .controllers import unregister as unregister_controller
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
    "write_limit": "analysis.limit",
    "SensitivityResult": "analysis.sensitivity", "sobol_sensitivity": "analysis.sensitivity",
    "write_sensitivity": "analysis.sensitivity",
    "WorstResult": "analysis.worst", "find_worst": "analysis.worst",
    "write_worst": "analysis.worst", "trial_gains": "tune.recommended",
    "TuneOptions": "tune.runner", "TuneSummary": "tune.runner", "tune": "tune.runner",
    "Results": "tune.results", "load_results": "tune.results", "write_report": "report.render",
    "build_report": "report.build",
    "Controller": "deploy.runtime",
}  # fmt: skip

if TYPE_CHECKING:
    from .analysis.limit import LimitGrid, LimitResult, compute_limit, solve_limit, write_limit
    from .analysis.sensitivity import SensitivityResult, sobol_sensitivity, write_sensitivity
    from .analysis.worst import WorstResult, find_worst, write_worst
    from .deploy.runtime import Controller
    from .report.build import build_report
    from .report.render import write_report
    from .tune.recommended import trial_gains
    from .tune.results import Results, load_results
    from .tune.runner import TuneOptions, TuneSummary, tune


class _Package(types.ModuleType):
    """The ``ehstune`` module. ``ehstune.tune`` is the function of the public API: importing
    any ``ehstune.tune.*`` module makes the import system bind the subpackage of the same name
    to this attribute, which would hide the function; the setter ignores that binding."""

    @property
    def tune(self) -> Any:
        from .tune.runner import tune

        return tune

    @tune.setter
    def tune(self, value: Any) -> None:
        pass  # the subpackage stays reachable through sys.modules / ``import ehstune.tune.x``


sys.modules[__name__].__class__ = _Package


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'ehstune' has no attribute {name!r}")


__all__ = [
    "METRIC_NAMES",
    "BatchResult",
    "CheckResult",
    "ConfigError",
    "Controller",
    "ControllerSpec",
    "EhstuneError",
    "FixedScenario",
    "Gain",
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
    "Study",
    "TuneOptions",
    "TuneSummary",
    "Uncertainty",
    "WorstResult",
    "__version__",
    "aggregate",
    "build_report",
    "check_all",
    "check_lmi",
    "compute_limit",
    "constraint_values",
    "controller_names",
    "controller_style",
    "estimate_bounds",
    "estimate_study_bounds",
    "find_worst",
    "get_controller",
    "load_gains_file",
    "load_results",
    "load_study",
    "make_gains",
    "paper_gains",
    "parse_study",
    "register_controller",
    "registered",
    "resolve_gains",
    "run_batch",
    "sample_scenarios",
    "simulate_study",
    "sobol_sensitivity",
    "solve_limit",
    "trial_gains",
    "tune",
    "unregister_controller",
    "write_limit",
    "write_report",
    "write_sensitivity",
    "write_worst",
]
