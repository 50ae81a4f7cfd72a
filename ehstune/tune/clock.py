"""Where a tuning run's time goes: wall time per kind of work (simulation, checks, sampler,
storage, results), for ``ehstune bench --study``."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

#: The kinds of work, in the order they are printed. ``startup``: one-time loads inside the
#: run (numba's cache load or compile of each kernel loop, with numba's own start-up on the
#: first; cvxpy's import and the LMI problem), not counted as simulation or checks.
KINDS = ("simulation", "checks", "startup", "sampler", "storage", "results")


class Clock:
    """Accumulates wall time [s] per kind. Sections nest; time spent in an inner section is
    counted there only (``with clock("storage"): ... with clock("sampler"): ...``)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.cpu_seconds: dict[str, float] = {}  # CPU time of this process, all its threads
        self._stack: list[list[float]] = []  # [start, cpu start, inner wall, inner cpu]

    @contextmanager
    def __call__(self, kind: str) -> Iterator[None]:
        frame = [time.perf_counter(), time.process_time(), 0.0, 0.0]
        self._stack.append(frame)
        try:
            yield
        finally:
            self._stack.pop()
            wall = time.perf_counter() - frame[0]
            cpu = time.process_time() - frame[1]
            self.add(kind, wall - frame[2], cpu - frame[3])
            if self._stack:
                self._stack[-1][2] += wall
                self._stack[-1][3] += cpu

    def add(self, kind: str, seconds: float, cpu_seconds: float | None = None) -> None:
        """Count ``seconds`` of wall time (and CPU time) of ``kind`` measured elsewhere."""
        self.seconds[kind] = self.seconds.get(kind, 0.0) + seconds
        if cpu_seconds is not None:
            self.cpu_seconds[kind] = self.cpu_seconds.get(kind, 0.0) + cpu_seconds
