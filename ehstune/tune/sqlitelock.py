"""The lock file beside a SQLite storage: who holds it, a reported and bounded wait."""

from __future__ import annotations

import fcntl
import os
import socket
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from typing import Any

from ..errors import StorageError

LOCK_TIMEOUT_S = 120.0  # longest wait for a SQLite storage's lock file [s]
LOCK_NOTE_S = 3.0  # a wait this long is reported, with the lock's holder [s]


def _lock_holder(fh: Any) -> str:
    """Who holds the lock of ``fh``, as its holder wrote it (see :func:`sqlite_lock`)."""
    try:
        fh.seek(0)
        text = fh.read(200).decode("utf-8", "replace").strip()
    except OSError:
        text = ""
    return " ".join(text.split()) or "another process (it did not say which)"


def _stderr_note(text: str) -> None:
    print(f"ehstune: {text}", file=sys.stderr, flush=True)


@contextmanager
def sqlite_lock(
    database: str,
    what: str,
    timeout_s: float = LOCK_TIMEOUT_S,
    note: Callable[[str], None] = _stderr_note,
) -> Iterator[None]:
    """An exclusive ``flock`` on the lock file beside the SQLite file ``database``.

    The holder writes ``pid P on HOST, <what> since <UTC time>`` into the file. A wait longer
    than :data:`LOCK_NOTE_S` is reported to ``note`` with that line; after ``timeout_s`` a
    :class:`StorageError` names the holder (a stopped process, e.g. a tune after Ctrl-Z,
    never releases it).
    """
    path = f"{database}.lock"
    flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags, 0o644)
    except OSError as err:
        raise StorageError(f"{path}: cannot open the lock file: {err.strerror or err}") from None
    with os.fdopen(fd, "r+b") as fh:
        _acquire(fh, path, timeout_s, note)
        try:
            stamp = datetime.now(UTC).isoformat(timespec="seconds")
            fh.seek(0)
            fh.truncate()
            fh.write(
                f"pid {os.getpid()} on {socket.gethostname()}, {what} since {stamp}\n".encode()
            )
            fh.flush()
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _acquire(fh: Any, path: str, timeout_s: float, note: Callable[[str], None]) -> None:
    """Take the exclusive lock of ``fh``, polling (1 ms to 50 ms) until ``timeout_s``."""
    t0 = time.monotonic()
    pause, told = 0.001, False
    while True:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            pass
        waited = time.monotonic() - t0
        if waited >= timeout_s:
            raise StorageError(
                f"{path}: held by {_lock_holder(fh)} for more than {timeout_s:.0f} s; if that "
                "process is stopped (Ctrl-Z) continue it (fg, or kill -CONT PID) or end it, "
                "then run again"
            )
        if not told and waited >= LOCK_NOTE_S:
            note(f"waiting for {path}, held by {_lock_holder(fh)} (up to {timeout_s:.0f} s)")
            told = True
        time.sleep(pause)
        pause = min(2 * pause, 0.05)
