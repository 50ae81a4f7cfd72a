"""optuna-dashboard on a tuning study's storage, and what the dashboard needs from our trials.

optuna-dashboard (0.21) shows objective names from ``study.set_metric_names`` and judges a
trial feasible from the *list* stored under the trial system attribute ``constraints`` (the key
of optuna's ``constraints_func``). ``Trial.set_constraint`` stores one ``constraints:<name>``
key per constraint instead, which the dashboard does not read, so :func:`record_constraints`
stores both. optuna merges the two forms in ``FrozenTrial.constraints``: every value appears
twice (as ``"0"``, ``"1"``, … and by name), feasibility is unchanged and the summed violation
that NSGA-II and TPE rank infeasible trials by is doubled, which keeps their order.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping
from pathlib import Path
from socketserver import BaseServer
from typing import Any
from wsgiref.simple_server import WSGIRequestHandler, make_server

from optuna.trial import Trial

from ..credentials import redact_url
from ..errors import ConfigError, EhstuneError
from .resultsfiles import STUDY_FILE, ResultsError, read_study_meta
from .schema import db_message
from .storage import open_storage

#: The trial system attribute optuna-dashboard reads constraints from (optuna's
#: ``_CONSTRAINTS_KEY``, the list written by samplers that take a ``constraints_func``).
DASHBOARD_CONSTRAINTS_KEY = "constraints"


class DashboardError(EhstuneError):
    """The dashboard cannot be started (extra missing, no storage, port taken)."""


def record_constraints(trial: Trial, constraints: Mapping[str, float]) -> None:
    """Store ``constraints`` (name → value, ≤ 0 feasible) by name and as the dashboard's list."""
    for name, value in constraints.items():
        trial.set_constraint(name, value)
    values = [float(v) for v in constraints.values()]
    trial.storage.set_trial_system_attr(trial._trial_id, DASHBOARD_CONSTRAINTS_KEY, values)


def dashboard_storage(results: str | Path | None = None, storage: str | None = None) -> str:
    """The storage URL to serve: ``storage`` if given, else ``RESULTS_DIR/study.db`` if it
    exists, else the URL that ``RESULTS_DIR/study.json`` records (an SQLite file must exist)."""
    if storage:
        return storage
    if results is None:
        raise ConfigError("RESULTS_DIR", "give a results directory or --storage URL")
    p = Path(results)
    if not p.is_dir():
        raise ConfigError("RESULTS_DIR", f"{p} is not a directory")
    if (p / "study.db").is_file():
        return f"sqlite:///{(p / 'study.db').resolve()}"
    try:
        url = read_study_meta(p / STUDY_FILE).get("storage")
    except ResultsError:
        url = None
    if not isinstance(url, str) or not url:
        raise DashboardError(f"{p}: no study.db and no storage URL in study.json; use --storage")
    if url.startswith("sqlite:///"):
        db = Path(url.removeprefix("sqlite:///"))
        if not db.is_file():
            raise DashboardError(
                f"{p}: the study's storage {redact_url(url)} is not here (the database is not "
                "committed: re-run `ehstune tune`, or pass --storage)"
            )
        return f"sqlite:///{db.resolve()}"
    return url  # its password is masked: the client reads it from PGPASSWORD or ~/.pgpass


class _QuietHandler(WSGIRequestHandler):
    """No line per request: the dashboard polls the API every few seconds. A client silent
    for ``timeout`` seconds is dropped (one request at a time: it would hold up the rest)."""

    timeout = 30

    def log_message(self, format: str, *args: Any) -> None:
        pass


def serve_dashboard(
    url: str,
    host: str = "127.0.0.1",
    port: int = 8080,
    ready: Callable[[str], None] | None = None,
) -> None:
    """Serve optuna-dashboard on the storage ``url`` until interrupted (blocks).

    ``port`` 0 picks a free port; ``ready`` is called with the address once it listens.
    Needs the ``dashboard`` extra (``pip install 'ehstune[dashboard]'``).
    """
    try:
        import optuna_dashboard
    except ImportError:
        raise DashboardError(
            "optuna-dashboard is not installed: pip install 'ehstune[dashboard]'"
        ) from None
    if not 0 <= port < 65536:
        raise ConfigError("--port", f"must be in [0, 65535], got {port}")
    logging.getLogger("optuna").setLevel(logging.WARNING)
    storage = open_storage(url, create=False)  # reading creates no database, lock or table
    try:
        app = optuna_dashboard.wsgi(storage)
    except Exception as err:  # sqlalchemy and optuna raise many kinds; one line for all
        msg = db_message(err, url)
        raise ConfigError("--storage", f"cannot open storage {redact_url(url)!r}: {msg}") from None
    try:
        server = make_server(host, port, app, handler_class=_QuietHandler)
    except OSError as err:
        raise DashboardError(f"cannot listen on {host}:{port}: {err.strerror}") from None
    with server:
        if ready is not None:
            ready(f"http://{host}:{server.server_port}/")
        _serve_until_stopped(server)


def _serve_until_stopped(server: BaseServer, poll_s: float = 0.2) -> None:
    """Serve ``server`` in a daemon thread while the calling (main) thread waits.

    wsgiref handles a request under a bare ``except`` that logs whatever it catches, a
    ``KeyboardInterrupt`` included, and goes on serving: a Ctrl-C landing during one of the
    dashboard's API polls would be swallowed. Signals are delivered to the main thread, which
    here only waits, so SIGINT (``KeyboardInterrupt``) and SIGTERM (``Interrupted``) raise
    here; the server is then shut down (at most ``2 s`` waited for) and the error propagates.
    """
    thread = threading.Thread(
        target=server.serve_forever, kwargs={"poll_interval": poll_s}, daemon=True
    )
    thread.start()
    try:
        while thread.is_alive():
            thread.join(poll_s)
        raise DashboardError("the dashboard's server stopped unexpectedly")
    finally:
        stopper = threading.Thread(target=server.shutdown, daemon=True)
        stopper.start()
        stopper.join(2.0)
