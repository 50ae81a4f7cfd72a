"""Helpers of the tuning reliability tests: tiny studies, storage snapshots, process trees."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import optuna

TINY = """
[study]
name = "{name}"
seed = 5
trials = {trials}
population = {population}
controllers = {controllers}

[simulation]
duration = {duration}
t_skip = 0.05

[uncertainty]
scenarios = 2
delta_f = [-0.3, 0.3]

[stability]
constraint = "lmi"
"""


def write_study(
    tmp: Path,
    name: str = "rel",
    trials: int = 8,
    population: int = 4,
    controllers: str = '["bsmc"]',
    duration: float = 0.2,
    extra: str = "",
) -> Path:
    """A tiny study file (2 scenarios, ``duration`` seconds) in ``tmp``."""
    path = tmp / f"{name}.toml"
    text = TINY.format(
        name=name,
        trials=trials,
        population=population,
        controllers=controllers,
        duration=duration,
    )
    path.write_text(text + extra)
    return path


def cli(*args: str) -> list[str]:
    """The ``ehstune`` command line in this interpreter (PYTHONPATH is inherited)."""
    return [sys.executable, "-m", "ehstune", *args]


def by_state(url: str, name: str) -> dict[str, list[optuna.trial.FrozenTrial]]:
    """Trials of one optuna study grouped by state name."""
    s = optuna.load_study(study_name=name, storage=url)
    out: dict[str, list[optuna.trial.FrozenTrial]] = {}
    for t in s.get_trials(deepcopy=False):
        out.setdefault(t.state.name, []).append(t)
    return out


def children(pid: int) -> list[int]:
    """Live (non-zombie) direct children of ``pid``, from /proc."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(entry))
    return out


def alive(pid: int) -> bool:
    """Whether ``pid`` exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def evaluated(st: dict[str, list[optuna.trial.FrozenTrial]]) -> int:
    """Evaluated trials of a :func:`by_state` result: COMPLETE, and PRUNED (diverged)."""
    return len(st.get("COMPLETE", [])) + len(st.get("PRUNED", []))


def count_complete(db: Path, name: str) -> int:
    """Evaluated (COMPLETE or PRUNED) trials of study ``name`` in SQLite file ``db``, read-only
    (0 while the file or its schema does not exist yet: opening it through optuna would race the
    tuner's schema)."""
    import sqlite3

    if not db.exists():
        return 0
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=30) as conn:
            (n,) = conn.execute(
                "SELECT count(*) FROM trials JOIN studies USING (study_id) "
                "WHERE study_name = ? AND state IN ('COMPLETE', 'PRUNED')",
                (name,),
            ).fetchone()
    except sqlite3.Error:
        return 0
    return int(n)


def assert_bad_study_rejected(tmp_path: Path, body: str, key: str) -> None:
    """``ehstune tune`` of a stabc study with ``body`` appended exits 2 with one stderr line
    naming ``key``, prints nothing and writes no results directory."""
    study = tmp_path / "bad.toml"
    study.write_text(f'[study]\nname = "bad"\ncontrollers = ["stabc"]\n{body}', encoding="utf-8")
    res = tmp_path / "results"
    r = subprocess.run(
        [sys.executable, "-m", "ehstune", "tune", str(study), "--results", str(res), "--quiet"],
        capture_output=True, text=True, env=os.environ.copy(), timeout=120,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0], r.stderr
    assert r.stdout == ""
    assert not res.exists()
