"""The decision section of the committed example reports, read from the DOM headless Chromium
builds: present, first, naming a stored trial's gains, the deployed point's validated numbers
beside its tuning-set ones and no deployable candidate shown dominating it."""

from __future__ import annotations

import html
import re
import shutil
import subprocess
from pathlib import Path

import pandas as pd
import pytest

from ehstune.report.style import label

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = shutil.which("chromium")
DEG = re.compile(r"^([0-9.eE+-]+)°")


def _text(cell: str) -> str:
    return html.unescape(re.sub(r"<[^>]+>", "", cell)).strip()


def _tables(section: str) -> list[list[list[str]]]:
    out = []
    for t in re.findall(r"<table>(.*?)</table>", section, flags=re.S):
        rows = re.findall(r"<tr>(.*?)</tr>", t, flags=re.S)
        out.append([[_text(c) for c in re.findall(r"<t[dh]>(.*?)</t[dh]>", r, re.S)] for r in rows])
    return out


def d_path(section: str) -> str:
    """The results directory the report names in its export command (as it was given)."""
    m = re.search(r"ehstune export (\S+) --out", _text(section))
    assert m is not None, "no export command without --pick (the decided point is the default)"
    return m.group(1)


def _dom(page: Path, profile: Path) -> str:
    r = subprocess.run(
        [
            str(CHROMIUM),
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            f"--user-data-dir={profile}",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--disable-default-apps",
            "--virtual-time-budget=5000",
            "--dump-dom",
            page.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


@pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (.ci/run installs it)"
)
@pytest.mark.parametrize("name", ["quickstart", "paper", "paper_governor"])
def test_committed_report_opens_with_a_decision(name: str, tmp_path: Path) -> None:
    results = ROOT / "results" / name
    dom = _dom(results / "report.html", tmp_path / "profile")
    assert 'data-errors="0"' in dom
    heads = [_text(h) for h in re.findall(r"<h2>(.*?)</h2>", dom, flags=re.S)]
    assert heads[0] == "Decision" and heads.index("Verdict") > 0
    body = dom.split("<body", 1)[1]
    first = re.search(r"<(h2|p|table|ul)\b", body.split(">", 1)[1].split("</h1>", 1)[1])
    assert first is not None and first.group(1) == "h2"  # nothing between the title and it
    section = dom.split("<h2>Decision</h2>", 1)[1].split("<h2>", 1)[0]
    headline = _text(re.search(r"<p>(.*?)</p>", section, flags=re.S).group(1))  # type: ignore[union-attr]
    m = re.search(r"[Dd]eploy (\S+), trial (\d+)", headline)
    assert m is not None, headline
    trials = pd.read_parquet(results / "trials.parquet")
    by_label = {label(c): c for c in trials["controller"].unique()}
    controller, trial = by_label[m.group(1)], int(m.group(2))
    row = trials[(trials["controller"] == controller) & (trials["trial"] == trial)]
    assert len(row) == 1 and row.iloc[0]["state"] == "COMPLETE"
    gains_table = _tables(section)[0]
    assert gains_table[0] == ["gain", "value", "unit"]
    shown = {g: float(v) for g, v, _ in gains_table[1:]}
    assert shown and all(
        float(row.iloc[0][g]) == pytest.approx(v, rel=1e-5, abs=1e-12) for g, v in shown.items()
    )
    assert f"ehstune export {d_path(section)} --out export/{controller}" in _text(section)
    # the candidates table: tuning / validated side by side, the deployed row first
    cands = next(t for t in _tables(section) if t[0][:2] == ["controller", "trial"]
                 and any("(tuning / validated)" in h for h in t[0]))  # fmt: skip
    head, first = cands[0], cands[1]
    assert first[head.index("decision")] == "deployed"
    assert (by_label[first[0]], int(first[1])) == (controller, trial)
    # the committed decision.json says the same, and no deployable candidate dominates it
    from ehstune.decide.decisionfile import read_decision

    dec = read_decision(results)
    assert dec is not None and (dec.controller, dec.trial) == (controller, trial)
    from ehstune.tune.results import load_results

    objs = list(load_results(results).study.objectives.names)
    mine = [dec.validated[m] for m in objs]
    for c in dec.candidates:
        f = [c.validated[m] for m in objs]
        dominated = all(a <= b for a, b in zip(f, mine, strict=True)) and f != mine
        assert not (c.deployable and dominated), c.key
    j = head.index(next(h for h in head if h.startswith("rms_error_deg")))
    tuned, validated = (DEG.match(x.strip()) for x in first[j].split("/"))
    assert tuned is not None and validated is not None, first[j]
    assert float(tuned.group(1)) == pytest.approx(float(row.iloc[0]["rms_error_deg"]), rel=5e-3)
    if name == "paper":  # the paper study's recommended points sit at ±10 V: flagged
        text = _text(section)
        fronts = pd.read_csv(ROOT / "results" / name / "fronts.csv")
        rec = fronts[fronts["recommended"].astype(bool)]
        sat = rec["saturation"].to_numpy(float)
        # the finding: a recommended point saturates (STABC's, at ±10 V nearly always)
        assert (sat >= 0.5).any(), "a paper recommended point saturates (the finding)"
        for s in sat[sat >= 0.5]:  # each one flagged with the number that shows it
            assert f"saturated on {s * 100:.0f} % of samples" in text, s
        assert text.count("not deployable") >= len(rec)
