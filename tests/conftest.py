"""Shared test helpers: small scenario sets built from explicit scenarios."""

from __future__ import annotations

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
