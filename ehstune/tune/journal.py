"""optuna's JournalStorage as a tuning storage: the file and Redis backends, with heartbeats.

URLs (``--storage`` or ``[study] storage``):

- ``journal:///PATH``: the journal file backend; ``PATH`` as in an SQLite URL, so
  ``journal:///results/x/study.log`` is relative to the working directory and
  ``journal:////srv/ehstune/x.log`` absolute. One machine (or a POSIX file system shared by
  all, e.g. NFS); appends are guarded by optuna's symlink lock, which a killed process leaves
  behind for at most :data:`FILE_LOCK_GRACE_S`.
- ``redis://[:PASSWORD@]HOST:PORT/DB`` (or ``rediss://`` for TLS): the Redis backend, for
  workers on several machines. ``?prefix=NAME`` keeps the keys under ``NAME:`` (default none,
  as ``optuna-dashboard redis://...`` reads them).

optuna's ``JournalStorage`` sends no heartbeats; :class:`HeartbeatJournalStorage` adds optuna's
heartbeat interface (:class:`~optuna.storages._heartbeat.BaseHeartbeat`): a heartbeat is the
trial system attribute :data:`HEARTBEAT`, seconds since the epoch on the backend's clock (the
Redis server's ``TIME``; the local clock for a file), so stale detection works as on an RDB.
"""

from __future__ import annotations

import fcntl
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import parse_qs, urlencode, urlsplit, urlunsplit

import optuna
from optuna.storages import JournalStorage
from optuna.storages._heartbeat import BaseHeartbeat
from optuna.storages.journal import (
    BaseJournalBackend,
    JournalFileBackend,
    JournalFileSymlinkLock,
    JournalRedisBackend,
)
from optuna.trial import FrozenTrial, TrialState

from ..credentials import connect_url, hide_secrets, redact_url
from ..errors import ConfigError
from ..fileio import FileWriteError, check_target

#: URL schemes of the journal storages.
FILE_SCHEME = "journal"
REDIS_SCHEMES = ("redis", "rediss")
#: Trial system attribute: the trial's last heartbeat [s since the epoch, backend clock].
HEARTBEAT = "ehstune:heartbeat"
#: A journal file's append lock left by a killed process is broken after this long [s].
FILE_LOCK_GRACE_S = 30
#: A Redis claim lock left by a killed process expires after this long [s].
REDIS_LOCK_TTL_S = 120

StaleCallback = Callable[["optuna.Study", FrozenTrial], None]


def is_journal_url(url: str) -> bool:
    """Whether ``url`` names a journal storage (file or Redis) rather than an RDB."""
    scheme = url.split(":", 1)[0].lower()
    return scheme == FILE_SCHEME or scheme in REDIS_SCHEMES


def journal_file(url: str) -> Path | None:
    """The log file of a ``journal:///PATH`` URL (None for Redis); ``ConfigError`` if empty."""
    if url.split(":", 1)[0].lower() != FILE_SCHEME:
        return None
    rest = url.split(":", 1)[1]
    if not rest.startswith("///") or len(rest) == 3:
        raise ConfigError(
            "storage",
            f"{url!r}: a journal file is journal:///PATH (relative) or journal:////PATH "
            "(absolute), e.g. journal:///results/study.log",
        )
    return Path(rest[3:])


def _redis_parts(url: str) -> tuple[str, str]:
    """(Redis URL without ``prefix``, key prefix) of a ``redis://...?prefix=NAME`` URL."""
    parts = urlsplit(url)
    query = parse_qs(parts.query, keep_blank_values=True)
    prefix = query.pop("prefix", [""])[-1]
    rest = urlencode(query, doseq=True)
    return urlunsplit(parts._replace(query=rest)), prefix


def journal_backend(url: str, create: bool = True) -> BaseJournalBackend:
    """The journal backend a URL names (the file is created with ``create``, else it must
    exist; the server is not contacted). ``url`` may hold a masked Redis password (``***``):
    it then connects without one (:func:`ehstune.credentials.connect_url`)."""
    path = journal_file(url)
    if path is not None:
        if path.is_dir():
            raise ConfigError("storage", f"{url!r}: {path} is a directory")
        if not path.parent.is_dir():
            raise ConfigError("storage", f"{url!r}: directory {path.parent} does not exist")
        if not create and not path.is_file():
            raise ConfigError(
                "storage", f"{path}: no such journal file (reading does not create one)"
            )
        if create:  # the output-path policy of SQLite files (ehstune.fileio.check_target)
            try:
                for f in (path, path.with_name(path.name + ".claim")):
                    check_target(f)  # appends (and the claim lock) would go through a link
            except FileWriteError as err:
                raise ConfigError("storage", str(err)) from None
        lock = JournalFileSymlinkLock(str(path), grace_period=FILE_LOCK_GRACE_S)
        return JournalFileBackend(str(path), lock_obj=lock)
    plain, prefix = _redis_parts(connect_url(url))
    with _no_experimental_warning():
        return JournalRedisBackend(plain, prefix=prefix)


