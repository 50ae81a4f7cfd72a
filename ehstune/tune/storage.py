"""Optuna storage for tuning studies: URLs, opening (schema completed or repaired), SQLite
tuning, heartbeats for batches, the claim lock.

A URL's password never leaves this module in a message: every URL shown is
:func:`~ehstune.credentials.redact_url`'s, and a URL with a masked password connects without
one (the database client reads it from ``PGPASSWORD`` or ``~/.pgpass``).
"""

from __future__ import annotations

import hashlib
import threading
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import optuna
import sqlalchemy
import sqlalchemy.exc
from optuna.storages import RDBStorage, RetryHeartbeatStaleTrialCallback

from ..credentials import connect_url, hide_secrets, redact_url
from ..errors import ConfigError, EhstuneError, StorageError
from ..fileio import FileWriteError, check_target, ensure_dir
from .journal import HeartbeatJournalStorage, is_journal_url, journal_claim_lock, open_journal
from .schema import complete_schema, db_message, sqlite_database
from .sqlitelock import sqlite_lock

if TYPE_CHECKING:
    from ..study import Study

HEARTBEAT_S = 2  # worker heartbeat interval [s]
#: A RUNNING trial of an owner not known to be alive (another host) without a heartbeat for
#: this long is failed and retried [s]: 15 missed beats, a heartbeat thread starved for 30 s
#: (a live local owner's trials are never failed, a dead one's at once: :mod:`.stale`).
GRACE_S = 15 * HEARTBEAT_S
MAX_RETRY = 3
SQLITE_MAGIC = b"SQLite format 3\x00"

#: A tuning storage: an RDB, or a journal (file or Redis) with heartbeats (:mod:`.journal`).
Storage = RDBStorage | HeartbeatJournalStorage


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


def storage_file(url: str) -> Path | None:
    """The local file a storage URL writes (a SQLite database or a journal log), else None."""
    if is_journal_url(url):
        from .journal import journal_file

        return journal_file(url)
    db = sqlite_database(connect_url(url))
    return None if db is None else Path(db)


def _refuse_memory(url: str) -> None:
    """Refuse a URL that is not one (one line, password hidden) and an in-memory SQLite
    database: it lives in one connection, so the heartbeat thread, the workers and the
    results would each see another (empty) database, and nothing would survive."""
    from sqlalchemy.engine import make_url

    try:
        u = make_url(url)
    except (sqlalchemy.exc.ArgumentError, ValueError) as err:
        why = hide_secrets(" ".join(str(err).split())[:200], url)
        raise ConfigError("storage", f"{redact_url(url)!r} is not a database URL: {why}") from None
    if u.get_backend_name() == "sqlite" and (
        u.database in (None, "", ":memory:") or "mode=memory" in str(u.query)
    ):
        raise ConfigError(
            "storage",
            f"{redact_url(url)!r} is an in-memory database; use a file, e.g. sqlite:///study.db",
        )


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
        raise StorageError(f"storage {redact_url(url)!r}: {db_message(err, url)}") from None


def open_storage(url: str, *, create: bool = True) -> Storage:
    """An RDB or journal storage with heartbeats; stale trials are retried with the same
    parameters.

    With ``create`` (``tune``) a new SQLite file is made and a missing or half-made schema
    (a run killed while creating it) is completed in one transaction; without it (commands
    that only read) nothing is created: the database must exist and hold optuna's tables,
    and no lock file is made. ``url`` may hold a masked password (``***``): the database client
    then reads the real one (``PGPASSWORD``, ``~/.pgpass``). Raises ``ConfigError`` (key
    ``storage``, one line, password hidden) when the storage cannot be opened. Journal URLs
    (``journal:///FILE``, ``redis://``) open optuna's JournalStorage (:mod:`.journal`).
    """
    if is_journal_url(url):
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
            callback = RetryHeartbeatStaleTrialCallback(max_retry=MAX_RETRY)
        return open_journal(url, HEARTBEAT_S, GRACE_S, callback, create)
    _refuse_memory(url)
    shown, real = redact_url(url), connect_url(url)
    database = sqlite_database(real)
    if database is not None:
        _check_sqlite_file(Path(database), create)
    kwargs: dict[str, Any] = {}
    if database is not None:
        kwargs["connect_args"] = {"timeout": 120}
    try:
        with _creation_lock(database if create else None), warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
            complete_schema(real, create)
            storage = RDBStorage(
                real,
                engine_kwargs=kwargs,
                heartbeat_interval=HEARTBEAT_S,
                grace_period=GRACE_S,
                heartbeat_stale_trial_callback=RetryHeartbeatStaleTrialCallback(
                    max_retry=MAX_RETRY
                ),
                skip_table_creation=True,  # complete_schema made (or checked) every table
            )
            if database is None:
                _ping_idle_connections(storage.engine)
            elif create:
                _fast_sqlite(storage)  # under the lock: see _fast_sqlite
    except EhstuneError:
        raise  # already one line without the password (a lock held too long, a repair)
    except Exception as err:  # sqlalchemy raises many kinds; report them as one line
        raise ConfigError(
            "storage", f"cannot open storage {shown!r}: {db_message(err, url)}"
        ) from None
    return storage


