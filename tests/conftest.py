"""Shared test helpers and the suite's session hooks.

- small scenario sets built from explicit scenarios (:func:`make_fixed_set`);
- the adversarial tally summed over pytest-xdist workers and printed at the end;
- modules with a test marked ``slow`` run first, so that two xdist workers do not end on one
  long test.

How a test stays safe under ``pytest -n 2`` (two worker processes): tests/README.md.
"""

from __future__ import annotations

import os
import sys
import uuid
from collections.abc import Callable
from typing import Any

import pytest

from ehstune.sim.scenarios import FixedScenario, ScenarioSet, Uncertainty, sample_scenarios


def make_fixed_set(*entries: dict[str, Any]) -> ScenarioSet:
    """A scenario set of the given ``[[uncertainty.fixed]]`` entries, in that order."""
    fixed = [FixedScenario.model_validate(e) for e in entries]
    return sample_scenarios(Uncertainty(scenarios=0, fixed=fixed), 0)


@pytest.fixture
def fixed_set() -> Callable[..., ScenarioSet]:
    """Factory fixture: ``fixed_set({"friction": 0.0, ...}, ...)`` → ScenarioSet."""
    return make_fixed_set


@pytest.fixture
def unique_name(request: pytest.FixtureRequest) -> str:
    """A name no other test, xdist worker or run uses (for a study or key on a shared server):
    ``<test name>_<worker>_<random hex>``, letters, digits and ``_`` only, ≤ 48 characters."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    stem = "".join(c if c.isalnum() else "_" for c in request.node.name)[:24]
    return f"{stem}_{worker}_{uuid.uuid4().hex[:12]}"


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Modules with a ``slow`` test first, in a stable order (each module's tests stay together,
    so its module fixtures are built once): the long tests start early, while the short ones
    fill the other worker, instead of one long test ending the run alone."""
    slow = {getattr(item, "module", None) for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: getattr(item, "module", None) not in slow)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node: Any, error: object) -> None:
    """xdist controller: add a finished worker's adversarial tally to this session's."""
    data = getattr(node, "workeroutput", {}).get("adversarial_tally")
    if data is None:
        return
    from adversarial.harness import TALLY, WORKER_OUTPUT, Tally

    assert WORKER_OUTPUT == "adversarial_tally"
    node.config.stash.setdefault(TALLY, Tally()).merge(data)


def pytest_terminal_summary(terminalreporter: Any, config: pytest.Config) -> None:
    """The adversarial tally of the whole session (every xdist worker's summed)."""
    harness = sys.modules.get("adversarial.harness")  # imported only if its tests ran here
    if harness is None:
        return
    tally = config.stash.get(harness.TALLY, None)
    if tally is None or tally.attempts == 0:
        return
    terminalreporter.section("adversarial tally")
    for line in tally.lines():
        terminalreporter.write_line(line)
