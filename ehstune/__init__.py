"""ehstune: gain tuning for robust sliding-mode control of electro-hydraulic servo actuators.

The public API is listed in ``__all__``; everything else is private.
"""

from __future__ import annotations

import sys
import types
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: Every public name loads on first use (``ehstune --help`` imports none of them):
#: name → (module, attribute).
_LAZY: dict[str, tuple[str, str]] = {
    "CheckResult": ("analysis.stability", "CheckResult"),
    "LmiResult": ("analysis.stability", "LmiResult"),
    "PerturbationBounds": ("analysis.stability", "PerturbationBounds"),
    "check_all": ("analysis.stability", "check_all"),
    "check_lmi": ("analysis.stability", "check_lmi"),
    "constraint_values": ("analysis.stability", "constraint_values"),
    "estimate_bounds": ("analysis.stability", "estimate_bounds"),
    "estimate_study_bounds": ("analysis.stability", "estimate_study_bounds"),
    "ControllerSpec": ("controllers", "ControllerSpec"),
    "Gain": ("controllers", "Gain"),
    "Gains": ("controllers", "Gains"),
    "controller_style": ("controllers", "controller_style"),
    "make_gains": ("controllers", "make_gains"),
    "paper_gains": ("controllers", "paper_gains"),
    "registered": ("controllers", "registered"),
    "get_controller": ("controllers", "get"),
    "controller_names": ("controllers", "names"),
    "register_controller": ("controllers", "register"),
    "unregister_controller": ("controllers", "unregister"),
    "GainsFile": ("deploy.gainsfile", "GainsFile"),
    "GainsFileError": ("deploy.gainsfile", "GainsFileError"),
    "load_gains_file": ("deploy.gainsfile", "load_gains_file"),
    "ExportSummary": ("deploy.exportdir", "ExportSummary"),
    "export_from_gains": ("deploy.exportdir", "export_from_gains"),
    "export_from_results": ("deploy.exportdir", "export_from_results"),
    "VerifyReport": ("deploy.verify", "VerifyReport"),
    "verify_export": ("deploy.verify", "verify_export"),
    "ConfigError": ("errors", "ConfigError"),
    "EhstuneError": ("errors", "EhstuneError"),
    "Interrupted": ("errors", "Interrupted"),
    "resolve_gains": ("gainsio", "resolve_gains"),
    "METRIC_NAMES": ("sim.metrics", "METRIC_NAMES"),
    "aggregate": ("sim.metrics", "aggregate"),
    "PlantParams": ("sim.plant", "PlantParams"),
    "Reference": ("sim.reference", "Reference"),
    "SineReference": ("sim.reference", "SineReference"),
    "MultisineReference": ("sim.reference", "MultisineReference"),
    "TrapezoidReference": ("sim.reference", "TrapezoidReference"),
    "ChirpReference": ("sim.reference", "ChirpReference"),
    "FixedScenario": ("sim.scenarios", "FixedScenario"),
    "ScenarioSet": ("sim.scenarios", "ScenarioSet"),
    "Uncertainty": ("sim.scenarios", "Uncertainty"),
    "sample_scenarios": ("sim.scenarios", "sample_scenarios"),
    "PhaseMetrics": ("sim.phases", "PhaseMetrics"),
    "BatchResult": ("sim.simulation", "BatchResult"),
    "Simulation": ("sim.simulation", "Simulation"),
    "SimulationResult": ("sim.simulation", "SimulationResult"),
    "run_batch": ("sim.simulation", "run_batch"),
    "simulate_study": ("sim.simulation", "simulate_study"),
    "Study": ("study", "Study"),
    "load_study": ("study", "load_study"),
    "parse_study": ("study", "parse_study"),
    "LimitGrid": ("analysis.limit", "LimitGrid"),
    "LimitResult": ("analysis.limit", "LimitResult"),
    "compute_limit": ("analysis.limit", "compute_limit"),
    "solve_limit": ("analysis.limit", "solve_limit"),
    "write_limit": ("analysis.limit", "write_limit"),
    "SensitivityResult": ("analysis.sensitivity", "SensitivityResult"),
    "sobol_sensitivity": ("analysis.sensitivity", "sobol_sensitivity"),
    "write_sensitivity": ("analysis.sensitivity", "write_sensitivity"),
    "WorstResult": ("analysis.worst", "WorstResult"),
    "find_worst": ("analysis.worst", "find_worst"),
    "write_worst": ("analysis.worst", "write_worst"),
    "trial_gains": ("tune.recommended", "trial_gains"),
    "TuneOptions": ("tune.runner", "TuneOptions"),
    "TuneSummary": ("tune.runner", "TuneSummary"),
    "tune": ("tune.runner", "tune"),
    "Results": ("tune.results", "Results"),
    "load_results": ("tune.results", "load_results"),
    "Decision": ("decide.choose", "Decision"),
    "decide": ("decide.run", "decide"),
    "read_decision": ("decide.decisionfile", "read_decision"),
    "write_report": ("report.render", "write_report"),
    "build_report": ("report.build", "build_report"),
    "Controller": ("deploy.runtime", "Controller"),
    "Identification": ("identify.identification", "Identification"),
    "IdentifyOptions": ("identify.identification", "IdentifyOptions"),
    "identify": ("identify.identification", "identify"),
    "LogError": ("identify.logs", "LogError"),
    "RigLog": ("identify.logs", "RigLog"),
    "read_log": ("identify.logs", "read_log"),
    "simulate_log": ("identify.simlogs", "simulate_log"),
    "write_identification": ("identify.write", "write_identification"),
    "ExciteOptions": ("identify.excite", "ExciteOptions"),
    "Experiment": ("identify.excite", "Experiment"),
    "excite": ("identify.excite", "excite"),
    "write_experiment": ("identify.excite", "write_experiment"),
}

