"""``ehstune --help`` loads no heavy library: the CLI imports only the command it runs."""

from __future__ import annotations

import json
import subprocess
import sys

HEAVY = ("numba", "optuna", "casadi", "scipy", "pandas", "matplotlib", "cvxpy", "SALib")

_PROBE = """
import json, sys
from ehstune.cli import main
try:
    main({argv!r})
except SystemExit:
    pass
print(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}})))
"""


def _modules(argv: list[str]) -> set[str]:
    r = subprocess.run(
        [sys.executable, "-c", _PROBE.format(argv=argv)], capture_output=True, text=True, check=True
    )
    return set(json.loads(r.stdout.strip().splitlines()[-1]))


def test_top_level_help_imports_no_heavy_library() -> None:
    loaded = _modules(["--help"])
    assert "ehstune" in loaded
    assert not loaded & set(HEAVY), sorted(loaded & set(HEAVY))


def test_a_command_imports_only_what_it_needs() -> None:
    loaded = _modules(["report", "--help"])  # the report command's parser, not its libraries
    assert "optuna" not in loaded and "casadi" not in loaded
