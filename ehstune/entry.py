"""The entry point of the ``ehstune`` console script and of ``python -m ehstune``.

One signal path from the first line: :func:`run` installs handlers for SIGINT and SIGTERM
before anything else is imported. Until a command starts (the imports, ``build_parser``,
argument parsing) there is nothing to save, so a signal exits at once with one line on stderr
and status 128 + signal (130, 143). From the moment :func:`ehstune.cli.main` starts the
command, SIGINT raises ``KeyboardInterrupt`` and SIGTERM :class:`~ehstune.errors.Interrupted`,
which the command's cleanup (atomic writes, a tuning round) sees and ``main`` turns into the
same one line and status. Only the interpreter's own start-up, before this module runs, is
outside the path. This module imports nothing but the standard library's ``os``, ``signal``
and ``sys``.
"""

from __future__ import annotations

import os
import signal
import sys
from types import FrameType

#: The signals that stop a command.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def exit_now(signum: int, _frame: FrameType | None) -> None:
    """Signal handler: one line on stderr, exit ``128 + signum`` (no cleanup is needed)."""
    name = signal.Signals(signum).name
    try:
        os.write(2, f"ehstune: interrupted by {name}\n".encode())
    finally:
        os._exit(128 + signum)


def install() -> None:
    """Make SIGINT and SIGTERM exit at once (:func:`exit_now`); main thread only."""
    for s in STOP_SIGNALS:
        signal.signal(s, exit_now)


def run() -> int:
    """Run ``ehstune`` with ``sys.argv``; returns the exit status."""
    install()
    from .cli import main

    status = main()
    try:
        sys.stdout.flush()  # before a late signal's os._exit could drop buffered output
    except (OSError, ValueError):
        pass
    return status
