"""Optuna's schema in a database: what is missing, and completing it in one transaction.

SQLite's Python driver runs each CREATE outside any transaction, so a process killed while
optuna created its tables left a half-made schema: some tables missing, or a table without
its unique index (the study names). :func:`complete_schema` creates what is missing, with
SQLite under ``BEGIN IMMEDIATE`` so that a kill leaves all or nothing; stored trials are never
touched. Database messages are shown as one line with the URL's password masked.
"""

from __future__ import annotations

import time
from typing import Any

import optuna
import sqlalchemy
import sqlalchemy.exc

from ..credentials import hide_secrets, is_redacted, redact_url
from ..errors import ConfigError, StorageError


def error_line(err: BaseException, limit: int = 200) -> str:
    """``err`` as one short line: the database's own message where optuna or SQLAlchemy
    wrapped it (their messages span several lines)."""
    inner: BaseException = err
    while isinstance(inner, optuna.exceptions.StorageInternalError) and inner.__cause__:
        inner = inner.__cause__
    orig = getattr(inner, "orig", None)  # the DB-API error inside SQLAlchemy's wrapper
    text = " ".join(str(orig if orig is not None else inner).split())
    return text[:limit] or inner.__class__.__name__


def db_message(err: BaseException, url: str) -> str:
    """:func:`error_line` of ``err`` with the passwords of ``url`` masked, and where the
    password was masked in ``url`` itself, where the real one is read from."""
    text = hide_secrets(error_line(err), url)
    if is_redacted(url):
        text += (
            " (the URL's password is not stored: it is read from PGPASSWORD or ~/.pgpass, "
            "or give the URL with its password)"
        )
    return text


def sqlite_database(url: str) -> str | None:
    """The file of a SQLite URL (None for a server database or an unparsable URL)."""
    from sqlalchemy.engine import make_url

    try:
        u = make_url(url)
    except (sqlalchemy.exc.ArgumentError, ValueError):
        return None
    if u.get_backend_name() != "sqlite" or u.database in (None, "", ":memory:"):
        return None
    return str(u.database)


def missing_schema(conn: sqlalchemy.Connection) -> tuple[list[str], list[str]]:
    """Optuna's tables and indexes that the database lacks: (tables, indexes)."""
    from optuna.storages._rdb import models

    insp = sqlalchemy.inspect(conn)
    have = set(insp.get_table_names())
    ours = [t for t in models.BaseModel.metadata.sorted_tables if t.name in have]
    # every table's indexes in one catalogue query (a server database), not one per table
    found = insp.get_multi_indexes(filter_names=[t.name for t in ours]) if ours else {}
    names = {key[1]: {ix["name"] for ix in ixs} for key, ixs in found.items()}
    tables, indexes = [], []
    for table in models.BaseModel.metadata.sorted_tables:
        if table.name not in have:
            tables.append(table.name)
            continue
        present = names.get(table.name, set())
        indexes += [str(ix.name) for ix in table.indexes if ix.name not in present]
    return tables, indexes


def _schema_engine(url: str) -> sqlalchemy.Engine:
    """A one-connection engine whose transactions include DDL: SQLite's Python driver runs a
    CREATE outside any transaction, so a kill between two of them left a half-made schema
    (a table without its unique index, some tables missing)."""
    from sqlalchemy import event
    from sqlalchemy.pool import NullPool

    if sqlite_database(url) is None:
        return sqlalchemy.create_engine(url, poolclass=NullPool)  # transactional DDL or none
    engine = sqlalchemy.create_engine(url, poolclass=NullPool, connect_args={"timeout": 120})

    @event.listens_for(engine, "connect")
    def _autocommit(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None  # the driver issues no BEGIN of its own

    @event.listens_for(engine, "begin")
    def _begin(conn: sqlalchemy.Connection) -> None:
        conn.exec_driver_sql("BEGIN IMMEDIATE")  # the write lock before the schema is read

    return engine


def complete_schema(url: str, create: bool) -> None:
    """Create optuna's missing tables and indexes, all in one transaction (nothing when the
    schema is complete; stored trials are never touched). Without ``create`` a missing table
    is an error. An index that cannot be added (duplicate rows left by a half-made schema)
    raises :class:`StorageError` saying what to do."""
    from optuna.storages._rdb import models

    engine = _schema_engine(url)
    try:
        with engine.connect() as conn:
            tables, indexes = missing_schema(conn)
        if not tables and not indexes:
            return
        if not create:
            what = ", ".join(tables or indexes)
            raise ConfigError(
                "storage",
                f"{redact_url(url)}: not a complete optuna storage (missing {what}); "
                "`ehstune tune` on it completes the schema",
            )
        for attempt in range(3):  # a server database: another process may be creating it
            try:
                with engine.begin() as conn:
                    tables, indexes = missing_schema(conn)
                    models.BaseModel.metadata.create_all(conn)
                    for table in models.BaseModel.metadata.sorted_tables:
                        for index in table.indexes:
                            if index.name in indexes:
                                index.create(conn)
                return
            except sqlalchemy.exc.IntegrityError as err:
                if indexes:
                    raise _repair_error(url, indexes, err) from None
                if attempt == 2:
                    raise
            except (sqlalchemy.exc.OperationalError, sqlalchemy.exc.ProgrammingError):
                if attempt == 2:
                    raise
            time.sleep(0.2 * (attempt + 1))
    finally:
        engine.dispose()


def _repair_error(url: str, indexes: list[str], err: BaseException) -> StorageError:
    return StorageError(
        f"storage {redact_url(url)!r}: its schema was left half-made (a run was killed while "
        f"creating it) and index {', '.join(indexes)} cannot be added: {db_message(err, url)}. "
        "Nothing was changed and no trial is lost: back the database up, delete the duplicate "
        "rows the message names (or copy the studies to a new storage with "
        "optuna.copy_study), then run again"
    )
