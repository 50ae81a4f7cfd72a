"""How many local worker processes this machine can run: ``ehstune tune --workers`` is capped by
its cores and its available memory before any process is started."""

from __future__ import annotations

import os

from ..errors import ConfigError
from ..sim.memory import format_bytes

#: Local workers per usable core: beyond this they only wait for each other.
WORKERS_PER_CORE = 4
#: Resident memory of one worker process (interpreter, numba, optuna, the scenario set),
#: measured at ≈ 200 MB on the default studies, with headroom [bytes].
WORKER_BYTES = 256 << 20


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, else the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def available_memory() -> int | None:
    """Memory available for new processes [bytes] (``MemAvailable``), or None if unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, OSError, ValueError):
        return None


def max_workers() -> tuple[int, str]:
    """(largest allowed worker count, why): :data:`WORKERS_PER_CORE` per usable core, and no
    more than the available memory holds at :data:`WORKER_BYTES` each (at least 1)."""
    cores = usable_cores()
    limit, why = WORKERS_PER_CORE * cores, f"{WORKERS_PER_CORE} per core on {cores} core(s)"
    mem = available_memory()
    if mem is not None and mem // WORKER_BYTES < limit:
        limit = max(1, mem // WORKER_BYTES)
        why = f"{format_bytes(mem)} of available memory at {format_bytes(WORKER_BYTES)} each"
    return limit, why


def check_workers(workers: int) -> None:
    """Raise :class:`ConfigError` (key ``workers``) unless 1 ≤ ``workers`` ≤ :func:`max_workers`."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError("workers", "must be >= 1")
    limit, why = max_workers()
    if workers > limit:
        raise ConfigError("workers", f"must be <= {limit} on this machine ({why}; got {workers})")
