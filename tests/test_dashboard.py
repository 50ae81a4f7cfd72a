"""optuna-dashboard on a tuned study: named objectives, infeasible trials, a readable front."""

from __future__ import annotations

import json
import math
import os
import queue
import re
import subprocess
import sys
import threading
import urllib.request
import uuid
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

from ehstune.cli import main
from ehstune.study import load_study
from ehstune.tune.dashboard import dashboard_storage
from ehstune.tune.evaluation import metric_ceilings
from ehstune.tune.pareto import front
from ehstune.tune.runner import TuneOptions, tune

#: Low eta2 (BSMC) and eta3 (STABC) make about half of the trials diverge in 0.2 s.
STUDY = """
[study]
name = "{name}"
seed = 3
trials = 8
population = 8
controllers = ["bsmc", "stabc"]

[simulation]
duration = 0.2
t_skip = 0.05

[uncertainty]
scenarios = 2
delta_f = [-0.3, 0.3]

[objectives]
names = ["rms_error_deg", "chattering", "saturation"]

[stability]
constraint = "off"  # feasible = did not diverge (the paper baseline is no longer a trial)

[search.bsmc]
eta2 = [1e4, 1e6, "log"]

[search.stabc]
eta3 = [1e5, 1e7, "log"]
"""


def _get(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=30) as r:
        return json.loads(r.read())


def _dominates(a: dict[str, Any], b: dict[str, Any]) -> bool:
    va, vb = a["values"], b["values"]
    return all(x <= y for x, y in zip(va, vb, strict=True)) and va != vb


def _first_line(proc: subprocess.Popen[str], timeout: float) -> str:
    """The first stdout line of ``proc`` (empty if it exits or stays silent for ``timeout`` s)."""
    q: queue.Queue[str] = queue.Queue()
    assert proc.stdout is not None
    out = proc.stdout
    threading.Thread(target=lambda: q.put(out.readline()), daemon=True).start()
    try:
        return q.get(timeout=timeout)
    except queue.Empty:
        return ""


@pytest.fixture(scope="module")
def tuned(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    tmp = tmp_path_factory.mktemp("dash")
    name = f"dash_{uuid.uuid4().hex[:8]}"
    path = tmp / "study.toml"
    path.write_text(STUDY.format(name=name))
    study = load_study(path)
    tune(study, TuneOptions(results_root=str(tmp / "results")), quiet=True)
    return tmp / "results" / name, study


def test_dashboard_reads_the_study(tuned: tuple[Path, Any]) -> None:
    pytest.importorskip("optuna_dashboard", reason="extra 'dashboard' not installed")
    results, study = tuned
    trials = pd.read_parquet(results / "trials.parquet")
    trials = trials[trials["state"] != "BASELINE"]  # the paper baseline is not an optuna trial
    assert trials["diverged"].sum() >= 2, "the study should provoke diverging trials"
    names = list(study.objectives.names)
    ceil = metric_ceilings(study)
    proc = subprocess.Popen(
        [sys.executable, "-m", "ehstune", "dashboard", str(results), "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ),
    )
    try:
        line = _first_line(proc, timeout=60)
        m = re.search(r"http://127\.0\.0\.1:(\d+)/", line)
        assert m, f"no address printed: {line!r} {proc.poll()}"
        base = m.group(0)
        summaries = _get(base + "api/studies")["study_summaries"]
        ids = {s["study_name"]: s["study_id"] for s in summaries}
        assert set(ids) == {f"{study.name}/{c}" for c in study.study.controllers}
        for c in study.study.controllers:
            detail = _get(f"{base}api/studies/{ids[f'{study.name}/{c}']}")
            assert detail["objective_names"] == names
            rows = trials[trials["controller"] == c].set_index("trial")
            served = {t["number"]: t for t in detail["trials"]}
            assert set(served) == set(rows.index)
            for n, t in served.items():
                row = rows.loc[n]
                assert t["state"] == "Complete"
                # the dashboard's own rule: feasible iff every constraint value is <= 0
                assert all(v <= 0 for v in t["constraints"]) == bool(row["feasible"]), n
                assert len(t["constraints"]) >= 1
                values = t["values"]
                assert all(isinstance(v, float) and math.isfinite(v) for v in values), n
                if row["diverged"]:  # told the metrics' bounds (see metric_ceilings)
                    assert values == pytest.approx([ceil[k] for k in names], rel=1e-12)
                for name, v in zip(names, values, strict=True):
                    assert v <= ceil[name] + 1e-9  # on the metrics' scale, no 1e12 penalty
                    if not row["diverged"]:
                        assert v == pytest.approx(float(row[name]), rel=1e-12)
                        assert v < ceil[name] or name == "saturation"  # the bound holds
            best = detail["best_trials"]  # the dashboard's front of all COMPLETE trials
            assert best, "no Pareto front served"
            for t in best:
                assert not rows.loc[t["number"], "diverged"]  # dominated by any finished trial
            # the front its Pareto plot draws (non-dominated feasible trials) is the report's
            feas = [t for t in served.values() if all(v <= 0 for v in t["constraints"])]
            drawn = {t["number"] for t in feas if not any(_dominates(o, t) for o in feas)}
            ours = set(front(trials[trials["controller"] == c], names)["trial"])
            assert drawn == ours and ours
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_dashboard_errors_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["dashboard", str(empty)]) == 2
    err = capsys.readouterr().err.strip()
    assert "no study.db" in err and len(err.splitlines()) == 1

    moved = tmp_path / "moved"
    moved.mkdir()
    (moved / "study.json").write_text(json.dumps({"storage": "sqlite:///nowhere/study.db"}))
    assert main(["dashboard", str(moved)]) == 2
    err = capsys.readouterr().err.strip()
    assert "sqlite:///nowhere/study.db" in err and len(err.splitlines()) == 1

    assert main(["dashboard"]) == 2
    assert "--storage" in capsys.readouterr().err

    monkeypatch.setitem(sys.modules, "optuna_dashboard", None)  # the extra is not installed
    assert main(["dashboard", "--storage", f"sqlite:///{tmp_path / 'x.db'}"]) == 2
    err = capsys.readouterr().err.strip()
    assert "pip install 'ehstune[dashboard]'" in err and len(err.splitlines()) == 1


def test_dashboard_storage_prefers_the_results_database(tmp_path: Path) -> None:
    (tmp_path / "study.db").write_bytes(b"")
    (tmp_path / "study.json").write_text(json.dumps({"storage": "postgresql://h/db"}))
    assert dashboard_storage(tmp_path) == f"sqlite:///{(tmp_path / 'study.db').resolve()}"
    assert dashboard_storage(tmp_path, "postgresql://h/other") == "postgresql://h/other"
    (tmp_path / "study.db").unlink()
    assert dashboard_storage(tmp_path) == "postgresql://h/db"
