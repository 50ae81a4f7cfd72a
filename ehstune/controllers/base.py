"""What a controller is: its gains, its law and everything the workbench needs to know of it.

A :class:`ControllerSpec` is one frozen object per controller (one module each, registered in
:mod:`ehstune.controllers.registry`). Every other module of ehstune reads controllers only
through it: gain names, units, bounds and search ranges, the numba law of the simulator, the
CasADi law of the C export, the stability checks and the report's label and colour.

The numba law is a pure scalar function, compiled ``inline="always"`` so that the kernel's
lane loops stay vectorised::

    law(x, r, g, z, p) -> (u_cmd, s1, s2, z_next)

``x`` = (θ, ω, P1, P2) measured at t_k [rad, rad/s, Pa, Pa]; ``r`` = (θd, θ̇d, θ̈d, θd⁽³⁾);
``g`` the kernel gain row (:attr:`ControllerSpec.row_names`, from :meth:`ControllerSpec.row`);
``z`` the controller state used at t_k (:attr:`ControllerSpec.state`, zeros at t = 0);
``p`` the nominal plant of the law (:data:`LAW_PARAMS`). It returns the unclipped command
u_cmd [V], two diagnostic signals (the sliding variables s1, s2 for the sliding-mode laws)
and the state after the sample, computed with the applied command clip(u_cmd, ±u_max).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field, create_model, model_validator

#: Nominal plant parameters the laws use, in the order of the law's ``p`` tuple (SPEC §1 names,
#: then the ĝ floor [rad/s³/V], the valve limit [V] and the sample time [s]).
LAW_PARAMS: tuple[str, ...] = (
    "A", "I", "B", "V01", "V02", "Ps", "Pr", "kt", "beta", "g_floor", "u_max", "sample_time",
)  # fmt: skip
#: The four measurements and the four reference values a law sees at t_k.
MEASUREMENTS: tuple[str, ...] = ("theta", "omega", "p1", "p2")
REFERENCE: tuple[str, ...] = ("theta_d", "theta_d1", "theta_d2", "theta_d3")

#: Search modes of a default range: linear or logarithmic.
Scale = str
#: Default upper bound of every gain: 1e18 is seven decades above the largest paper gain
#: (the BSMC's η2 = 5e10), two above the η2 ≈ 1e15 the paper's printed STABC inequality asks
#: for (docs/stability.md), and keeps the laws' products and the stability checks' squares
#: of gains inside the float range.
GAIN_MAX = 1e18


@dataclass(frozen=True, slots=True)
class Gain:
    """One free gain: name (SPEC §3.4), unit, lower bound, default and search range.

    ``low`` is exclusive unless ``inclusive``, ``high`` inclusive; a gain with a ``default``
    may be omitted. ``search`` is the default ``[search.<controller>]`` range: (low, high,
    "log"|"lin"), or a single fixed value as (v, v, "lin").
    """

    name: str
    unit: str
    search: tuple[float, float, Scale]
    low: float = 0.0
    inclusive: bool = False
    default: float | None = None
    description: str = ""
    high: float = GAIN_MAX

    def __post_init__(self) -> None:
        lo, hi, scale = self.search
        if scale not in ("log", "lin") or not lo <= hi or (scale == "log" and lo <= 0.0):
            raise ValueError(f"gain {self.name}: bad default search range {self.search}")
        if not (math.isfinite(self.high) and self.low < self.high and hi <= self.high):
            raise ValueError(f"gain {self.name}: bad upper bound {self.high}")

    @property
    def field_name(self) -> str:
        """The Python attribute of the gain (``lambda`` is a keyword: ``lambda_``)."""
        return self.name + "_" if self.name in ("lambda",) else self.name


@dataclass(frozen=True, slots=True)
class Derived:
    """A gain computed from the free ones (reported, never given), e.g. STABC's ε."""

    name: str
    unit: str
    formula: str  # e.g. "eta3/(2*eta2)", shown in error messages
    compute: Callable[[Mapping[str, float]], float]


