"""No module outside ``ehstune/controllers/`` names a controller (issue 11): everything else
loops over the registry."""

from __future__ import annotations

import re
from pathlib import Path

from ehstune.controllers import names

PACKAGE = Path(__file__).resolve().parent.parent / "ehstune"


def test_no_controller_literal_outside_controllers() -> None:
    quoted = "|".join(re.escape(n) for n in names())
    pattern = re.compile(rf"""(["'])({quoted})\1|\b(StabcGains|BsmcGains)\b|Literal\[\s*["']""")
    offenders = []
    files = [p for p in PACKAGE.rglob("*") if p.suffix in (".py", ".in")]
    assert len(files) > 40
    for path in files:
        if PACKAGE / "controllers" in path.parents:
            continue
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            m = pattern.search(line)
            if m and not (m.group(0).startswith("Literal[") and not _names_controller(line)):
                offenders.append(f"{path.relative_to(PACKAGE)}:{i}: {line.strip()}")
    assert offenders == []


def _names_controller(line: str) -> bool:
    return any(re.search(rf"""["']{re.escape(n)}["']""", line) for n in names())


def test_the_pattern_finds_a_literal(tmp_path: Path) -> None:
    """The check above can fail: the same pattern flags a planted literal."""
    quoted = "|".join(re.escape(n) for n in names())
    pattern = re.compile(rf"""(["'])({quoted})\1""")
    assert pattern.search('if c == "stabc":') and pattern.search("x = 'pidf'")
    assert not pattern.search('check = "bsmc_inner"')
