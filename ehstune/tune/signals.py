"""One signal path for tuning: SIGINT and SIGTERM set a flag that is checked at safe points.

Raising ``KeyboardInterrupt`` wherever the signal lands can hit SQLAlchemy's cleanup (which
swallows it and leaves the process running) or the middle of a ``tell`` (which then fails a
trial already told). Inside :class:`StopSignals` the handlers only record the signal; the
tuning loop calls :meth:`StopSignals.check` between storage operations and after each batch,
and raises :class:`~ehstune.errors.Interrupted` there. A second SIGINT raises at once (the
usual "press again to abort"). Handlers are installed from the main thread only and the
previous ones are restored on exit.
"""

from __future__ import annotations

import signal
import threading
import time
from types import FrameType, TracebackType

from ..errors import Interrupted

#: The signals that stop a tuning run.
STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)


class StopSignals:
    """Record SIGINT/SIGTERM while active; ``check()`` raises ``Interrupted`` once one arrived."""

    def __init__(self, signals: tuple[signal.Signals, ...] = STOP_SIGNALS) -> None:
        self.signals = signals
        self.signum: int | None = None
        self._old: dict[signal.Signals, object] = {}

    def _handle(self, signum: int, _frame: FrameType | None) -> None:
        if self.signum == signal.SIGINT and signum == signal.SIGINT:
            raise Interrupted(signum, "interrupted twice by SIGINT; aborted")
        if self.signum is None:
            self.signum = signum

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for s in self.signals:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)  # type: ignore[arg-type]
        self._old.clear()

    @property
    def stopped(self) -> bool:
        return self.signum is not None

    def check(self) -> None:
        """Raise :class:`Interrupted` if a stop signal arrived."""
        if self.signum is not None:
            raise Interrupted(self.signum, stop_message(self.signum))

    def sleep(self, seconds: float) -> None:
        """Sleep up to ``seconds``, returning early (then raising) when a signal arrives."""
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            self.check()
            time.sleep(min(0.1, left))
        self.check()


def stop_message(signum: int) -> str:
    """The one-line message of a run stopped by ``signum``."""
    name = signal.Signals(signum).name
    return (
        f"interrupted by {name}; the unfinished trials of the round were failed, completed "
        "ones are kept — re-run the same command to resume"
    )
