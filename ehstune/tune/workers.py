"""Local worker processes for ``ehstune tune --workers K`` (they share one RDB storage)."""

from __future__ import annotations

import multiprocessing as mp
import time
from typing import TYPE_CHECKING, Any

import numba

from ..errors import EhstuneError

if TYPE_CHECKING:
    import optuna

    from ..study import Study
    from .progress import TuneProgress


def _worker_main(payload: dict[str, Any]) -> None:  # pragma: no cover - runs in a subprocess
    from ..analysis.stability import estimate_study_bounds
    from ..study import parse_study
    from .runner import run_worker

    numba.set_num_threads(payload["threads"])
    study = parse_study(payload["config"])
    run_worker(
        study,
        payload["url"],
        payload["target"],
        payload["seed"],
        study.scenario_set(),
        estimate_study_bounds(study),
        worker=payload["worker"],
    )


def run_processes(
    study: Study,
    url: str,
    target: int,
    seed: int,
    workers: int,
    studies: dict[str, optuna.Study],
    bar: TuneProgress,
) -> None:
    """Start ``workers`` processes on ``url`` and poll the storage for progress until done.

    Each worker gets ``max(1, threads // workers)`` kernel threads. Raises EhstuneError if a
    worker fails (the trials it completed stay in the storage).
    """
    from .runner import _counts

    ctx = mp.get_context("spawn")
    payload = {
        "config": study.model_dump(mode="json", by_alias=True),
        "url": url,
        "target": target,
        "seed": seed,
        "threads": max(1, numba.get_num_threads() // workers),
    }
    procs = [
        ctx.Process(target=_worker_main, args=({**payload, "worker": i},), daemon=False)
        for i in range(workers)
    ]
    for p in procs:
        p.start()
    try:
        while any(p.is_alive() for p in procs):
            for c, s in studies.items():
                done, _, feas = _counts(s)
                bar.update(c, done, target, feas, s)
            time.sleep(1.0)
    except BaseException:
        for p in procs:
            p.terminate()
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
