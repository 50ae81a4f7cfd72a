"""Argument types shared by several subcommands."""

from __future__ import annotations

import argparse


def seed_arg(text: str) -> int:
    """argparse type: a seed in [0, 2^32)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 0 <= v < 2**32:
        raise argparse.ArgumentTypeError("must be in [0, 2^32)")
    return v
