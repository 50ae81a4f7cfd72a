"""Controllers as plug-ins: one spec per controller, one module each, and a registry.

The built-in controllers are registered below, in this order (the order of ``names()``):
``bsmc`` (SPEC §3.3), ``stabc`` (§3.2), ``stabc_aw`` (§3.6) and ``pidf`` (§3.7). Adding a
controller is one new module with a :class:`ControllerSpec` plus one ``register`` line (or a
``with registered(spec):`` block in a test or a plug-in).
"""

from __future__ import annotations

from collections.abc import Mapping

from . import bsmc, pidf, stabc, stabc_aw
from .base import LAW_PARAMS, ControllerSpec, Derived, Gain, GainSet, Option
from .outer import g_floor, law_plant
from .registry import (
    REGISTRY,
    Registry,
    UnknownController,
    all_gain_columns,
    get,
    names,
    register,
    registered,
    unregister,
)

for _spec in (bsmc.SPEC, stabc.SPEC, stabc_aw.SPEC, pidf.SPEC):
    REGISTRY.register(_spec)

#: Validated gains of any controller.
Gains = GainSet


def make_gains(
    controller: str, values: Mapping[str, float], options: Mapping[str, str] | None = None
) -> GainSet:
    """Validated gains of ``controller`` (see :meth:`ControllerSpec.make_gains`)."""
    return get(controller).make_gains(values, options)


def paper_gains(controller: str, options: Mapping[str, str] | None = None) -> GainSet:
    """The paper's gains of ``controller`` (SPEC §3.2, §3.3)."""
    return get(controller).paper_gains(options)


def controller_style(name: str) -> tuple[str, str]:
    """(label, colour) of ``name`` for reports."""
    s = get(name)
    return s.label, s.color


#: The order in which reports show the built-in controllers: the paper's proposal first, its
#: baseline second, then this workbench's additions. Controllers registered later follow in
#: registration order.
REPORT_ORDER: tuple[str, ...] = ("stabc", "bsmc", "stabc_aw", "pidf")


def report_rank(name: str) -> int:
    """Position of a registered controller in reports (see :data:`REPORT_ORDER`)."""
    if name in REPORT_ORDER:
        return REPORT_ORDER.index(name)
    return len(REPORT_ORDER) + REGISTRY.index(name)


__all__ = [
    "LAW_PARAMS",
    "REGISTRY",
    "ControllerSpec",
    "Derived",
    "Gain",
    "GainSet",
    "Gains",
    "Option",
    "Registry",
    "UnknownController",
    "all_gain_columns",
    "controller_style",
    "g_floor",
    "get",
    "law_plant",
    "make_gains",
    "names",
    "paper_gains",
    "register",
    "registered",
    "report_rank",
    "unregister",
]
