"""Error types shared by the whole package."""

from __future__ import annotations

import re

#: Characters that end a line for ``str.splitlines`` (and other C0/C1 controls): a key, file
#: name or value quoted in a message must not split the message's one line.
_BREAKS = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029]")


def one_line(text: str) -> str:
    """``text`` with every control or line-break character written as an escape (``\\n``)."""
    return _BREAKS.sub(lambda m: m.group(0).encode("unicode_escape").decode("ascii"), text)


class EhstuneError(Exception):
    """Base class of every error ehstune raises on purpose."""


class ConfigError(EhstuneError):
    """A configuration value is missing, mistyped or out of range.

    ``key`` is the dotted key path (``simulation.sample_time``); ``source`` the file, if any.
    The CLI prints ``str(err)`` as one line and exits with status 2.
    """

    def __init__(self, key: str, message: str, source: str | None = None) -> None:
        self.key = key
        self.message = message
        self.source = source
        super().__init__(self._render())

    def _render(self) -> str:
        where = f"{self.source}: " if self.source else ""
        key = f"{self.key}: " if self.key else ""
        return one_line(f"{where}{key}{self.message}")

    def with_source(self, source: str) -> ConfigError:
        """Return a copy that names the file the value came from."""
        return ConfigError(self.key, self.message, source)


class StorageError(EhstuneError):
    """The storage cannot be read or written (damaged database, full disk, lost server, a
    lock held too long, a schema that cannot be repaired)."""


class InputFileError(ConfigError):
    """An input file is unreadable, too large, not UTF-8, too deeply nested, holds an integer
    that does not fit 64 bits, a non-finite number, or is not valid JSON/TOML."""


class Interrupted(EhstuneError):
    """A run stopped on SIGINT or SIGTERM after saving what it had (see ``signum``).

    The CLI prints ``str(err)`` as one line and exits with ``128 + signum`` (130, 143).
    """

    def __init__(self, signum: int, message: str) -> None:
        self.signum = signum
        self.exit_status = 128 + signum
        super().__init__(message)