@dataclass(frozen=True, slots=True)
class Option:
    """A non-numeric choice of a controller (e.g. the STABC cross term), with its choices."""

    name: str
    choices: tuple[str, ...]
    default: str
    description: str = ""


class GainSet(BaseModel):
    """Validated gains of one controller; the concrete model is built by its spec.

    Fields are the free gains (by their SPEC §3.4 names, ``lambda`` as ``lambda_``) and the
    controller's options. Derived gains are properties of the spec, read by :meth:`value`.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True, populate_by_name=True)

    controller: ClassVar[str] = ""
    controller_spec: ClassVar[ControllerSpec]

    @property
    def spec(self) -> ControllerSpec:
        return type(self).controller_spec

    @property
    def kind(self) -> str:
        """The controller's registry name."""
        return self.controller

    def free(self) -> dict[str, float]:
        """The free gains, name → value, in the spec's order."""
        return {g.name: float(getattr(self, g.field_name)) for g in self.spec.gains}

    def options(self) -> dict[str, str]:
        """The controller options, name → choice."""
        return {o.name: str(getattr(self, o.name)) for o in self.spec.options}

    def to_dict(self) -> dict[str, float]:
        """Free then derived gains by name (what a gains file and the reports show)."""
        d = self.free()
        d.update({x.name: float(x.compute(d)) for x in self.spec.derived})
        return d

    def value(self, name: str) -> float:
        """One free or derived gain by name."""
        return self.to_dict()[name]

    def __getitem__(self, name: str) -> float:
        return self.value(name)

    def row(self) -> tuple[float, ...]:
        """The kernel gain row of the law (:attr:`ControllerSpec.row_names`)."""
        return self.spec.row(self.free(), self.options())


