"""The ``ehstune`` command line: a registry of thin subcommands over the public API.

Each module in :data:`COMMANDS` defines ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``. Configuration errors print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from ..errors import EhstuneError, one_line

#: Subcommand name → module under ``ehstune.cli``.
COMMANDS: dict[str, str] = {
    "simulate": "simulate",
    "bench": "bench",
    "bounds": "bounds",
    "report": "report",
    "tune": "tune",
    "export": "export",
    "verify": "verify",
    "limit": "limit",
    "sensitivity": "sensitivity",
    "worst": "worst",
    "dashboard": "dashboard",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ehstune", description=__doc__.splitlines()[0])
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"ehstune {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, mod_name in COMMANDS.items():
        mod = importlib.import_module(f"{__name__}.{mod_name}")
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ehstune`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._run(args))
    except EhstuneError as err:
        print(f"ehstune {args.command}: error: {one_line(str(err))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ehstune {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
