"""Fixtures of the adversarial suite: a session tally and one workspace of valid inputs.

The tally is printed by the terminal summary of tests/conftest.py, which also sums the tallies
of pytest-xdist workers (each worker sends its own at the end of its session)."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from .harness import TALLY, WORKER_OUTPUT, Tally
from .workspace import build_full_workspace, build_workspace


def pytest_configure(config: pytest.Config) -> None:
    config.stash.setdefault(TALLY, Tally())


def pytest_sessionfinish(session: pytest.Session) -> None:
    workeroutput = getattr(session.config, "workeroutput", None)  # set on an xdist worker only
    if workeroutput is not None:
        workeroutput[WORKER_OUTPUT] = session.config.stash[TALLY].as_dict()


@pytest.fixture(scope="session")
def tally(pytestconfig: pytest.Config) -> Tally:
    return pytestconfig.stash[TALLY]


@pytest.fixture(scope="session")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Valid inputs built once: study, gains file, results directory, export directory."""
    return build_workspace(tmp_path_factory.mktemp("adv-pristine"))


@pytest.fixture
def ws(pristine: Path, tmp_path: Path) -> Iterator[Path]:
    """A private copy of the pristine workspace for one case."""
    root = tmp_path / "ws"
    shutil.copytree(pristine, root, symlinks=True)
    yield root


@pytest.fixture(scope="session")
def full_pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``full.toml`` (every study section) and its results directory with every file, built
    once by the real commands (:func:`workspace.build_full_workspace`)."""
    return build_full_workspace(tmp_path_factory.mktemp("adv-full"))


@pytest.fixture
def full_ws(full_pristine: Path, tmp_path: Path) -> Iterator[Path]:
    """A private copy of the full workspace for one case."""
    root = tmp_path / "full"
    shutil.copytree(full_pristine, root, symlinks=True)
    yield root