@contextmanager
def _no_experimental_warning() -> Iterator[None]:
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
        yield


class HeartbeatJournalStorage(JournalStorage, BaseHeartbeat):
    """optuna's JournalStorage with optuna's heartbeat interface (see the module docstring)."""

    def __init__(
        self,
        backend: BaseJournalBackend,
        heartbeat_interval: int,
        grace_period: int,
        stale_callback: StaleCallback | None = None,
    ) -> None:
        super().__init__(backend)
        self._heartbeat_interval = heartbeat_interval
        self._grace_period = grace_period
        self._stale_callback = stale_callback

    def clock(self) -> float:
        """Now on the backend's clock [s since the epoch]: the Redis server's, or this host's."""
        if isinstance(self._backend, JournalRedisBackend):
            sec, usec = self._backend._redis.time()
            return float(sec) + float(usec) * 1e-6
        return time.time()

    def record_heartbeat(self, trial_id: int) -> None:
        """Store the heartbeat; a trial finished meanwhile (told, or failed elsewhere) is left."""
        try:
            self.set_trial_system_attr(trial_id, HEARTBEAT, self.clock())
        except optuna.exceptions.UpdateFinishedTrialError:
            pass

    def idle_s(self, trials: list[FrozenTrial]) -> dict[int, float]:
        """Seconds since the last heartbeat of each of ``trials`` that has one (trial id → s)."""
        now = self.clock()
        return {
            t._trial_id: max(0.0, now - float(t.system_attrs[HEARTBEAT]))
            for t in trials
            if HEARTBEAT in t.system_attrs
        }

    def _get_stale_trial_ids(self, study_id: int) -> list[int]:
        running = self.get_all_trials(study_id, deepcopy=False, states=(TrialState.RUNNING,))
        idle = self.idle_s(running)
        return [tid for tid, s in idle.items() if s > self._grace_period]

    def get_heartbeat_interval(self) -> int | None:
        return self._heartbeat_interval

    def get_heartbeat_stale_trial_callback(self) -> StaleCallback | None:
        return self._stale_callback


def open_journal(
    url: str,
    heartbeat_s: int,
    grace_s: int,
    stale_callback: StaleCallback | None = None,
    create: bool = True,
) -> HeartbeatJournalStorage:
    """A journal storage with heartbeats on ``url``; ``ConfigError`` naming ``storage`` (one
    line, the password hidden) when the file cannot be created or read or the server does not
    answer. Without ``create`` a journal file must exist (nothing is written on opening)."""
    import redis.exceptions

    try:
        backend = journal_backend(url, create)
        return HeartbeatJournalStorage(backend, heartbeat_s, grace_s, stale_callback)
    except ConfigError as err:
        raise ConfigError("storage", hide_secrets(err.message, url)) from None
    except (OSError, ValueError, redis.exceptions.RedisError) as err:
        msg = hide_secrets(" ".join(str(err).split())[:200] or type(err).__name__, url)
        raise ConfigError("storage", f"cannot open storage {redact_url(url)!r}: {msg}") from None


@contextmanager
def journal_claim_lock(storage: HeartbeatJournalStorage, name: str) -> Iterator[None]:
    """The claim lock of :func:`ehstune.tune.storage.claim_lock` on a journal storage: an
    ``flock`` on ``<log>.claim`` for a file (released by the kernel when its holder dies), a
    redis-py lock (``<prefix>:ehstune:claim:<name>``, expiring after
    :data:`REDIS_LOCK_TTL_S`) for Redis."""
    backend = storage._backend
    if isinstance(backend, JournalRedisBackend):
        import redis.exceptions

        lock = backend._redis.lock(
            f"{backend._prefix}:ehstune:claim:{name}", timeout=REDIS_LOCK_TTL_S
        )
        lock.acquire(blocking=True)
        try:
            yield
        finally:
            try:
                lock.release()
            except redis.exceptions.LockError:  # expired while held (a very slow ask)
                pass
        return
    path = f"{backend._file_path}.claim"  # type: ignore[attr-defined]
    with open(path, "a+b") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