def _check_sqlite_file(path: Path, create: bool) -> None:
    """Refuse a SQLite target that is a symbolic link (it or its folder), not a regular file,
    in a missing folder or not a SQLite database, before anything (the lock file, the
    database) is created. Without ``create`` the file must exist."""
    if not create:
        if not path.is_file():
            raise ConfigError(
                "storage", f"{path}: no such SQLite database (reading does not create one)"
            )
    else:
        try:
            for f in (path, path.with_name(path.name + ".lock")):
                check_target(f)  # SQLite (and the lock) would write through a link
        except FileWriteError as err:
            raise ConfigError("storage", str(err)) from None
        if not path.exists():
            return
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(SQLITE_MAGIC))
    except OSError as err:
        raise ConfigError("storage", f"{path}: cannot read: {err.strerror or err}") from None
    if head != SQLITE_MAGIC and (head or not create):
        raise ConfigError("storage", f"{path}: not a SQLite database")


@contextmanager
def _creation_lock(database: str | None) -> Iterator[None]:
    """Serialise opening a SQLite storage between processes (the file lock of
    :func:`claim_lock`): optuna creates the schema of a new database on open, and two
    processes creating it at the same instant race (one fails with "table already exists").
    Server databases create their schema in a transaction (and retry on a race)."""
    if database is None:
        yield
        return
    with sqlite_lock(database, "opening the storage"):
        yield


#: A pooled connection to a database server unused for this long is checked (a round trip)
#: before it is handed out again [s]; one in steady use is not.
IDLE_PING_S = 10.0


def _ping_idle_connections(engine: sqlalchemy.Engine) -> None:
    """Hand out no dead connection (a restarted server, a dropped idle connection): a pooled
    connection idle for over :data:`IDLE_PING_S` is pinged first and replaced if dead.

    ``pool_pre_ping`` pinged at every checkout, a round trip for each of the storage's
    transactions (about a third of those a tuning run sends); a tuning loop uses its
    connections every round, so they are pinged only after a pause."""
    from sqlalchemy import event

    def _checkin(_dbapi_conn: Any, record: Any) -> None:
        record.info["ehstune_idle_since"] = time.monotonic()

    def _checkout(dbapi_conn: Any, record: Any, _proxy: Any) -> None:
        since = record.info.get("ehstune_idle_since")
        if since is None or time.monotonic() - since <= IDLE_PING_S:
            return
        try:
            cur = dbapi_conn.cursor()
            try:
                cur.execute("SELECT 1")
            finally:
                cur.close()
        except Exception as err:  # the DB-API's own error: the pool reconnects
            raise sqlalchemy.exc.DisconnectionError(str(err)) from err

    event.listen(engine, "checkin", _checkin)
    event.listen(engine, "checkout", _checkout)


def _fast_sqlite(storage: RDBStorage) -> None:
    """WAL journal with synchronous=NORMAL: a commit costs microseconds instead of an fsync.

    Committed trials still survive a killed process (the WAL is replayed on the next open);
    only an OS crash or power loss may drop the last commits. Called under the creation lock,
    and the file is switched to WAL here, once: the mode is stored in the file, and two
    processes switching a new file at once fail at once with "database is locked" (SQLite's
    busy timeout does not cover that lock upgrade; 8 of 200 rounds of four processes).
    """
    from sqlalchemy import event

    def _pragmas(dbapi_conn: Any, _record: Any) -> None:
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.close()

    event.listen(storage.engine, "connect", _pragmas)
    storage.engine.dispose()
    with storage.engine.connect():
        pass  # the first connection switches the file to WAL, inside the lock


class BatchHeartbeat:
    """Record optuna heartbeats for a whole batch of RUNNING trials from a background thread,
    from their claim (which writes the first heartbeat) until their results are stored.

    Optuna's ask-and-tell interface sends no heartbeats by itself; the kernel releases the GIL
    (``nogil=True``) so this thread keeps beating during a long batch.
    """

    def __init__(self, storage: Storage, trial_ids: list[int]) -> None:
        self._storage, self._ids = storage, trial_ids
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)

    def _beat(self) -> None:
        from .batchwrite import beat

        # the claim wrote the first heartbeat: the next one is due an interval later
        while not self._stop.wait(HEARTBEAT_S):
            beat(self._storage, self._ids)  # one transaction for the whole batch

    def __enter__(self) -> BatchHeartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def lock_key(name: str) -> int:
    """The 64-bit key of the claim lock of study ``name`` (a PostgreSQL advisory lock)."""
    return int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "big", signed=True)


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
    key = lock_key(name)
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
        with sqlite_lock(engine.url.database, "claiming trials"):
            yield
    else:  # a single in-memory database has a single worker
        yield
