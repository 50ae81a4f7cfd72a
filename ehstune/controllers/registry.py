"""The controller registry: name → :class:`~ehstune.controllers.base.ControllerSpec`.

:class:`Registry` keeps specs in registration order (that order is stable: it is the order of
``names()``, of the CLI choices and of the default ``[study].controllers``). The package has
one default instance, :data:`REGISTRY`, filled by ``ehstune/controllers/__init__.py`` with the
built-in controllers. It is the package's one piece of mutable module state: it changes only
through :meth:`Registry.register` / :meth:`Registry.unregister`, and :meth:`Registry.registered`
scopes a registration to a ``with`` block (for tests and plug-ins).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager

from .base import ControllerSpec

_NAME = re.compile(r"^[a-z][a-z0-9_]{0,31}$")
#: Names no controller may take: ``[search.governor]`` holds the reference governor's ranges.
RESERVED = frozenset({"governor"})


class UnknownController(KeyError):
    """A controller name that is not registered."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "unknown controller"


class Registry:
    """An ordered, explicitly mutable mapping of controller names to specs."""

    def __init__(self) -> None:
        self._specs: dict[str, ControllerSpec] = {}

    def register(self, spec: ControllerSpec) -> ControllerSpec:
        """Add ``spec``; ValueError if its name is taken or not a lower-case identifier."""
        if not _NAME.match(spec.name):
            raise ValueError(f"controller name {spec.name!r} must match {_NAME.pattern}")
        if spec.name in self._specs:
            raise ValueError(f"controller {spec.name!r} is already registered")
        if spec.name in RESERVED:
            raise ValueError(f"controller name {spec.name!r} is reserved ([search.{spec.name}])")
        self._specs[spec.name] = spec
        return spec

    def unregister(self, name: str) -> None:
        """Remove ``name`` (UnknownController if absent)."""
        self.get(name)
        del self._specs[name]

    @contextmanager
    def registered(self, spec: ControllerSpec) -> Iterator[ControllerSpec]:
        """Register ``spec`` for the duration of a ``with`` block."""
        self.register(spec)
        try:
            yield spec
        finally:
            self._specs.pop(spec.name, None)

    def get(self, name: str) -> ControllerSpec:
        """The spec of ``name``; :class:`UnknownController` names the registered ones."""
        try:
            return self._specs[name]
        except (KeyError, TypeError):
            raise UnknownController(
                f"unknown controller {name!r} (registered: {', '.join(self._specs)})"
            ) from None

    def names(self) -> tuple[str, ...]:
        """Registered names in registration order."""
        return tuple(self._specs)

    def specs(self) -> tuple[ControllerSpec, ...]:
        return tuple(self._specs.values())

    def index(self, name: str) -> int:
        """Position of ``name`` in :meth:`names` (stable: it seeds the samplers)."""
        self.get(name)
        return self.names().index(name)

    def __contains__(self, name: object) -> bool:
        return name in self._specs

    def __iter__(self) -> Iterator[str]:
        return iter(self._specs)

    def __len__(self) -> int:
        return len(self._specs)


#: The default registry (see the module docstring).
REGISTRY = Registry()


def register(spec: ControllerSpec) -> ControllerSpec:
    """Register ``spec`` in the default registry."""
    return REGISTRY.register(spec)


def unregister(name: str) -> None:
    """Remove ``name`` from the default registry."""
    REGISTRY.unregister(name)


def registered(spec: ControllerSpec) -> AbstractContextManager[ControllerSpec]:
    """``with registered(spec): ...`` scopes a registration in the default registry."""
    return REGISTRY.registered(spec)


def get(name: str) -> ControllerSpec:
    """The spec of ``name`` in the default registry."""
    return REGISTRY.get(name)


def names() -> tuple[str, ...]:
    """Names of the default registry, in registration order."""
    return REGISTRY.names()


def all_gain_columns(controllers: tuple[str, ...] | list[str] | None = None) -> tuple[str, ...]:
    """Union of free and derived gain names of ``controllers`` (default: all), first seen first."""
    out: dict[str, None] = {}
    for c in controllers if controllers is not None else names():
        out.update(dict.fromkeys(get(c).all_gain_names))
    return tuple(out)
