"""Local evaluation processes for ``ehstune tune --workers K``.

One process (the tuner) asks every generation of the sampler, in order, and stores the
results in that order; the K worker processes only evaluate: each round's gain sets are cut
into K contiguous shares, one per worker, and the evaluations are put back together in the
order asked. A gain set's evaluation does not depend on the batch it is simulated in (the
kernel's runs are independent, the checks per gain set), so ``--workers K`` stores the same
trials, bit for bit, as ``--workers 1`` for the same seed; only the time they take differs.

Workers die with their parent: each asks the kernel for SIGTERM when its parent dies
(``prctl(PR_SET_PDEATHSIG)`` on Linux) and also polls its parent's pid; a worker whose parent
died fails the trials its parent left RUNNING (they would be failed as stale by the next run
anyway) and exits. Workers start with SIGINT ignored (a terminal's Ctrl-C reaches the parent,
which finishes its round and then closes them).
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from types import TracebackType
from typing import TYPE_CHECKING, Any

import numba
import optuna

from ..errors import EhstuneError
from .clock import Clock
from .records import study_name
from .stale import fail_trials_of, worker_tag

if TYPE_CHECKING:
    from multiprocessing.connection import Connection

    from ..analysis.stability import PerturbationBounds
    from ..controllers import Gains
    from ..sim.governor import Governor
    from ..sim.scenarios import ScenarioSet
    from ..study import Study
    from .evaluation import Evaluation

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
PARENT_POLL_S = 1.0  # fallback poll of the parent's pid [s]


def _die_with_parent(parent: int, on_death: Any = None) -> None:
    """SIGTERM this process when ``parent`` dies (prctl on Linux, plus a polling thread)."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):
            pass

    def _poll() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=_poll, daemon=True, name="ehstune-parent-poll").start()


def shares(n: int, k: int) -> list[slice]:
    """``n`` items cut into ``k`` contiguous shares as equal as possible (empty ones left
    out), in order."""
    out, start = [], 0
    for i in range(k):
        size = n // k + (1 if i < n % k else 0)
        if size:
            out.append(slice(start, start + size))
        start += size
    return out


def _fail_parents_trials(payload: dict[str, Any], wait_s: float = 5.0) -> None:  # pragma: no cover
    """Once the parent is gone for sure (reparented within ``wait_s``), fail the trials it
    left RUNNING."""
    deadline = time.monotonic() + wait_s
    while os.getppid() == payload["parent"]:
        if time.monotonic() > deadline:
            return  # still alive: it stores or fails its trials itself
        time.sleep(0.05)
    from .storage import open_storage

    for _ in range(3):
        try:
            storage = open_storage(payload["url"])
            reason = f"interrupted: the tuner {payload['owner']} was killed"
            for name in payload["studies"]:
                sid = storage.get_study_id_from_name(name)
                fail_trials_of(storage, sid, {payload["owner"]}, reason)
            return
        except Exception as err:  # else the next run fails them as stale
            print(f"ehstune worker: cannot fail the tuner's trials: {err}", file=sys.stderr)
            time.sleep(0.5)


def _worker_main(payload: dict[str, Any], conn: Connection) -> None:  # pragma: no cover
    parent = payload["parent"]

    def _on_term(_signum: int, _frame: Any) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # the prctl and the poll both send one
        # The tuner's death signal can arrive before this process is reparented (getppid()
        # still the tuner's): wait a moment for that, then fail what the tuner left RUNNING.
        # A tuner that stops its workers itself is still alive after the wait and fails its
        # own trials.
        _fail_parents_trials(payload, wait_s=1.0)
        os._exit(143)

    signal.signal(signal.SIGTERM, _on_term)
    _die_with_parent(parent)
    from ..controllers import get
    from ..study import parse_study
    from .evaluation import evaluate_batch

    optuna.logging.set_verbosity(payload["verbosity"])
    numba.set_num_threads(payload["threads"])
    study = parse_study(payload["config"])
    scenarios, bounds = payload["scenarios"], payload["bounds"]
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the tuner closed the pipe without a goodbye: it died
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            _fail_parents_trials(payload)
            return
        if msg is None:
            return
        c, rows, govs, scen = msg
        gains = [get(c).make_gains(free, opts) for free, opts in rows]
        clock = Clock()
        try:
            scen = scenarios if scen is None else scen
            evals = evaluate_batch(study, c, gains, scen, bounds, govs, clock)
            conn.send(("ok", evals, clock.seconds, clock.cpu_seconds))
        except Exception as err:
            conn.send(("error", f"{type(err).__name__}: {err}", {}, {}))


