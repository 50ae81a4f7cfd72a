"""Local worker processes for ``ehstune tune --workers K`` (they share one RDB storage).

Workers die with their parent: each asks the kernel for SIGTERM when its parent dies
(``prctl(PR_SET_PDEATHSIG)`` on Linux) and also polls its parent's pid, so killing the parent,
even with SIGKILL, leaves no orphan past its current batch. Workers start with SIGINT ignored
(a terminal's Ctrl-C reaches the parent, which stops them with SIGTERM); SIGTERM makes a worker
finish its batch, fail the rest of its round and exit with status 143.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from typing import TYPE_CHECKING, Any

import numba
import optuna

from ..errors import EhstuneError, Interrupted
from .records import counts
from .signals import StopSignals
from .stale import fail_trials_of, running_trials, waiting_note, worker_tag
from .storage import GRACE_S, HEARTBEAT_S, Storage, open_storage

if TYPE_CHECKING:
    import optuna

    from ..study import Study
    from .progress import TuneProgress

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
PARENT_POLL_S = 1.0  # fallback poll of the parent's pid [s]


def _die_with_parent(parent: int) -> None:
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


def _worker_main(payload: dict[str, Any]) -> None:  # pragma: no cover - runs in a subprocess
    _die_with_parent(payload["parent"])
    from ..analysis.stability import estimate_study_bounds
    from ..study import parse_study
    from .loop import run_worker

    optuna.logging.set_verbosity(payload["verbosity"])  # the parent's (the caller's) choice
    numba.set_num_threads(payload["threads"])
    study = parse_study(payload["config"])
    with StopSignals((signal.SIGTERM,)) as stop:
        try:
            run_worker(
                study,
                payload["url"],
                payload["target"],
                payload["seed"],
                study.scenario_set(),
                estimate_study_bounds(study),
                stop,
                worker=payload["worker"],
            )
        except Interrupted as err:
            sys.exit(err.exit_status)
        except EhstuneError as err:
            print(f"ehstune worker {payload['worker']}: error: {err}", file=sys.stderr)
            sys.exit(2)


def run_processes(
    study: Study,
    url: str,
    target: int,
    seed: int,
    workers: int,
    studies: dict[str, optuna.Study],
    bar: TuneProgress,
    stop: StopSignals,
) -> None:
    """Start ``workers`` processes on ``url`` and poll the storage for progress until done.

    Each worker gets ``max(1, threads // workers)`` kernel threads. On a stop signal the
    workers are sent SIGTERM and awaited (a second SIGINT kills them), then ``Interrupted`` is
    raised. Raises EhstuneError if a worker fails (the trials it completed stay in the storage).
    """
    ctx = mp.get_context("spawn")
    payload = {
        "config": study.model_dump(mode="json", by_alias=True),
        "url": url,
        "target": target,
        "seed": seed,
        "threads": max(1, numba.get_num_threads() // workers),
        "parent": os.getpid(),
        "verbosity": optuna.logging.get_verbosity(),
    }
    storage = open_storage(url)
    procs = [
        ctx.Process(target=_worker_main, args=({**payload, "worker": i},), daemon=False)
        for i in range(workers)
    ]
    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None  # inherited by workers
    try:
        for p in procs:
            p.start()
    finally:
        if main:
            signal.signal(signal.SIGINT, old)
    try:
        while any(p.is_alive() for p in procs):
            stop.check()
            for c, s in studies.items():
                done, _, feas = counts(s)
                bar.update(c, done, target, feas, s)
                msg = waiting_note(running_trials(storage, s._study_id), GRACE_S, 2 * HEARTBEAT_S)
                if msg:
                    bar.note(f"{c}: {msg}")
            stop.sleep(1.0)
    except BaseException:
        _stop_workers(procs, storage, studies)
        raise
    finally:
        for p in procs:
            p.join()
    bad = [p.exitcode for p in procs if p.exitcode != 0]
    if bad:
        raise EhstuneError(
            f"{len(bad)} of {workers} workers failed (exit codes {bad}); "
            "completed trials are kept — re-run the same command to finish"
        )


def _stop_workers(procs: list[Any], storage: Storage, studies: dict[str, optuna.Study]) -> None:
    """SIGTERM every worker and wait; a second SIGINT meanwhile kills them and fails the
    trials they left RUNNING."""
    for p in procs:
        if p.is_alive():
            p.terminate()
    try:
        for p in procs:
            p.join()
    except BaseException:
        for p in procs:
            p.kill()
            p.join()
        tags = {worker_tag(p.pid) for p in procs}
        for s in studies.values():
            fail_trials_of(storage, s._study_id, tags, "interrupted: worker killed on abort")
        raise
