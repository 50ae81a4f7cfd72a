"""Memory estimates of the arrays whose size the user controls, and one limit for all of them.

A study or a flag can ask for arrays far beyond the machine (a 4096-trial population against
65 536 scenarios is 12 GiB of kernel output per call). Each entry point estimates what it will
allocate and refuses, with the estimate and the limit, before allocating anything.
"""

from __future__ import annotations

from ..errors import ConfigError

#: Largest estimated allocation of one step [bytes].
MEMORY_LIMIT_BYTES = 4 << 30

#: Per scenario: the sampled rows (Python lists while the set is built), the ScenarioSet
#: columns and the kernel's per-scenario inputs (true plant, disturbances, θ limit) [bytes].
SCENARIO_BYTES = 800
#: Per closed loop (gain set × scenario): kernel output row, record slot, metric views [bytes].
RUN_BYTES = 128
#: Per recorded trace sample: the 9 float64 channels of ``kernel.TRACE_CHANNELS`` [bytes].
TRACE_SAMPLE_BYTES = 9 * 8


def format_bytes(n: float) -> str:
    """``n`` bytes in the largest binary unit that keeps it ≥ 1 (``5.6 GiB``)."""
    for unit in ("bytes", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.3g} {unit}"
        n /= 1024
    raise AssertionError("unreachable")


def batch_bytes(n_gains: int, n_scenarios: int, n_record: int = 0, n_trace: int = 0) -> int:
    """Estimated memory of one ``run_batch`` call: G·S runs, ``n_record`` traces of
    ``n_trace`` samples each, and the S scenario rows [bytes]."""
    return (
        n_scenarios * SCENARIO_BYTES
        + n_gains * n_scenarios * RUN_BYTES
        + n_record * n_trace * TRACE_SAMPLE_BYTES
    )


def check_memory(estimate: int, what: str, key: str, source: str | None = None) -> None:
    """Raise :class:`ConfigError` naming ``key`` if ``estimate`` exceeds the limit."""
    if estimate > MEMORY_LIMIT_BYTES:
        raise ConfigError(
            key,
            f"{what} needs an estimated {format_bytes(estimate)} of memory, above the limit "
            f"of {format_bytes(MEMORY_LIMIT_BYTES)}",
            source,
        )