class EvaluationPool:
    """``workers`` evaluation processes for one study; calling it evaluates one round like
    :func:`~ehstune.tune.evaluation.evaluate_batch`, shared out and put back in order.

    Each worker gets ``max(1, threads // workers)`` kernel threads. Use as a context manager:
    leaving it closes the workers (SIGTERM, then SIGKILL for one that does not stop).
    """

    def __init__(
        self,
        study: Study,
        url: str,
        workers: int,
        scenarios: ScenarioSet,
        bounds: PerturbationBounds,
        clock: Clock | None = None,
    ) -> None:
        self.clock = clock
        self._scenarios = scenarios
        ctx = mp.get_context("spawn")
        payload = {
            "config": study.model_dump(mode="json", by_alias=True),
            "url": url,
            "scenarios": scenarios,
            "bounds": bounds,
            "threads": max(1, numba.get_num_threads() // workers),
            "parent": os.getpid(),
            "owner": worker_tag(),
            "studies": [
                study_name(study, c, r)
                for r in range(study.study.replicates)
                for c in study.study.controllers
            ],
            "verbosity": optuna.logging.get_verbosity(),
        }
        self._conns: list[Connection] = []
        self._procs: list[Any] = []
        main = threading.current_thread() is threading.main_thread()
        old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None  # inherited
        try:
            for _ in range(workers):
                ours, theirs = ctx.Pipe()
                p = ctx.Process(target=_worker_main, args=(payload, theirs), daemon=False)
                p.start()
                theirs.close()
                self._conns.append(ours)
                self._procs.append(p)
        finally:
            if main:
                signal.signal(signal.SIGINT, old)

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self._procs]

    def __call__(
        self,
        c: str,
        gains: list[Gains],
        govs: Sequence[Governor],
        scenarios: ScenarioSet | None = None,
    ) -> list[Evaluation]:
        """Evaluate on ``scenarios`` (None: the pool's set)."""
        parts = shares(len(gains), len(self._conns))
        scen = None if scenarios is self._scenarios else scenarios
        for conn, part in zip(self._conns, parts, strict=False):
            rows = [(g.free(), g.options()) for g in gains[part]]  # gain models do not pickle
            conn.send((c, rows, list(govs[part]), scen))
        out: list[Evaluation] = []
        for i, (conn, _) in enumerate(zip(self._conns, parts, strict=False)):
            try:
                kind, body, seconds, cpu = conn.recv()
            except (EOFError, OSError):
                code = self._procs[i].exitcode
                raise EhstuneError(f"evaluation worker {i} died (exit code {code})") from None
            if kind != "ok":
                raise EhstuneError(f"evaluation worker {i} failed: {body}")
            out += body
            if self.clock is not None:
                for k, v in seconds.items():  # wall time: the shares run at once
                    self.clock.add(k, v / len(parts), cpu.get(k))
        return out

    def __enter__(self) -> EvaluationPool:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        for conn in self._conns:
            try:
                conn.send(None)
            except OSError:
                pass
        clean = et is None
        for p in self._procs:
            p.join(timeout=30 if clean else 0.5)
            if p.is_alive():
                p.terminate()
                p.join(timeout=10)
            if p.is_alive():
                p.kill()
                p.join()
        for conn in self._conns:
            conn.close()
