"""Argument types shared by several subcommands."""

from __future__ import annotations

import argparse
from collections.abc import Iterator, Mapping
from contextlib import contextmanager

from ..errors import ConfigError


def seed_arg(text: str) -> int:
    """argparse type: a seed in [0, 2^32)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 0 <= v < 2**32:
        raise argparse.ArgumentTypeError("must be in [0, 2^32)")
    return v


def flag_error(err: ConfigError, flags: Mapping[str, str]) -> ConfigError:
    """``err`` with a library parameter name (``t_end``) replaced by its flag (``--t-end``);
    errors of other keys (a study file's) are returned unchanged."""
    if err.key in flags:
        return ConfigError(flags[err.key], err.message, err.source)
    return err


@contextmanager
def flags_for(params: Mapping[str, str]) -> Iterator[None]:
    """Re-raise a library ConfigError about parameter ``p`` as one about flag ``params[p]``."""
    try:
        yield
    except ConfigError as err:
        raise flag_error(err, params) from None
