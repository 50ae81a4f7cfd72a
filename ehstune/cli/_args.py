"""Argument types shared by several subcommands."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def seed_arg(text: str) -> int:
    """argparse type: a seed in [0, 2^32)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 0 <= v < 2**32:
        raise argparse.ArgumentTypeError("must be in [0, 2^32)")
    return v


#: Kinds of :class:`Output` arguments: a file written, a directory created or written into,
#: a root under which ``<name>/`` is created, an existing file rewritten, a results directory
#: whose own files are written, an optuna storage URL.
OUTPUT_KINDS = ("file", "dir", "root", "edit", "results", "storage")


class Output:
    """argparse type of an argument naming what the command writes (kind: :data:`OUTPUT_KINDS`).

    The value is the text given; the path is checked by :func:`checked` under the output-path
    policy of :mod:`ehstune.fileio` before the command does any work. The type marks the
    argument, so the adversarial suite finds every output of every command in the parser.
    """

    def __init__(self, kind: str) -> None:
        if kind not in OUTPUT_KINDS:
            raise ValueError(f"unknown output kind {kind!r}")
        self.kind = kind
        self.__name__ = f"{kind} path"

    def __call__(self, text: str) -> str:
        if not text.strip() or "\0" in text:
            raise argparse.ArgumentTypeError(f"not a usable path: {text!r}")
        return text

    def __repr__(self) -> str:
        return f"Output({self.kind!r})"


def checked(dest: str, check: Callable[[], T]) -> T:
    """``check()`` with a :class:`~ehstune.fileio.FileWriteError` turned into a ConfigError
    naming the argument ``dest`` (the CLI prints it as the flag)."""
    from ..errors import ConfigError
    from ..fileio import FileWriteError

    try:
        return check()
    except FileWriteError as err:
        raise ConfigError(dest, str(err)) from None
