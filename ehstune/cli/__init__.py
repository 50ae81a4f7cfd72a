"""The ``ehstune`` command line: a registry of thin subcommands over the public API.

Each module in :data:`COMMANDS` defines ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``, and optionally ``FLAG_NAMES`` (library parameter → flag, where the two
differ). Library errors name parameters (``ConfigError("workers", ...)``); the CLI names the
flag instead (``--workers``): a parameter that is an argument's ``dest`` maps to its flag, the
others through ``FLAG_NAMES``. Errors print one line and exit with status 2; SIGINT/SIGTERM
exit with 130/143.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
from collections.abc import Sequence
from types import FrameType

from ..errors import ConfigError, EhstuneError, Interrupted, one_line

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
        p.set_defaults(_run=mod.run, _flags=flag_names(p, getattr(mod, "FLAG_NAMES", {})))
    return parser


def flag_names(p: argparse.ArgumentParser, extra: dict[str, str]) -> dict[str, str]:
    """Library parameter name → the flag of ``p`` that sets it (options only)."""
    out = {a.dest: a.option_strings[-1] for a in p._actions if a.option_strings}
    return {**out, **extra}


def _render(err: EhstuneError, flags: dict[str, str]) -> str:
    """The message of ``err`` with a parameter name replaced by its flag."""
    if not isinstance(err, ConfigError) or err.source or not err.key:
        return str(err)
    head, sep, rest = err.key.partition(" ")
    if head not in flags:
        return str(err)
    return str(ConfigError(flags[head] + sep + rest, err.message))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ehstune`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    old = signal.signal(signal.SIGTERM, _terminate)  # a command may install its own meanwhile
    try:
        return int(args._run(args))
    except Interrupted as err:
        print(f"ehstune {args.command}: {err}", file=sys.stderr)
        return err.exit_status
    except EhstuneError as err:
        print(
            f"ehstune {args.command}: error: {one_line(_render(err, args._flags))}", file=sys.stderr
        )
        return 2
    except KeyboardInterrupt:
        print(f"ehstune {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, old)


def _terminate(signum: int, _frame: FrameType | None) -> None:
    """SIGTERM outside a command's own handling: stop like Ctrl-C (exit 143, no traceback)."""
    raise Interrupted(signum, "interrupted by SIGTERM")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
