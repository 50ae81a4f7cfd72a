"""Packaging (issue 19, item 8): the license as an SPDX string with its file, and the build's
warnings treated as errors by ``make install`` (``make check-build-log``)."""

from __future__ import annotations

import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LOGS = ROOT / "tests" / "data" / "build_logs"


def test_license_is_an_spdx_string_with_its_file() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == "MIT"  # not the deprecated table {text = "MIT"}
    assert project["license-files"] == ["LICENSE"]
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")
    build = tomllib.loads((ROOT / "pyproject.toml").read_text())["build-system"]
    assert "setuptools>=77" in build["requires"]  # the first setuptools that reads both


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
@pytest.mark.parametrize(
    ("log", "fails"),
    [
        ("license_table.log", True),  # setuptools' deprecation of project.license as a table
        ("editable_notice.log", False),  # the editable notice, pip's WARNING and [notice] lines
    ],
)
def test_install_fails_on_build_warnings(log: str, fails: bool) -> None:
    p = subprocess.run(
        ["make", "-s", "check-build-log", f"LOG={LOGS / log}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert (p.returncode != 0) == fails, (p.stdout, p.stderr)
    if fails:
        assert "BuildBackendWarning: `project.license`" in p.stdout
        assert "warnings are errors" in p.stderr
