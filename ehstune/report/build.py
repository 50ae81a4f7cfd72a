"""A report assembled: the loaded data, the comparison of its controllers and the verdict."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .data import ReportData, load_report_data
from .evidence import Decision, make_decision
from .statistics import Comparison, compare
from .verdict import write_verdict


@dataclass(frozen=True)
class Report:
    """Everything a report shows: ``data`` as loaded, ``stats`` computed, ``verdict`` written,
    ``decision`` taken."""

    data: ReportData
    stats: Comparison
    verdict: tuple[str, ...]
    decision: Decision


def build_report(path: str | Path, resimulate: bool = True, worst: bool = True) -> Report:
    """Load the results directory ``path`` and compute everything its report shows.

    ``resimulate=False`` skips the re-simulation of the recommended points (no paired tests,
    no time-domain figures, no measured deployability). ``worst=True`` searches the box for
    the chosen point's worst case when ``worst_<controller>.json`` is missing or stale and
    caches it there; ``False`` only reads the file.
    """
    data = load_report_data(path, resimulate)
    stats = compare(data)
    decision = make_decision(data, stats, worst)
    return Report(data, stats, tuple(write_verdict(data, stats)), decision)
