"""``ehstune dashboard``: optuna-dashboard on a tuning study's storage (extra ``dashboard``)."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "results", nargs="?", metavar="RESULTS_DIR", help="results directory of `ehstune tune`"
    )
    p.add_argument(
        "--storage",
        help="optuna storage URL: RDB, journal:///FILE or redis://... (not RESULTS_DIR)",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; 0 = any free one)")


def run(args: argparse.Namespace) -> int:
    from ..credentials import redact_url
    from ..tune.dashboard import dashboard_storage, serve_dashboard

    url = dashboard_storage(args.results, args.storage)

    def ready(address: str) -> None:
        print(
            f"optuna-dashboard on {address} (storage {redact_url(url)}); Ctrl-C stops it",
            flush=True,
        )

    serve_dashboard(url, args.host, args.port, ready)
    return 0
