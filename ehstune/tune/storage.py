"""Optuna storage for tuning studies: URLs, SQLite tuning, heartbeats for batches, claim lock."""

from __future__ import annotations

import fcntl
import hashlib
import threading
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import optuna
import sqlalchemy.exc
from optuna.storages import RDBStorage, RetryHeartbeatStaleTrialCallback

from ..errors import ConfigError, EhstuneError
from ..fileio import FileWriteError, check_target, ensure_dir
from .journal import HeartbeatJournalStorage, is_journal_url, journal_claim_lock, open_journal

if TYPE_CHECKING:
    from ..study import Study

HEARTBEAT_S = 2  # worker heartbeat interval [s]
GRACE_S = 10  # a RUNNING trial without a heartbeat for this long is failed and retried [s]
MAX_RETRY = 3

#: A tuning storage: an RDB, or a journal (file or Redis) with heartbeats (:mod:`.journal`).
Storage = RDBStorage | HeartbeatJournalStorage


class StorageError(EhstuneError):
    """The storage cannot be read or written (damaged database, full disk, lost server)."""


def storage_url(study: Study, storage: str | None, results_root: str | Path) -> str:
    """The storage URL: ``storage``, then the study file, then ``<results_root>/<name>/study.db``.

    Creates the results directory for the default SQLite file; raises ``ConfigError`` naming
    ``results_root`` when it cannot.
    """
    url = storage or study.study.storage
    if url:
        if not is_journal_url(url):
            _refuse_memory(url)
        return url
    path = Path(results_root) / study.name / "study.db"
    try:
        ensure_dir(path.parent)
    except FileWriteError as err:
        raise ConfigError("results_root", str(err)) from None
    for f in (path, path.with_name("study.db.lock")):  # SQLite would write through a link
        check_target(f)
    return f"sqlite:///{path}"


def _refuse_memory(url: str) -> None:
    """An in-memory SQLite database lives in one connection: the heartbeat thread, the workers
    and the results would each see another (empty) database, and nothing would survive."""
    from sqlalchemy.engine import make_url

    try:
        u = make_url(url)
    except sqlalchemy.exc.ArgumentError:
        return  # open_storage reports it
    if u.get_backend_name() == "sqlite" and (
        u.database in (None, "", ":memory:") or "mode=memory" in str(u.query)
    ):
        raise ConfigError(
            "storage", f"{url!r} is an in-memory database; use a file, e.g. sqlite:///study.db"
        )


def one_line(err: BaseException, limit: int = 200) -> str:
    """``err`` as one short line: the database's own message where optuna or SQLAlchemy
    wrapped it (their messages span several lines)."""
    inner: BaseException = err
    while isinstance(inner, optuna.exceptions.StorageInternalError) and inner.__cause__:
        inner = inner.__cause__
    orig = getattr(inner, "orig", None)  # the DB-API error inside SQLAlchemy's wrapper
    text = " ".join(str(orig if orig is not None else inner).split())
    return text[:limit] or inner.__class__.__name__


@contextmanager
def storage_errors(url: str) -> Iterator[None]:
    """Turn the database errors raised inside the block into one-line :class:`StorageError`."""
    import redis.exceptions

    try:
        yield
    except (
        sqlalchemy.exc.SQLAlchemyError,
        optuna.exceptions.StorageInternalError,
        redis.exceptions.RedisError,
    ) as err:
        raise StorageError(f"storage {url!r}: {one_line(err)}") from None


