"""optuna-dashboard on a tuned study: named objectives, infeasible trials, a readable front."""

from __future__ import annotations

import json
import math
import os
import queue
import re
import shutil
import subprocess
import sys
import threading
import time
import urllib.request
import uuid
from pathlib import Path
from typing import Any

import optuna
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
                # the dashboard's own rule: feasible iff every constraint value is <= 0
                assert all(v <= 0 for v in t["constraints"]) == bool(row["feasible"]), n
                assert len(t["constraints"]) >= 1
                if row["diverged"]:  # PRUNED, without values: on no plot, in no front
                    assert t["state"] == "Pruned" and "values" not in t, n
                    info = next(a for a in t["user_attrs"] if a["key"] == "ehstune")["value"]
                    assert "diverged in" in json.loads(info)["reason"]
                    continue
                assert t["state"] == "Complete"
                values = t["values"]
                assert all(isinstance(v, float) and math.isfinite(v) for v in values), n
                for name, v in zip(names, values, strict=True):
                    assert v == pytest.approx(float(row[name]), rel=1e-12)
                    assert v < ceil[name] or name == "saturation"  # the bound holds
            best = detail["best_trials"]  # the dashboard's front of the COMPLETE trials
            assert best, "no Pareto front served"
            for t in best:
                assert not rows.loc[t["number"], "diverged"]  # dominated by any finished trial
            # the front its Pareto plot draws (non-dominated feasible trials) is the report's
            feas = [
                t
                for t in served.values()
                if t["state"] == "Complete" and all(v <= 0 for v in t["constraints"])
            ]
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
    (moved / "study.json").write_text(
        json.dumps({"config": {}, "storage": "sqlite:///nowhere/study.db"})
    )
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
    (tmp_path / "study.json").write_text(json.dumps({"config": {}, "storage": "postgresql://h/db"}))
    assert dashboard_storage(tmp_path) == f"sqlite:///{(tmp_path / 'study.db').resolve()}"
    assert dashboard_storage(tmp_path, "postgresql://h/other") == "postgresql://h/other"
    (tmp_path / "study.db").unlink()
    assert dashboard_storage(tmp_path) == "postgresql://h/db"


CHROMIUM = shutil.which("chromium")


SI = {"k": 1e3, "M": 1e6, "G": 1e9, "m": 1e-3, "μ": 1e-6, "µ": 1e-6, "n": 1e-9}


def _tick_value(text: str) -> float | None:
    """A plotly tick label as a number ("2.5k" = 2500, "−1" = -1), None when not numeric."""
    t = text.replace("−", "-").replace(",", "")
    scale = SI.get(t[-1:], 1.0) if t else 1.0
    try:
        return float(t[:-1] if scale != 1.0 else t) * scale
    except ValueError:
        return None


def _plots(dom: str) -> dict[str, dict[str, Any]]:
    """Per plotly figure of a page (by its element id): tick values of both axes, axis
    titles and the number of markers drawn."""
    starts = [
        (m.start(), m.group(1) or m.group(2))
        for m in re.finditer(
            r'<div[^>]*?id="([^"]+)"[^>]*class="[^"]*js-plotly-plot'
            r'|<div[^>]*class="[^"]*js-plotly-plot[^"]*"[^>]*?id="([^"]+)"',
            dom,
        )
    ]
    out = {}
    for (s, name), (e, _) in zip(starts, [*starts[1:], (len(dom), "")], strict=True):
        seg = dom[s:e]

        def ticks(axis: str, seg: str = seg) -> list[float]:
            found = re.findall(rf'class="{axis}tick"><text[^>]*data-unformatted="([^"]*)"', seg)
            return [v for v in map(_tick_value, found) if v is not None]

        out[name] = {
            "x": ticks("x"),
            "y": ticks("y"),
            "titles": re.findall(r'class="[xy]title"[^>]*>([^<]*)<', seg),
            "points": len(re.findall(r'class="point"', seg)),
        }
    return out


@pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (.ci/run installs it)"
)
def test_dashboard_plots_in_chromium_are_on_the_feasible_scale(
    tuned: tuple[Path, Any], tmp_path: Path
) -> None:
    """The dashboard's Pareto and history plots, rendered by headless Chromium: they draw
    the COMPLETE trials only (diverged ones are PRUNED) and their axes span those trials'
    values, not the diverged trials' ceilings (66.4°, 400 V²)."""
    pytest.importorskip("optuna_dashboard", reason="extra 'dashboard' not installed")
    results, study = tuned
    trials = pd.read_parquet(results / "trials.parquet")
    names = list(study.objectives.names)
    ceil = metric_ceilings(study)
    proc = subprocess.Popen(
        [sys.executable, "-m", "ehstune", "dashboard", str(results), "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        m = re.search(r"http://127\.0\.0\.1:(\d+)/", _first_line(proc, timeout=60))
        assert m, proc.poll()
        base = m.group(0)
        ids = {
            s["study_name"]: s["study_id"] for s in _get(base + "api/studies")["study_summaries"]
        }
        low_axes = 0
        for c in study.study.controllers:
            rows = trials[(trials["controller"] == c) & (trials["state"] != "BASELINE")]
            done = rows[rows["state"] == "COMPLETE"]
            assert rows["diverged"].any() and not done["diverged"].any()
            url = f"{base}dashboard/studies/{ids[f'{study.name}/{c}']}"
            shot = tmp_path / f"{c}.png"
            args = [
                str(CHROMIUM),
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                f"--user-data-dir={tmp_path / 'profile'}",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--no-first-run",
                "--window-size=1400,2400",
                "--virtual-time-budget=20000",
            ]
            dom = subprocess.run(
                [*args, "--dump-dom", url], capture_output=True, text=True, timeout=180
            ).stdout
            subprocess.run([*args, f"--screenshot={shot}", url], capture_output=True, timeout=180)
            assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            plots = _plots(dom)
            pareto, history = plots["graph-pareto-front"], plots["plot-history"]
            assert history["titles"] == ["Trial", names[0]]
            # one marker per COMPLETE trial: the diverged (PRUNED) ones are not drawn
            assert pareto["points"] == len(done) and history["points"] == len(done)
            for axis, ticks, name in (
                ("Pareto x", pareto["x"], names[0]),
                ("Pareto y", pareto["y"], names[1]),
                ("history y", history["y"], names[0]),
            ):
                top = float(done[name].max())
                # the axis ends within a tick step of the largest COMPLETE value ...
                step = ticks[1] - ticks[0]
                assert top - step <= max(ticks) <= top * 1.1 + step, (c, axis, ticks, top)
                # ... not at the ceiling a diverged trial used to be told (unless one reaches it)
                if top < 0.5 * ceil[name]:
                    assert max(ticks) < 0.6 * ceil[name], (c, axis, ticks)
                    low_axes += 1
        assert low_axes >= 2  # the check above has bitten
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_pruned_diverged_trials_downstream(tuned: tuple[Path, Any], tmp_path: Path) -> None:
    """The diverged trials of a real study are PRUNED rows: counted towards the target, with
    their metrics (+inf) and reason, on no front, never recommended nor exported."""
    from ehstune.deploy.exportdir import ExportError, export_from_results
    from ehstune.tune.pareto import recommend
    from ehstune.tune.results import load_results

    results, study = tuned
    res = load_results(results)
    names = list(study.objectives.names)
    for c in study.study.controllers:
        rows = res.controller_trials(c)
        rows = rows[rows["trial"] >= 0]
        assert len(rows) == study.study.trials  # the target counts COMPLETE and PRUNED
        pruned = rows[rows["state"] == "PRUNED"]
        assert set(rows["state"]) == {"COMPLETE", "PRUNED"}
        assert pruned["diverged"].all() and not pruned["feasible"].any()
        assert (rows["state"] == "PRUNED").equals(rows["diverged"].astype(bool))
        assert pruned["reason"].str.startswith("diverged in").all()
        assert (pruned["rms_error_deg"] == math.inf).all()
        assert (pruned["constraint_max"] > 0).all()  # the divergence constraint
        assert not set(front(rows, names)["trial"]) & set(pruned["trial"])
        assert recommend(rows, names, study.report) not in set(pruned["trial"])
        n = int(pruned["trial"].iloc[0])
        with pytest.raises(ExportError, match=f"trial {n} diverged"):
            export_from_results(results, c, tmp_path / f"x_{c}", pick=f"trial:{n}")


def test_dashboard_stops_on_sigterm_that_arrives_during_a_request(tmp_path: Path) -> None:
    """wsgiref swallows an exception raised while it serves a request: a SIGTERM then was lost
    and the dashboard kept running. The server runs in a thread and the main thread only waits
    for signals, so it stops (143, one line) even while a client holds a request open."""
    import signal
    import socket

    pytest.importorskip("optuna_dashboard", reason="extra 'dashboard' not installed")
    url = f"sqlite:///{tmp_path / 'd.db'}"
    optuna.create_study(storage=url, study_name="d")
    proc = subprocess.Popen(
        [sys.executable, "-m", "ehstune", "dashboard", "--storage", url, "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        m = re.search(r"http://127\.0\.0\.1:(\d+)/", _first_line(proc, timeout=60))
        assert m, proc.poll()
        with socket.create_connection(("127.0.0.1", int(m.group(1))), timeout=30) as sock:
            sock.sendall(b"GET /api/studies HTTP/1.1\r\nHost: x\r\n")  # the request is not over
            time.sleep(1.0)
            proc.send_signal(signal.SIGTERM)
            _, err = proc.communicate(timeout=60)  # the request is still open
        assert proc.returncode == 143, err
        assert err.strip() == "ehstune dashboard: interrupted by SIGTERM"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
