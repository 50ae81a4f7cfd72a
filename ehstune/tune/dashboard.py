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

import json
import logging
import signal
import threading
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

import optuna
from optuna.trial import Trial

from ..errors import ConfigError, EhstuneError, Interrupted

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


def describe_study(s: optuna.Study, objectives: Sequence[str], constraints: Sequence[str]) -> None:
    """Name the objectives (``set_metric_names``) and record the order of the constraint list."""
    if s.metric_names != list(objectives):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            s.set_metric_names(list(objectives))
    if s.user_attrs.get("constraint_names") != list(constraints):
        s.set_user_attr("constraint_names", list(constraints))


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
        url = json.loads((p / "study.json").read_text(encoding="utf-8")).get("storage")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        url = None
    if not isinstance(url, str) or not url:
        raise DashboardError(f"{p}: no study.db and no storage URL in study.json; use --storage")
    if url.startswith("sqlite:///"):
        db = Path(url.removeprefix("sqlite:///"))
        if not db.is_file():
            raise DashboardError(
                f"{p}: the study's storage {url} is not here (the database is not committed: "
                "re-run `ehstune tune`, or pass --storage)"
            )
        return f"sqlite:///{db.resolve()}"
    return url


class _Server(WSGIServer):
    """A WSGI server that stops on SIGINT/SIGTERM between requests: wsgiref's handler swallows
    any exception raised while it serves a request (the signal would be lost and the server
    keep running), so the signal only records :attr:`stop`, raised at the next loop pass."""

    stop: Interrupted | None = None

    def service_actions(self) -> None:
        if self.stop is not None:
            raise self.stop


@contextmanager
def _stop_on_signals(server: _Server) -> Iterator[None]:
    """SIGINT/SIGTERM set ``server.stop`` while the block runs (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _record(signum: int, _frame: object) -> None:
        server.stop = Interrupted(signum, f"interrupted by {signal.Signals(signum).name}")

    old = {sig: signal.signal(sig, _record) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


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
    from .journal import is_journal_url, journal_backend, journal_file

    log = journal_file(url) if is_journal_url(url) else None
    if log is not None and not log.is_file():  # the file backend would create an empty one
        raise DashboardError(f"no journal file {log} (storage {url})")
    try:
        # optuna-dashboard does not parse journal:/// URLs nor ?prefix=: give it the storage
        target = (
            optuna.storages.JournalStorage(journal_backend(url)) if is_journal_url(url) else url
        )
        app = optuna_dashboard.wsgi(target)
    except Exception as err:  # sqlalchemy and optuna raise many kinds; one line for all
        msg = " ".join(str(err).split())[:200]
        raise ConfigError("--storage", f"cannot open storage {url!r}: {msg}") from None
    try:
        server = make_server(host, port, app, server_class=_Server, handler_class=_QuietHandler)
    except OSError as err:
        raise DashboardError(f"cannot listen on {host}:{port}: {err.strerror}") from None
    with server, _stop_on_signals(server):
        if ready is not None:
            ready(f"http://{host}:{server.server_port}/")
        server.serve_forever(poll_interval=0.2)
