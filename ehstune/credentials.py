"""Database URLs without their password: what files, reports, logs and messages show.

A storage URL may carry a password (``postgresql://user:PASSWORD@host/db`` or a
``?password=`` query parameter). Everything ehstune writes or prints shows it as ``***``
(:func:`redact_url`, :func:`hide_secrets`). A URL whose password is ``***`` connects without
one (:func:`connect_url`), so the database client takes it from where it usually does
(PostgreSQL/libpq: ``PGPASSWORD``, ``PGPASSFILE`` or ``~/.pgpass``): a redacted URL read back
from ``study.json`` still opens the storage.
"""

from __future__ import annotations

import re
from urllib.parse import quote, quote_plus

#: What a hidden password is shown as (SQLAlchemy's ``hide_password`` mark).
MASK = "***"
#: Query parameters that carry a password (libpq, MySQL drivers).
_SECRET_QUERY = frozenset({"password", "passwd", "pwd", "sslpassword"})
#: ``scheme://user:password@``: the fallback for text that is not a parseable URL.
_USERINFO = re.compile(r"(?P<head>[A-Za-z][A-Za-z0-9+.\-]*://[^:/@\s]*:)(?P<pw>[^@\s]*)@")
_QUERY_SECRET = re.compile(r"(?P<head>[?&](?:password|passwd|pwd|sslpassword)=)(?P<pw>[^&\s'\"]*)")


def _parse(url: str) -> object | None:
    """SQLAlchemy's URL object for ``url``, or None if it is not one."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:
        return make_url(url)
    except (ArgumentError, ValueError, TypeError):
        return None


def _secrets(url: str) -> list[str]:
    """The passwords in ``url`` (userinfo and query), in every spelling a message may use."""
    from sqlalchemy.engine import URL

    found: list[str] = []
    u = _parse(url)
    if isinstance(u, URL):
        if u.password:
            found.append(str(u.password))
        for k, v in u.query.items():
            if k.lower() in _SECRET_QUERY:
                found += [v] if isinstance(v, str) else list(v)
    for m in (*_USERINFO.finditer(url), *_QUERY_SECRET.finditer(url)):
        found.append(m.group("pw"))
    out: list[str] = []
    for s in found:
        if s and s != MASK:
            out += [s, quote(s, safe=""), quote_plus(s)]
    return sorted(set(out), key=len, reverse=True)


def redact_url(url: str) -> str:
    """``url`` with its password (userinfo or query) shown as ``***``; other URLs unchanged."""
    from sqlalchemy.engine import URL

    if not _secrets(url):
        return url
    u = _parse(url)
    if isinstance(u, URL):
        query = {k: (MASK if k.lower() in _SECRET_QUERY else v) for k, v in u.query.items()}
        return u.set(query=query).render_as_string(hide_password=True).replace("%2A", "*")
    return hide_secrets(url, url)


def hide_secrets(text: str, url: str) -> str:
    """``text`` (a message that may quote ``url``) with every password of ``url`` masked."""
    for s in _secrets(url):
        text = text.replace(s, MASK)
    text = _USERINFO.sub(lambda m: f"{m.group('head')}{MASK}@", text)
    return _QUERY_SECRET.sub(lambda m: f"{m.group('head')}{MASK}", text)


def is_redacted(url: str) -> bool:
    """Whether ``url`` holds a masked password (its real one must come from elsewhere)."""
    from sqlalchemy.engine import URL

    u = _parse(url)
    if not isinstance(u, URL):
        return False
    return u.password == MASK or any(
        k.lower() in _SECRET_QUERY and v == MASK for k, v in u.query.items()
    )


def connect_url(url: str) -> str:
    """The URL to connect with: a masked password (``***``) is dropped, so that the client
    reads the real one from its environment or files; any other URL is returned as given."""
    from sqlalchemy.engine import URL

    if not is_redacted(url):
        return url
    u = _parse(url)
    assert isinstance(u, URL)
    query = {k: v for k, v in u.query.items() if not (k.lower() in _SECRET_QUERY and v == MASK)}
    u = u.set(query=query)
    if u.password == MASK:
        u = u._replace(password=None)  # URL.set(password=None) keeps the password
    return u.render_as_string(hide_password=False)
