"""SIGINT and SIGTERM at any moment of ``python -m ehstune``: exit 130/143, one line on stderr.

The moments are counted from when the process has installed its own SIGTERM handler (read
from ``SigCgt`` in ``/proc/PID/status``: the first thing :mod:`ehstune.entry` does), so the
interpreter's own start-up, which no program controls, is not what is measured, and a loaded
machine cannot turn a moment into another. ``tune`` is interrupted during its imports, while
``build_parser`` runs, while it loads the study and while it tunes; the dashboard while a
client polls its API without pause (wsgiref logs and ignores a ``KeyboardInterrupt`` raised
inside a request).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

from .harness import Tally
from .workspace import STUDY_TOML

pytestmark = pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc")

#: Seconds after the handlers are installed (start-up of `tune` takes about 1.5 s here).
MOMENTS = (0.0, 0.1, 0.3, 0.7, 1.2, 2.0)
#: A library that ``tune`` loads while it starts (optuna needs it): mapped after the handlers.
HEAVY_MAPPED = "numpy"


def _caught(pid: int, signum: int) -> bool:
    """Whether process ``pid`` has a handler for ``signum`` (False once it is gone)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    for line in text.splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (signum - 1) & 1)
    return False


def _start(argv: list[str], cwd: Path) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "ehstune", *argv],
        cwd=cwd,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def _mapped(pid: int, name: str) -> bool:
    """Whether a shared object whose path contains ``name`` is mapped into ``pid``."""
    try:
        return any(name in line and ".so" in line for line in open(f"/proc/{pid}/maps"))
    except OSError:
        return False


def _wait_for_handler(proc: subprocess.Popen[str], timeout: float = 30.0) -> None:
    """Busy-wait until ``proc`` handles SIGTERM; check that it did before any heavy import."""
    end = time.monotonic() + timeout
    while True:
        heavy = _mapped(proc.pid, HEAVY_MAPPED)  # read before the handler: see the assert
        if _caught(proc.pid, signal.SIGTERM):
            break
        assert proc.poll() is None, f"exited {proc.returncode} before installing its handlers"
        assert time.monotonic() < end, "no SIGTERM handler after 30 s"
    assert not heavy, f"{HEAVY_MAPPED} was loaded before the stop signals were handled"


def _finish(proc: subprocess.Popen[str], timeout: float = 60.0) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"still running {timeout} s after the signal (a hang); stderr: {err[-2000:]}")
    return proc.returncode, out, err


def _check(rc: int, err: str, signum: int) -> None:
    lines = err.strip().splitlines()
    assert "Traceback" not in err, err[-3000:]
    assert rc == 128 + signum, (rc, err[-2000:])
    assert len(lines) == 1, err[-2000:]
    assert "interrupted" in lines[0], lines


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["INT", "TERM"])
@pytest.mark.parametrize("moment", MOMENTS)
def test_tune_start_up(signum: int, moment: float, tmp_path: Path, tally: Tally) -> None:
    (tmp_path / "study.toml").write_text(STUDY_TOML, encoding="utf-8")
    argv = ["tune", "study.toml", "--trials", "100000", "--results", "res", "--quiet"]
    proc = _start(argv, tmp_path)
    _wait_for_handler(proc)
    time.sleep(moment)
    proc.send_signal(signum)
    rc, _, err = _finish(proc)
    tally.attempts += 1
    tally.counts["clean interrupt" if rc == 128 + signum else "wrong exit"] += 1
    _check(rc, err, signum)


def _dashboard_storage(tmp: Path) -> str:
    import optuna

    url = f"sqlite:///{tmp / 'dash.db'}"
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    s = optuna.create_study(storage=url, study_name="dash", directions=["minimize"] * 2)
    s.optimize(lambda t: (t.suggest_float("x", 0, 1), t.suggest_float("y", 0, 1)), n_trials=20)
    return url


def _poll(base: str, stop: threading.Event, count: list[int]) -> None:
    """GET the API as fast as the server answers (what the browser does, without pause)."""
    paths = ["api/studies", "api/studies/1?after=0", "api/meta"]
    while not stop.is_set():
        for p in paths:
            try:
                with urllib.request.urlopen(base + p, timeout=5) as r:
                    r.read()
                count[0] += 1
            except OSError:
                if stop.is_set():
                    return


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["INT", "TERM"])
def test_dashboard_stops_on_the_first_signal_under_polling(
    signum: int, tmp_path: Path, tally: Tally
) -> None:
    pytest.importorskip("optuna_dashboard")
    url = _dashboard_storage(tmp_path)
    for attempt in range(2):
        proc = _start(["dashboard", "--storage", url, "--port", "0"], tmp_path)
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "optuna-dashboard on http://" in line, (line, proc.poll())
        base = line.split(" on ", 1)[1].split()[0]
        stop, count = threading.Event(), [0]
        pollers = [
            threading.Thread(target=_poll, args=(base, stop, count), daemon=True) for _ in range(2)
        ]
        for t in pollers:
            t.start()
        end = time.monotonic() + 30
        while count[0] < 20 + 10 * attempt and time.monotonic() < end:
            time.sleep(0.01)
        assert count[0] >= 20, "the dashboard answered too few requests"
        proc.send_signal(signum)  # once: a second one is what this must not need
        rc, _, err = _finish(proc, timeout=20)
        stop.set()
        tally.attempts += 1
        tally.counts["clean interrupt" if rc == 128 + signum else "wrong exit"] += 1
        _check(rc, err, signum)
