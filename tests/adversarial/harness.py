"""Run one adversarial case through the real CLI and classify what happened.

A case runs ``ehstune.cli.main(argv)`` in-process (stdout/stderr captured, a SIGALRM timeout,
the working directory set to the case's workspace) or as a subprocess. Its outcome is judged
against the tree of the workspace hashed before and after:

- ``traceback``: an exception escaped ``main`` or ``Traceback`` appears on stderr;
- ``hang``: the timeout fired;
- ``data lost``: a file that existed before is changed or gone (outside the case's ``allow``);
- ``write outside``: a file appeared outside the case's ``allow`` paths;
- ``clean error``: exit 2 and exactly one line on stderr; ``failed verification``: exit 1;
- ``ok``: exit 0.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import signal
import subprocess
import sys
import traceback
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from fnmatch import fnmatch
from pathlib import Path
from typing import Any

import pytest

from ehstune.cli import main

OUTCOMES = (
    "ok",
    "clean error",
    "failed verification",
    "wrong exit",
    "traceback",
    "hang",
    "data lost",
    "write outside",
)


@dataclass
class Tally:
    """Counts over every case run in the session (printed by the suite's conftest)."""

    attempts: int = 0
    counts: Counter[str] = field(default_factory=Counter)
    elsewhere: Counter[str] = field(default_factory=Counter)  # cases owned by other branches

    def add(self, result: Result, owner: str | None) -> None:
        self.attempts += 1
        for o in result.problems or [result.outcome]:
            (self.elsewhere if owner else self.counts)[o] += 1

    def as_dict(self) -> dict[str, Any]:
        """Plain data (JSON-able) of the counts, for sending from an xdist worker."""
        return {
            "attempts": self.attempts,
            "counts": dict(self.counts),
            "elsewhere": dict(self.elsewhere),
        }

    def merge(self, data: dict[str, Any]) -> None:
        """Add the counts of another tally's :meth:`as_dict` (another xdist worker's)."""
        self.attempts += int(data["attempts"])
        self.counts.update(data["counts"])
        self.elsewhere.update(data["elsewhere"])

    def lines(self) -> list[str]:
        c = self.counts
        out = [
            f"attempts {self.attempts}",
            f"clean errors {c['clean error']}, failed verifications {c['failed verification']}, "
            f"ok {c['ok']}, clean interrupts {c['clean interrupt']}",
            f"tracebacks {c['traceback']}, data lost {c['data lost']}, writes outside the "
            f"target {c['write outside']}, hangs {c['hang']}, wrong exit {c['wrong exit']}",
        ]
        if self.elsewhere:
            out.append(
                "cases owned by other branches (xfail here): "
                + ", ".join(f"{k} {v}" for k, v in sorted(self.elsewhere.items()))
            )
        return out


#: Where the session's :class:`Tally` lives (``config.stash``). Under pytest-xdist each worker
#: sends its tally's :meth:`Tally.as_dict` in ``workeroutput[WORKER_OUTPUT]`` and the controller
#: merges them into its own (tests/conftest.py), which the terminal summary prints.
TALLY = pytest.StashKey[Tally]()
WORKER_OUTPUT = "adversarial_tally"


@dataclass
class Result:
    """What one case did."""

    rc: int | None
    stdout: str
    stderr: str
    outcome: str  # the exit classification (see the module docstring)
    problems: list[str]  # traceback / hang / data lost / write outside, if any
    lost: list[str]
    new: list[str]

    def describe(self) -> str:
        return (
            f"rc={self.rc} outcome={self.outcome} problems={self.problems} lost={self.lost} "
            f"new={self.new}\nstderr: {self.stderr[-2000:]}"
        )


class _Hang(BaseException):
    """Raised by the SIGALRM handler (a BaseException: no ``except Exception`` swallows it)."""


def snapshot(root: Path) -> dict[str, str]:
    """Relative path → SHA-256 (or ``dir``/``link``/``other``) of everything under ``root``."""
    out: dict[str, str] = {}
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in [*dirnames, *filenames]:
            p = Path(dirpath) / name
            rel = str(p.relative_to(root))
            if p.is_symlink():
                out[rel] = "link:" + os.readlink(p)
            elif p.is_dir():
                out[rel] = "dir"
            elif p.is_file():
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
            else:
                out[rel] = "other"
    return out


def _allowed(rel: str, allow: Sequence[str]) -> bool:
    """``rel`` is an allowed path, lies under one, or matches one that is a glob pattern."""
    return any(
        rel == a or rel.startswith(a.rstrip("/") + "/") or ("*" in a and fnmatch(rel, a))
        for a in allow
    )


@contextlib.contextmanager
def _alarm(seconds: float) -> Iterator[None]:
    def fire(signum: int, frame: object) -> None:
        raise _Hang

    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


#: Acceptable outcomes of each expectation; "any" is for fuzzed inputs that may be valid.
EXPECTED: dict[str, tuple[str, ...]] = {
    "error": ("clean error",),
    "fail": ("failed verification",),
    "ok": ("ok",),
    "any": ("ok", "clean error", "failed verification"),
}


def _classify(rc: int | None, stderr: str, expect: str) -> str:
    if rc == 0:
        return "ok"
    if rc == 2 and len(stderr.strip().splitlines()) == 1:
        return "clean error"
    if rc == 1 and "failed verification" in EXPECTED[expect]:
        return "failed verification"
    return "wrong exit"


def run_case(
    argv: Sequence[str],
    root: Path,
    expect: str = "error",
    allow: Sequence[str] = (),
    timeout: float = 60.0,
    subprocess_run: bool = False,
) -> Result:
    """Run ``ehstune argv`` with ``root`` as working directory and judge it.

    ``expect`` is ``error`` (exit 2, one line), ``fail`` (exit 1), ``ok`` or ``any`` (one of
    them: fuzzed input may be valid); ``allow`` lists
    the paths (relative to ``root``; a pattern with ``*`` matches as :func:`fnmatch.fnmatch`)
    that the command may create or change.
    """
    before = snapshot(root)
    problems: list[str] = []
    rc: int | None
    if subprocess_run:
        try:
            p = subprocess.run(
                [sys.executable, "-m", "ehstune", *argv],
                cwd=root,
                capture_output=True,
                text=True,
                timeout=timeout,
                check=False,
            )
            rc, out, err = p.returncode, p.stdout, p.stderr
        except subprocess.TimeoutExpired as e:
            rc, out, err = None, str(e.stdout or ""), str(e.stderr or "")
            problems.append("hang")
    else:
        o, e = io.StringIO(), io.StringIO()
        cwd = os.getcwd()
        os.chdir(root)
        try:
            with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e), _alarm(timeout):
                rc = main(list(argv))
        except _Hang:
            rc = None
            problems.append("hang")
        except SystemExit as exc:  # argparse: usage error, exit 2 with a usage line
            rc = exc.code if isinstance(exc.code, int) else 2
        except BaseException:  # anything escaping main is the finding
            rc = None
            e.write(traceback.format_exc())
            problems.append("traceback")
        finally:
            os.chdir(cwd)
        out, err = o.getvalue(), e.getvalue()
        if rc == 2 and err.startswith("usage:"):  # argparse's own refusal: usage + one line
            err = err.strip().splitlines()[-1]
    if "Traceback (most recent call last)" in err and "traceback" not in problems:
        problems.append("traceback")
    after = snapshot(root)
    lost = sorted(k for k, h in before.items() if after.get(k) != h and not _allowed(k, allow))
    new = sorted(k for k in after if k not in before and not _allowed(k, allow))
    if lost:
        problems.append("data lost")
    if new:
        problems.append("write outside")
    outcome = _classify(rc, err, expect)
    wanted = EXPECTED[expect]
    if outcome not in wanted and "traceback" not in problems and "hang" not in problems:
        problems.append("wrong exit")
    return Result(rc, out, err, outcome, problems, lost, new)
