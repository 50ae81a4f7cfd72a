"""docs/findings.md is the generator's output on the committed results (stale numbers fail)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ehstune.report.findings import findings_markdown

ROOT = Path(__file__).resolve().parents[1]
DIRS = ["results/quickstart", "results/paper", "results/paper_governor"]


def test_committed_findings_match_the_committed_results(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(ROOT)
    committed = (ROOT / "docs" / "findings.md").read_text(encoding="utf-8")
    assert committed == findings_markdown(DIRS), (
        "docs/findings.md is stale: regenerate it with "
        "`python -m ehstune.report.findings results/quickstart results/paper "
        "results/paper_governor > docs/findings.md`"
    )


def test_the_module_entry_point_prints_the_page() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "ehstune.report.findings", *DIRS],
        cwd=ROOT, capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert out.stdout == (ROOT / "docs" / "findings.md").read_text(encoding="utf-8")


def test_a_changed_result_changes_the_page(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The comparison can fail: a worst case edited in a copy of the results shows up."""
    copy = tmp_path / "results" / "quickstart"
    shutil.copytree(ROOT / DIRS[0], copy)
    monkeypatch.chdir(tmp_path)
    before = findings_markdown(["results/quickstart"])
    path = copy / "worst_bsmc.json"
    w = json.loads(path.read_text(encoding="utf-8"))
    w["value"] = 0.777
    path.write_text(json.dumps(w), encoding="utf-8")
    after = findings_markdown(["results/quickstart"])
    assert before != after and "0.777°" in after and "0.777°" not in before


def test_missing_analysis_files_say_not_computed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    copy = tmp_path / "r"
    shutil.copytree(ROOT / DIRS[0], copy)
    for name in ("limit.json", "worst_stabc.json", "sensitivity_bsmc.csv"):
        (copy / name).unlink()
    page = findings_markdown([copy])
    assert "No `limit.json`: not computed." in page
    assert page.count("not computed") >= 3
    assert (
        "rms_error_deg / limit" in page
        and "×" not in page.split("### Physical")[0].split("### Recommended")[1]
    )


@pytest.mark.parametrize(
    ("name", "damage", "why"),
    [
        ("fronts.csv", b"controller,trial\nstabc,3\n", "header: missing column recommended"),
        ("fronts.csv", b"\xff\xfe", "not valid UTF-8"),
        ("dominance.csv", b'controller,hypervolume\n"stabc,1\n', "line 2: 1 fields, expected 2"),
        ("dominance.csv", b"controller,hypervolume\nstabc,inf\n", "hypervolume: not a finite"),
    ],
)
def test_a_damaged_table_is_an_unreadable_note(
    tmp_path: Path, name: str, damage: bytes, why: str
) -> None:
    """fronts.csv and dominance.csv go through validated readers: a damaged one gives a
    one-line "unreadable" note in its section and the rest of the page, no traceback."""
    from ehstune.tune import resultstables
    from ehstune.tune.resultsfiles import UnreadableFile

    copy = tmp_path / "r"
    shutil.copytree(ROOT / DIRS[0], copy)
    good = findings_markdown([copy])
    assert resultstables.read_fronts(copy) is not None
    (copy / name).write_bytes(damage)
    with pytest.raises(UnreadableFile, match=why):
        (resultstables.read_fronts if name == "fronts.csv" else resultstables.read_dominance)(copy)
    page = findings_markdown([copy])
    note = [line for line in page.splitlines() if f"unreadable: {name}:" in line]
    assert len(note) == 1 and why in note[0]
    assert page.count("\n## ") == good.count("\n## ") and "### Sensitivity" in page