@dataclass(frozen=True, eq=False)
class ControllerSpec:
    """Everything specific to one controller (see the module docstring for the law).

    ``checks``: stability checks that apply (names of :mod:`ehstune.analysis.stability`; none
    means "simulation only"); ``certificate``: the checks whose conjunction is a Lyapunov
    certificate; ``constraints``: the checks enforced for each ``[stability].constraint`` mode
    (a missing mode enforces nothing). ``validate`` raises ``ValueError`` for gains that are in
    range one by one but invalid together; ``c_conditions`` gives the same conditions as C
    expressions over ``g->field`` for the exported ``init``. ``casadi_law`` builds the law for
    code generation: it takes a dict of CasADi symbols (measurements, reference, state, free
    gains, plant, u_max, sample_time) and the options, and returns (u_cmd, s1, s2, z_next) with
    the same operations in the same order as ``law``.
    """

    name: str
    label: str
    color: str
    description: str
    gains: tuple[Gain, ...]
    row_names: tuple[str, ...]
    row: Callable[[Mapping[str, float], Mapping[str, str]], tuple[float, ...]]
    law: Any  # numba dispatcher, see the module docstring
    casadi_law: Callable[[Mapping[str, Any], Mapping[str, str]], tuple[Any, ...]]
    state: tuple[tuple[str, str], ...] = ()  # (name, unit) of each state variable
    derived: tuple[Derived, ...] = ()
    options: tuple[Option, ...] = ()
    paper: Mapping[str, float] | None = None
    example: Mapping[str, float] | None = None  # moderate gains (bench, docs, smoke tests)
    validate: Callable[[Mapping[str, float], Mapping[str, str]], None] | None = None
    c_conditions: Callable[[Mapping[str, str]], tuple[str, ...]] | None = None
    checks: tuple[str, ...] = ()
    certificate: tuple[str, ...] = ()
    constraints: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    diagnostics: tuple[str, str] = ("s1", "s2")  # what the law's second and third outputs are

    def __post_init__(self) -> None:
        names = [g.name for g in self.gains]
        if len(set(names)) != len(names) or not names:
            raise ValueError(f"{self.name}: gain names must be unique and non-empty")
        clash = set(names) & ({d.name for d in self.derived} | {o.name for o in self.options})
        if clash:
            raise ValueError(f"{self.name}: {sorted(clash)} are both gains and derived/options")
        for attr in ("paper", "example"):
            if getattr(self, attr) is not None:
                object.__setattr__(self, attr, MappingProxyType(dict(getattr(self, attr))))
        object.__setattr__(self, "constraints", MappingProxyType(dict(self.constraints)))
        for mode, cons in self.constraints.items():
            if not set(cons) <= set(self.checks):
                raise ValueError(f"{self.name}: constraints of {mode!r} are not all checks")
        object.__setattr__(self, "_model", _gain_model(self))

    @property
    def gain_names(self) -> tuple[str, ...]:
        """Free gains in order (SPEC §3.4)."""
        return tuple(g.name for g in self.gains)

    @property
    def derived_names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self.derived)

    @property
    def all_gain_names(self) -> tuple[str, ...]:
        """Free then derived gains: the columns of a gains table."""
        return (*self.gain_names, *self.derived_names)

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.state)

    @property
    def units(self) -> dict[str, str]:
        """Gain and state name → unit."""
        out = {g.name: g.unit for g in self.gains}
        out.update({d.name: d.unit for d in self.derived})
        out.update(dict(self.state))
        return out

    @property
    def model(self) -> type[GainSet]:
        """The pydantic model of this controller's gains."""
        return self._model  # type: ignore[attr-defined]

    def default_options(self) -> dict[str, str]:
        return {o.name: o.default for o in self.options}

    def make_gains(
        self, values: Mapping[str, float], options: Mapping[str, str] | None = None
    ) -> GainSet:
        """Validated gains from ``{name: value}`` (SPEC §3.4 names) and option choices.

        Raises ``pydantic.ValidationError`` for unknown, missing or out-of-range gains; derived
        gains are rejected because they are computed.
        """
        vals: dict[str, Any] = {
            k: float(v) if isinstance(v, int) and not isinstance(v, bool) else v
            for k, v in values.items()
        }
        opts = {k: v for k, v in (options or {}).items() if k in {o.name for o in self.options}}
        return self.model.model_validate({**vals, **opts})

    def paper_gains(self, options: Mapping[str, str] | None = None) -> GainSet:
        """The paper's gains (SPEC §3.2, §3.3); ValueError if the controller has none."""
        if self.paper is None:
            raise ValueError(f"{self.name} has no paper gains")
        return self.make_gains(self.paper, options)

    def enforced(self, mode: str) -> tuple[str, ...]:
        """Checks enforced as constraints under ``[stability].constraint = mode``."""
        return tuple(self.constraints.get(mode, ()))


def _gain_model(spec: ControllerSpec) -> type[GainSet]:
    """The pydantic model of ``spec``'s gains: one field per gain, then the options."""
    from typing import Literal

    fields: dict[str, Any] = {}
    for g in spec.gains:
        bound: dict[str, Any] = {"ge": g.low} if g.inclusive else {"gt": g.low}
        bound["le"] = g.high
        alias = g.name if g.field_name != g.name else None
        default: Any = ... if g.default is None else g.default
        fields[g.field_name] = (float, Field(default, alias=alias, allow_inf_nan=False, **bound))
    for o in spec.options:
        fields[o.name] = (Literal[o.choices], o.default)

    def _check(self: GainSet) -> GainSet:
        d = self.free()
        for x in spec.derived:
            v = x.compute(d)
            if not (math.isfinite(v) and abs(v) <= GAIN_MAX):
                raise ValueError(
                    f"{x.name} = {x.formula} must be finite and at most {GAIN_MAX:g} in "
                    f"magnitude (got {v:.4g})"
                )
        if spec.validate is not None:
            spec.validate(d, self.options())
        return self

    cls_name = "".join(p.capitalize() for p in spec.name.split("_")) + "Gains"
    validators: dict[str, Any] = {"_check": model_validator(mode="after")(_check)}
    model = create_model(cls_name, __base__=GainSet, __validators__=validators, **fields)
    model.controller = spec.name
    model.controller_spec = spec
    model.__doc__ = f"Validated gains of {spec.label} ({spec.name})."
    return model