if TYPE_CHECKING:
    from .analysis.limit import LimitGrid, LimitResult, compute_limit, solve_limit, write_limit
    from .analysis.sensitivity import SensitivityResult, sobol_sensitivity, write_sensitivity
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
    from .analysis.worst import WorstResult, find_worst, write_worst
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
    from .decide.choose import Decision
    from .decide.decisionfile import read_decision
    from .decide.run import decide
    from .deploy.exportdir import ExportSummary, export_from_gains, export_from_results
    from .deploy.gainsfile import GainsFile, GainsFileError, load_gains_file
    from .deploy.runtime import Controller
    from .deploy.verify import VerifyReport, verify_export
    from .errors import ConfigError, EhstuneError, Interrupted
    from .gainsio import resolve_gains
    from .identify.excite import ExciteOptions, Experiment, excite, write_experiment
    from .identify.identification import Identification, IdentifyOptions, identify
    from .identify.logs import LogError, RigLog, read_log
    from .identify.simlogs import simulate_log
    from .identify.write import write_identification
    from .report.build import build_report
    from .report.render import write_report
    from .sim.metrics import METRIC_NAMES, aggregate
    from .sim.phases import PhaseMetrics
    from .sim.plant import PlantParams
    from .sim.reference import (
        ChirpReference,
        MultisineReference,
        Reference,
        SineReference,
        TrapezoidReference,
    )
    from .sim.scenarios import FixedScenario, ScenarioSet, Uncertainty, sample_scenarios
    from .sim.simulation import BatchResult, Simulation, SimulationResult, run_batch, simulate_study
    from .study import Study, load_study, parse_study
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

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(f".{module}", __name__), attr)
    raise AttributeError(f"module 'ehstune' has no attribute {name!r}")


__all__ = [
    "METRIC_NAMES",
    "BatchResult",
    "CheckResult",
    "ChirpReference",
    "ConfigError",
    "Controller",
    "ControllerSpec",
    "Decision",
    "EhstuneError",
    "ExciteOptions",
    "Experiment",
    "ExportSummary",
    "FixedScenario",
    "Gain",
    "Gains",
    "GainsFile",
    "GainsFileError",
    "Identification",
    "IdentifyOptions",
    "Interrupted",
    "LimitGrid",
    "LimitResult",
    "LmiResult",
    "LogError",
    "MultisineReference",
    "PerturbationBounds",
    "PhaseMetrics",
    "PlantParams",
    "Reference",
    "Results",
    "RigLog",
    "ScenarioSet",
    "SensitivityResult",
    "Simulation",
    "SimulationResult",
    "SineReference",
    "Study",
    "TrapezoidReference",
    "TuneOptions",
    "TuneSummary",
    "Uncertainty",
    "VerifyReport",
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
    "decide",
    "estimate_bounds",
    "estimate_study_bounds",
    "excite",
    "export_from_gains",
    "export_from_results",
    "find_worst",
    "get_controller",
    "identify",
    "load_gains_file",
    "load_results",
    "load_study",
    "make_gains",
    "paper_gains",
    "parse_study",
    "read_decision",
    "read_log",
    "register_controller",
    "registered",
    "resolve_gains",
    "run_batch",
    "sample_scenarios",
    "simulate_log",
    "simulate_study",
    "sobol_sensitivity",
    "solve_limit",
    "trial_gains",
    "tune",
    "unregister_controller",
    "verify_export",
    "write_experiment",
    "write_identification",
    "write_limit",
    "write_report",
    "write_sensitivity",
    "write_worst",
]