def open_storage(url: str) -> Storage:
    """An RDB or journal storage with heartbeats; stale trials are retried with the same
    parameters."""
    if is_journal_url(url):
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
            callback = RetryHeartbeatStaleTrialCallback(max_retry=MAX_RETRY)
        return open_journal(url, HEARTBEAT_S, GRACE_S, callback)
    _refuse_memory(url)
    kwargs: dict[str, Any] = {"pool_pre_ping": True}
    if url.startswith("sqlite"):
        kwargs["connect_args"] = {"timeout": 120}
    try:
        with _creation_lock(url), warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
            storage = RDBStorage(
                url,
                engine_kwargs=kwargs,
                heartbeat_interval=HEARTBEAT_S,
                grace_period=GRACE_S,
                heartbeat_stale_trial_callback=RetryHeartbeatStaleTrialCallback(
                    max_retry=MAX_RETRY
                ),
            )
    except Exception as err:  # sqlalchemy raises many kinds; report them as one line
        raise ConfigError("storage", f"cannot open storage {url!r}: {one_line(err)}") from None
    if url.startswith("sqlite"):
        with storage_errors(url):
            _fast_sqlite(storage)
    return storage


@contextmanager
def _creation_lock(url: str) -> Iterator[None]:
    """Serialise opening a SQLite storage between processes (the file lock of
    :func:`claim_lock`): optuna creates the schema of a new database on open, and two
    processes creating it at the same instant race (one fails with "table already exists").
    Server databases create their schema in a transaction and need no lock."""
    if not url.startswith("sqlite"):
        yield
        return
    from sqlalchemy.engine import make_url

    database = make_url(url).database
    if database in (None, "", ":memory:"):
        yield
        return
    with _sqlite_lock(database):
        yield


@contextmanager
def _sqlite_lock(database: str) -> Iterator[None]:
    """An exclusive ``flock`` on the lock file beside the SQLite file ``database``."""
    with open(f"{database}.lock", "a+b") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _fast_sqlite(storage: RDBStorage) -> None:
    """WAL journal with synchronous=NORMAL: a commit costs microseconds instead of an fsync.

    Committed trials still survive a killed process (the WAL is replayed on the next open);
    only an OS crash or power loss may drop the last commits.
    """
    from sqlalchemy import event

    def _pragmas(dbapi_conn: Any, _record: Any) -> None:
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.close()

    event.listen(storage.engine, "connect", _pragmas)
    storage.engine.dispose()


class BatchHeartbeat:
    """Record optuna heartbeats for a whole batch of RUNNING trials from a background thread.

    Optuna's ask-and-tell interface sends no heartbeats by itself; the kernel releases the GIL
    (``nogil=True``) so this thread keeps beating during a long batch.
    """

    def __init__(self, storage: Storage, trial_ids: list[int]) -> None:
        self._storage, self._ids = storage, trial_ids
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)

    def _beat(self) -> None:
        while True:
            for tid in self._ids:
                self._storage.record_heartbeat(tid)
            if self._stop.wait(HEARTBEAT_S):
                return

    def __enter__(self) -> BatchHeartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


@contextmanager
def claim_lock(storage: Storage, name: str) -> Iterator[None]:
    """A lock shared by every worker of one storage, held while trials are claimed.

    Counting the missing trials and asking for them must be atomic across workers, or two
    workers would both ask for the last ones and overshoot the target. PostgreSQL uses an
    advisory lock, MySQL/MariaDB ``GET_LOCK``, SQLite a file lock beside the database, a
    journal :func:`~ehstune.tune.journal.journal_claim_lock`.
    """
    from sqlalchemy import text

    if isinstance(storage, HeartbeatJournalStorage):
        with journal_claim_lock(storage, name):
            yield
        return

    engine = storage.engine
    dialect = engine.dialect.name
    key = int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "big", signed=True)
    if dialect == "postgresql":
        with engine.connect() as conn:
            conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": key})
            try:
                yield
            finally:
                conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": key})
    elif dialect in ("mysql", "mariadb"):
        with engine.connect() as conn:
            conn.execute(text("SELECT GET_LOCK(:n, 600)"), {"n": f"ehstune{key}"[:64]})
            try:
                yield
            finally:
                conn.execute(text("SELECT RELEASE_LOCK(:n)"), {"n": f"ehstune{key}"[:64]})
    elif dialect == "sqlite" and engine.url.database not in (None, "", ":memory:"):
        with _sqlite_lock(engine.url.database):
            yield
    else:  # a single in-memory database has a single worker
        yield
