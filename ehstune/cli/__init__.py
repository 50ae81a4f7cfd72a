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
import io
import os
import signal
import sys
import threading
from collections.abc import Sequence
from types import FrameType
from typing import Any

from ..errors import ConfigError, EhstuneError, Interrupted, one_line

DESCRIPTION = (
    "Gain tuning and optimisation workbench for robust sliding-mode control of "
    "electro-hydraulic servo actuators (docs/ has the manual)."
)

#: Subcommand name → (module under ``ehstune.cli``, one-line help). The help lives here so
#: that ``ehstune --help`` imports no command module (and so none of the heavy libraries).
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": (
        "simulate",
        "simulate one controller and gain set over a study's scenarios",
    ),
    "bench": (
        "bench",
        "measure the batch kernel's throughput (scenario-steps per second)",
    ),
    "bounds": (
        "bounds",
        "perturbation bounds of a study and the stability checks of gains",
    ),
    "report": (
        "report",
        "write the report of a tuning study: a decision, then Pareto fronts and statistics",
    ),
    "tune": (
        "tune",
        "run or resume a tuning study; --trials is the total target per controller",
    ),
    "decide": (
        "decide",
        "decide what to deploy: every front point re-simulated on a validation set",
    ),
    "export": (
        "export",
        "export tuned gains: gains.json (SHA-256 sealed) and C99 controller code",
    ),
    "verify": (
        "verify",
        "verify an export: checksum, C build, C and Python runtime against the simulator",
    ),
    "limit": (
        "limit",
        "lower bound on the RMS error of any controller for one scenario (CasADi/IPOPT)",
    ),
    "sensitivity": (
        "sensitivity",
        "Sobol sensitivity of the objectives to the uncertainty factors, for the recommended gains",
    ),
    "worst": (
        "worst",
        "search the uncertainty box for the worst scenario of the recommended gains",
    ),
    "identify": (
        "identify",
        "estimate the plant from rig logs, with 95 %% intervals, into a study to tune on",
    ),
    "excite": (
        "excite",
        "write an excitation experiment (reference and command dither) for a rig to log",
    ),
    "dashboard": (
        "dashboard",
        "serve optuna-dashboard on a study's storage (RESULTS_DIR or --storage URL)",
    ),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every subcommand; with ``command``, only that one's arguments are added
    (its module is the only one imported), the others are listed by name and help."""
    parser = argparse.ArgumentParser(prog="ehstune", description=DESCRIPTION)
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"ehstune {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (mod_name, text) in COMMANDS.items():
        p = sub.add_parser(name, help=text, description=text)
        if command is not None and name != command:
            continue
        mod = importlib.import_module(f"{__name__}.{mod_name}")
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run, _flags=flag_names(p, getattr(mod, "FLAG_NAMES", {})))
    return parser


def _command_of(argv: Sequence[str]) -> str:
    """The subcommand named in ``argv`` ("" when there is none: top-level help or usage)."""
    for a in argv:
        if not a.startswith("-"):
            return a if a in COMMANDS else ""
    return ""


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


def _silence_stdout() -> None:
    """Point stdout at /dev/null so that the interpreter's last flush cannot fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError, io.UnsupportedOperation):
        pass


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ehstune`` console script; returns the exit status.

    Parsing and the command run inside one ``try``. When the command starts, SIGINT raises
    ``KeyboardInterrupt`` and SIGTERM :class:`Interrupted` (before, the handlers of
    :mod:`ehstune.entry` exit at once); either ends the command with one line and 130/143.
    The previous handlers are restored on return.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    command = _command_of(argv)
    who = f"ehstune {command}" if command else "ehstune"
    flags: dict[str, str] = {}
    old: dict[signal.Signals, Any] = {}
    try:
        args = build_parser(command).parse_args(argv)
        who, flags = f"ehstune {args.command}", args._flags
        _raising_handlers(old)
        return int(args._run(args))
    except Interrupted as err:
        print(f"{who}: {err}", file=sys.stderr)
        return err.exit_status
    except EhstuneError as err:
        print(f"{who}: error: {one_line(_render(err, flags))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{who}: interrupted by SIGINT", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader left (`ehstune ... | head`): stop quietly, as cat does
        _silence_stdout()
        return 141  # 128 + SIGPIPE
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _raising_handlers(old: dict[signal.Signals, Any]) -> None:
    """Install the handlers of a running command (SIGINT: ``KeyboardInterrupt``, SIGTERM:
    :func:`_terminate`), first recording the previous ones in ``old``. A command may install
    its own meanwhile (tune: ``StopSignals``). Nothing is changed off the main thread."""
    if threading.current_thread() is not threading.main_thread():
        return
    for s in (signal.SIGINT, signal.SIGTERM):
        old[s] = signal.getsignal(s)
    signal.signal(signal.SIGTERM, _terminate)
    signal.signal(signal.SIGINT, signal.default_int_handler)


def _terminate(signum: int, _frame: FrameType | None) -> None:
    """SIGTERM outside a command's own handling: stop like Ctrl-C (exit 143, no traceback)."""
    raise Interrupted(signum, "interrupted by SIGTERM")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
