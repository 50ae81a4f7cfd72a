"""docs/api.md: its worked example runs as written, and it lists every public name."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import ehstune

DOC = Path(__file__).resolve().parents[1] / "docs" / "api.md"


def example_code() -> str:
    """The first ```python block after the "Worked example" heading."""
    text = DOC.read_text(encoding="utf-8").split("## Worked example", 1)[1]
    m = re.search(r"^```python\n(.*?)^```$", text, flags=re.S | re.M)
    assert m, "docs/api.md has no python block under 'Worked example'"
    return m.group(1)


def documented_names() -> set[str]:
    """First-column names of the tables: `name` or `name(args)`."""
    out = set()
    for line in DOC.read_text(encoding="utf-8").splitlines():
        if m := re.match(r"^\| `([A-Za-z_][A-Za-z0-9_]*)[(`]", line):
            out.add(m.group(1))
    return out


@pytest.mark.slow
def test_the_worked_example_runs(tmp_path: Path) -> None:
    script = tmp_path / "example.py"
    script.write_text(example_code(), encoding="utf-8")
    env = {**os.environ, "TMPDIR": str(tmp_path)}  # the example's mkdtemp lands here
    r = subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    assert "result: PASS" in r.stdout
    made = list(tmp_path.glob("ehstune-api-*/results/tiny/report.html"))
    assert len(made) == 1
    assert (made[0].parent / "limit.json").is_file()
    for c in ("bsmc", "stabc"):
        assert (made[0].parent / f"worst_{c}.json").is_file()
        assert (made[0].parent / f"sensitivity_{c}.csv").is_file()
    assert (made[0].parents[2] / "export-stabc" / "gains.json").is_file()


def test_every_public_name_is_documented_and_nothing_else() -> None:
    public = set(ehstune.__all__)
    listed = documented_names()
    assert public - {"__version__"} <= listed, f"undocumented: {sorted(public - listed)}"
    assert listed <= public, f"documented but not public: {sorted(listed - public)}"
    text = DOC.read_text(encoding="utf-8")
    assert all(f"`{n}" in text for n in public)


def test_the_example_uses_only_public_names() -> None:
    used = set(re.findall(r"\behstune\.([A-Za-z_]\w*)", example_code()))
    assert used and used <= set(ehstune.__all__), sorted(used - set(ehstune.__all__))
