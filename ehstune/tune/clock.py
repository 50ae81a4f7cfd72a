"""Where a tuning run's time goes: wall time per kind of work (simulation, checks, sampler,
storage, results), for ``ehstune bench --study``."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

#: The kinds of work, in the order they are printed.
KINDS = ("simulation", "checks", "sampler", "storage", "results")


class Clock:
    """Accumulates wall time [s] per kind. Sections nest; time spent in an inner section is
    counted there only (``with clock("storage"): ... with clock("sampler"): ...``)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._stack: list[list[float]] = []  # [start, time in inner sections]

    @contextmanager
    def __call__(self, kind: str) -> Iterator[None]:
        frame = [time.perf_counter(), 0.0]
        self._stack.append(frame)
        try:
            yield
        finally:
            self._stack.pop()
            total = time.perf_counter() - frame[0]
            self.seconds[kind] = self.seconds.get(kind, 0.0) + total - frame[1]
            if self._stack:
                self._stack[-1][1] += total

    def add(self, kind: str, seconds: float) -> None:
        """Count ``seconds`` of ``kind`` measured elsewhere (an evaluation process)."""
        self.seconds[kind] = self.seconds.get(kind, 0.0) + seconds
