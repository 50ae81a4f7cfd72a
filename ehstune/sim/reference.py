"""Reference trajectories (SPEC §2): the kinds of ``[reference]`` and their analytic derivatives.

Four kinds, each a frozen model (amplitudes and phases in degrees at the interface, SI inside):

- ``sine``: θd = a·sin(w·t) (the paper's reference);
- ``multisine``: θd = Σ a_i·sin(w_i·t + φ_i), at most :data:`MAX_COMPONENTS` components;
- ``trapezoid``: periodic rise, hold, fall, hold between −a and +a. Each ramp's speed blends in
  and out over ``corner_time`` with the quintic smoothstep b(τ) = 10τ³ − 15τ⁴ + 6τ⁵, whose first
  two derivatives vanish at both ends, so θd is C³ (θd⁽³⁾ continuous; θd⁽⁴⁾ jumps at the blend
  ends). The first rise is centred on t = 0 (θd(0) = 0 at full speed, like the sine);
- ``chirp``: θd = a·sin(φ(t)), φ = w0·t + (w1 − w0)·t²/(2·T_s), a linear sweep of the
  frequency from w0 at t = 0 to w1 at t = T_s (``sweep_time``; it keeps its slope after T_s).

The compiled loops evaluate every kind with one numba function, :func:`reference_eval`, from a
float64 parameter vector built once per run by ``params()`` (kind code first, see
:data:`KIND_CODES`). The sine branch is :func:`reference_sine`, the same floating-point
operations as before the other kinds existed. ``events()`` (the half-cycles the reference
governor previews) lives in :mod:`ehstune.sim.preview`.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, ClassVar, Literal

import numba as nb
import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, model_validator

#: Largest number of multisine components (fixes the length of the parameter vector).
MAX_COMPONENTS = 8
#: Largest total amplitude Σ|a_i| [°] of any kind.
MAX_AMPLITUDE_DEG = 45.0
#: Largest angular frequency [rad/s] of any kind: of a sine or a multisine component, of a
#: chirp anywhere in the run (f0, f1 and the frequency it reaches at the end of the run).
MAX_FREQUENCY = 1000.0
#: Fewest controller samples per shortest period of the reference (π/corner_time for the
#: trapezoid): at 4 the fastest feature is still sampled twice per half-period; below 2 it
#: aliases (Nyquist) and the sampled loop cannot follow it.
MIN_SAMPLES_PER_PERIOD = 4
#: Kind → code in ``params()[0]``.
KIND_CODES: dict[str, int] = {"sine": 0, "multisine": 1, "trapezoid": 2, "chirp": 3}
#: Length of every parameter vector: code, count, then (a, w, φ) per multisine component.
N_PARAMS = 2 + 3 * MAX_COMPONENTS

_FROZEN = ConfigDict(frozen=True, extra="forbid", strict=True)


class _Base(BaseModel):
    """What every kind offers: parameters for the kernel, evaluation, derivative bounds."""

    model_config = _FROZEN

    @property
    def amplitude(self) -> float:
        """Largest |θd| the kind can reach [rad] (the sum of the amplitudes)."""
        raise NotImplementedError

    def params(self) -> np.ndarray:
        """The parameter vector of :func:`reference_eval`, shape (:data:`N_PARAMS`,)."""
        raise NotImplementedError

    def period(self) -> float | None:
        """The period [s], or None when the reference is not periodic."""
        return None

    def label(self) -> str:
        """A short formula for reports."""
        raise NotImplementedError

    def max_frequency(self, duration: float) -> float:
        """Largest instantaneous angular frequency [rad/s] over [0, duration]."""
        raise NotImplementedError

    #: The key that sets :meth:`max_frequency` (named by the sampling check).
    fastest_key: ClassVar[str] = "frequency"
    #: Whether :meth:`check_sampling` applies: the kinds whose fastest feature has no fixed
    #: bound of its own (a trapezoid's corner, a chirp's sweep); a sine or multisine
    #: component is at most :data:`MAX_FREQUENCY`.
    sampled: ClassVar[bool] = False

    def check_sampling(self, duration: float, sample_time: float) -> None:
        """Raise ``ValueError`` ("reference.<key>: …") unless the reference's fastest feature
        over [0, ``duration``] is sampled at least :data:`MIN_SAMPLES_PER_PERIOD` times per
        period by ``sample_time`` [s] (for the kinds that are :attr:`sampled`)."""
        if not self.sampled:
            return
        w = self.max_frequency(duration)
        w_max = 2.0 * math.pi / (MIN_SAMPLES_PER_PERIOD * sample_time)
        if not w <= w_max:
            raise ValueError(
                f"reference.{self.fastest_key}: the reference's fastest feature "
                f"({w:.4g} rad/s) must be sampled at least {MIN_SAMPLES_PER_PERIOD} times per "
                f"period: at most {w_max:.4g} rad/s for sample_time = {sample_time:g} s"
                + self._sampling_hint(sample_time)
            )

    def _sampling_hint(self, sample_time: float) -> str:
        return ""

    def evaluate(self, t: np.ndarray) -> np.ndarray:
        """θd and its first three derivatives at times ``t`` [s]; shape (4, len(t)), SI."""
        return _evaluate(np.ascontiguousarray(np.ravel(t), dtype=np.float64), self.params())[:4]

    def derivatives(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        """θd, θ̇d, θ̈d, θd⁽³⁾, θd⁽⁴⁾ at ``t`` (any shape), each the shape of ``t``, SI."""
        tt = np.asarray(t, dtype=np.float64)
        out = _evaluate(np.ascontiguousarray(tt.ravel()), self.params())
        return tuple(row.reshape(tt.shape) for row in out)

    def events(self, duration: float) -> np.ndarray:
        """Half-cycles of θ̇d on [0, duration]: rows (t_start, t_c, θd(t_c), θ̇d(t_c)), shape
        (n, 4); see :func:`ehstune.sim.preview.events`."""
        from .preview import events

        return events(self, duration)

    def derivative_bounds(self, duration: float) -> dict[str, Any]:
        """max |θ̇d|, |θ̈d|, |θd⁽³⁾| over [0, duration] and how each was found; see
        :func:`ehstune.sim.preview.derivative_bounds`."""
        from .preview import derivative_bounds

        return derivative_bounds(self, duration)


class SineReference(_Base):
    """θd = a·sin(w·t); amplitude in degrees, frequency in rad/s."""

    kind: Literal["sine"] = "sine"
    amplitude_deg: float = Field(17.0, gt=0.0, le=MAX_AMPLITUDE_DEG, allow_inf_nan=False)
    frequency: float = Field(10.0, gt=0.0, le=MAX_FREQUENCY, allow_inf_nan=False)  # rad/s

    @property
    def amplitude(self) -> float:
        return math.radians(self.amplitude_deg)

    def params(self) -> np.ndarray:
        p = np.zeros(N_PARAMS)
        p[0], p[1], p[2] = KIND_CODES["sine"], self.amplitude, self.frequency
        return p

    def period(self) -> float:
        return 2.0 * math.pi / self.frequency

    def label(self) -> str:
        return f"{self.amplitude_deg:g}°·sin({self.frequency:g} t)"

    def max_frequency(self, duration: float) -> float:
        return self.frequency

    def derivatives(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        a, w = self.amplitude, self.frequency  # numpy's closed form (the bounds' goldens)
        s, c = np.sin(w * t), np.cos(w * t)
        return a * s, a * w * c, -a * w**2 * s, -a * w**3 * c, a * w**4 * s


class Component(BaseModel):
    """One multisine component a·sin(w·t + φ)."""

    model_config = _FROZEN

    amplitude_deg: float = Field(gt=0.0, le=MAX_AMPLITUDE_DEG, allow_inf_nan=False)
    frequency: float = Field(gt=0.0, le=MAX_FREQUENCY, allow_inf_nan=False)  # rad/s
    phase_deg: float = Field(0.0, ge=-360.0, le=360.0, allow_inf_nan=False)


class MultisineReference(_Base):
    """θd = Σ a_i·sin(w_i·t + φ_i) over 1 to :data:`MAX_COMPONENTS` components."""

    kind: Literal["multisine"] = "multisine"
    components: list[Component] = Field(min_length=1, max_length=MAX_COMPONENTS)

    @model_validator(mode="after")
    def _check(self) -> MultisineReference:
        total = sum(c.amplitude_deg for c in self.components)
        if total > MAX_AMPLITUDE_DEG:
            raise ValueError(
                f"components must have amplitudes that sum to at most {MAX_AMPLITUDE_DEG:g}° "
                f"(got {total:g}°)"
            )
        return self

    @property
    def amplitude(self) -> float:
        return math.radians(sum(c.amplitude_deg for c in self.components))

    def params(self) -> np.ndarray:
        p = np.zeros(N_PARAMS)
        p[0], p[1] = KIND_CODES["multisine"], len(self.components)
        for i, c in enumerate(self.components):
            p[2 + 3 * i : 5 + 3 * i] = (
                math.radians(c.amplitude_deg), c.frequency, math.radians(c.phase_deg),
            )  # fmt: skip
        return p

    def label(self) -> str:
        return " + ".join(
            f"{c.amplitude_deg:g}°·sin({c.frequency:g} t"
            + (f" {'+' if c.phase_deg > 0 else '−'} {abs(c.phase_deg):g}°)" if c.phase_deg else ")")
            for c in self.components
        )

    def max_frequency(self, duration: float) -> float:
        return max(c.frequency for c in self.components)


class TrapezoidReference(_Base):
    """Periodic rise (−a → +a in ``ramp_time``), hold, fall, hold, with smooth corners."""

    kind: Literal["trapezoid"] = "trapezoid"
    amplitude_deg: float = Field(17.0, gt=0.0, le=MAX_AMPLITUDE_DEG, allow_inf_nan=False)
    ramp_time: float = Field(0.25, gt=0.0, le=1e4, allow_inf_nan=False)  # s, one rise
    hold_time: float = Field(0.05, ge=0.0, le=1e4, allow_inf_nan=False)  # s, at each end
    corner_time: float = Field(0.05, gt=0.0, le=1e4, allow_inf_nan=False)  # s, speed blend
    fastest_key: ClassVar[str] = "corner_time"
    sampled: ClassVar[bool] = True

    @model_validator(mode="after")
    def _check(self) -> TrapezoidReference:
        if 2.0 * self.corner_time > self.ramp_time:
            raise ValueError(
                f"corner_time must be at most half the ramp_time ({0.5 * self.ramp_time:g} s)"
                f" (got {self.corner_time!r})"
            )
        return self

    @property
    def amplitude(self) -> float:
        return math.radians(self.amplitude_deg)

    @property
    def speed(self) -> float:
        """Speed of the straight part of a ramp [rad/s]: 2a/(ramp_time − corner_time)."""
        return 2.0 * self.amplitude / (self.ramp_time - self.corner_time)

    def params(self) -> np.ndarray:
        p = np.zeros(N_PARAMS)
        p[:7] = (
            KIND_CODES["trapezoid"], self.amplitude, self.ramp_time, self.hold_time,
            self.corner_time, self.speed, self.period(),
        )  # fmt: skip
        return p

    def period(self) -> float:
        return 2.0 * (self.ramp_time + self.hold_time)

    def label(self) -> str:
        return (
            f"±{self.amplitude_deg:g}° trapezoid (ramp {self.ramp_time:g} s, hold "
            f"{self.hold_time:g} s, corners {self.corner_time:g} s)"
        )

    def max_frequency(self, duration: float) -> float:
        return math.pi / self.corner_time  # the corner blends are the fastest features

    def _sampling_hint(self, sample_time: float) -> str:
        low = MIN_SAMPLES_PER_PERIOD * sample_time / 2.0
        return f" (corner_time >= {low:g} s, so ramp_time >= {2.0 * low:g} s)"


class ChirpReference(_Base):
    """θd = a·sin(w0·t + (w1 − w0)·t²/(2·sweep_time)); frequencies in rad/s."""

    kind: Literal["chirp"] = "chirp"
    amplitude_deg: float = Field(17.0, gt=0.0, le=MAX_AMPLITUDE_DEG, allow_inf_nan=False)
    f0: float = Field(2.0, gt=0.0, le=MAX_FREQUENCY, allow_inf_nan=False)  # rad/s at t = 0
    f1: float = Field(20.0, gt=0.0, le=MAX_FREQUENCY, allow_inf_nan=False)  # rad/s at sweep_time
    sweep_time: float = Field(10.0, gt=0.0, le=1e6, allow_inf_nan=False)  # s
    fastest_key: ClassVar[str] = "sweep_time"
    sampled: ClassVar[bool] = True

    def check_sampling(self, duration: float, sample_time: float) -> None:
        """Also: the frequency reached at the end of the run stays ≤ :data:`MAX_FREQUENCY`."""
        w = self.frequency_at(duration)
        if not w <= MAX_FREQUENCY:
            raise ValueError(
                f"reference.sweep_time: the chirp's frequency reaches {w:.4g} rad/s at the end "
                f"of the run ({duration:g} s); it must stay <= {MAX_FREQUENCY:g} rad/s "
                f"(sweep_time >= {(self.f1 - self.f0) * duration / (MAX_FREQUENCY - self.f0):.4g}"
                " s)"
            )
        super().check_sampling(duration, sample_time)

    @property
    def amplitude(self) -> float:
        return math.radians(self.amplitude_deg)

    @property
    def rate(self) -> float:
        """Sweep rate dw/dt [rad/s²]."""
        return (self.f1 - self.f0) / self.sweep_time

    def frequency_at(self, t: float) -> float:
        """Instantaneous angular frequency φ'(t) [rad/s]."""
        return self.f0 + self.rate * t

    def params(self) -> np.ndarray:
        p = np.zeros(N_PARAMS)
        p[:4] = KIND_CODES["chirp"], self.amplitude, self.f0, self.rate
        return p

    def label(self) -> str:
        return (
            f"{self.amplitude_deg:g}°·chirp({self.f0:g} → {self.f1:g} rad/s over "
            f"{self.sweep_time:g} s)"
        )

    def max_frequency(self, duration: float) -> float:
        return max(self.f0, self.frequency_at(duration))


def _default_kind(data: Any) -> Any:
    """A ``[reference]`` table without ``kind`` is a sine (the files before the kinds)."""
    if isinstance(data, dict) and "kind" not in data:
        return {"kind": "sine", **data}
    return data


#: The ``[reference]`` section: one of the kinds, chosen by ``kind`` (default "sine").
Reference = Annotated[
    Annotated[
        SineReference | MultisineReference | TrapezoidReference | ChirpReference,
        Field(discriminator="kind"),
    ],
    BeforeValidator(_default_kind),
]
#: The kinds' models, in the order of :data:`KIND_CODES`.
REFERENCE_KINDS: tuple[type[_Base], ...] = (
    SineReference, MultisineReference, TrapezoidReference, ChirpReference,
)  # fmt: skip
ReferenceModel = _Base  # for isinstance checks and annotations of "any kind"


@nb.njit(cache=True, inline="always")
def reference_sine(t: float, amp: float, w: float) -> tuple[float, float, float, float]:
    """(θd, θ̇d, θ̈d, θd⁽³⁾) of a·sin(w·t) in rad, rad/s, rad/s², rad/s³."""
    s = math.sin(w * t)
    c = math.cos(w * t)
    return amp * s, amp * w * c, -amp * w * w * s, -amp * w * w * w * c


@nb.njit(cache=True)
def reference_other(t: float, p: np.ndarray) -> tuple[float, float, float, float, float]:
    """(θd, θ̇d, θ̈d, θd⁽³⁾, θd⁽⁴⁾) of the kinds other than the sine (SI), ``p`` from params()."""
    code = p[0]
    if code == 1.0:  # multisine
        r0 = r1 = r2 = r3 = r4 = 0.0
        for i in range(int(p[1])):
            a, w, ph = p[2 + 3 * i], p[3 + 3 * i], p[4 + 3 * i]
            s, c = math.sin(w * t + ph), math.cos(w * t + ph)
            r0 += a * s
            r1 += a * w * c
            r2 -= a * w * w * s
            r3 -= a * w * w * w * c
            r4 += a * w * w * w * w * s
        return r0, r1, r2, r3, r4
    if code == 2.0:  # trapezoid
        return _trapezoid(t, p[1], p[2], p[3], p[4], p[5], p[6])
    if code == 3.0:  # chirp
        a, w0, k = p[1], p[2], p[3]
        ph = w0 * t + 0.5 * k * t * t
        d = w0 + k * t  # φ'
        s, c = math.sin(ph), math.cos(ph)
        return (
            a * s,
            a * c * d,
            a * (c * k - s * d * d),
            -a * (c * d * d * d + 3.0 * k * d * s),
            a * (s * d * d * d * d - 6.0 * k * d * d * c - 3.0 * k * k * s),
        )
    return math.nan, math.nan, math.nan, math.nan, math.nan


@nb.njit(cache=True)
def _trapezoid(
    t: float, a: float, tr: float, th: float, tc: float, v: float, per: float
) -> tuple[float, float, float, float, float]:
    """The trapezoid of :class:`TrapezoidReference`: a ramp centred on m = 0 is odd in m, with
    speed v·b(τ) in its corners (τ = distance to the ramp's end / tc)."""
    x = t + 0.5 * tr
    s = x - per * math.floor(x / per)  # phase in [0, per): rise, hold +a, fall, hold −a
    sign = 1.0
    if s >= tr + th:  # the second half-period mirrors the first
        s -= tr + th
        sign = -1.0
    if s >= tr:  # hold
        return sign * a, 0.0, 0.0, 0.0, 0.0
    m = s - 0.5 * tr
    sm = 1.0 if m >= 0.0 else -1.0
    x = abs(m)
    if x <= 0.5 * tr - tc:  # straight part
        return sign * v * m, sign * v, 0.0, 0.0, 0.0
    u = (0.5 * tr - x) / tc  # τ ∈ [0, 1) from the ramp's end
    u2 = u * u
    big_b = u2 * u2 * (2.5 - 3.0 * u + u2)  # ∫b: 2.5τ⁴ − 3τ⁵ + τ⁶
    b = u2 * u * (10.0 - 15.0 * u + 6.0 * u2)
    b1 = 30.0 * u2 * (1.0 - 2.0 * u + u2)
    b2 = 60.0 * u * (1.0 - 3.0 * u + 2.0 * u2)
    b3 = 60.0 - 360.0 * u + 360.0 * u2
    return (
        sign * sm * (a - v * tc * big_b),
        sign * v * b,
        -sign * sm * v * b1 / tc,
        sign * v * b2 / (tc * tc),
        -sign * sm * v * b3 / (tc * tc * tc),
    )


@nb.njit(cache=True, inline="always")
def reference_eval(t: float, p: np.ndarray) -> tuple[float, float, float, float]:
    """(θd, θ̇d, θ̈d, θd⁽³⁾) at ``t`` [s] of the reference with parameters ``p`` (params())."""
    if p[0] == 0.0:
        return reference_sine(t, p[1], p[2])
    r = reference_other(t, p)
    return r[0], r[1], r[2], r[3]


@nb.njit(cache=True)
def _evaluate(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """θd … θd⁽⁴⁾ at every ``t``, shape (5, n); the first four rows as the kernel's."""
    out = np.empty((5, t.size))
    for i in range(t.size):
        r = reference_eval(t[i], p)
        for j in range(4):
            out[j, i] = r[j]
        if p[0] == 0.0:
            out[4, i] = p[1] * p[2] ** 4 * math.sin(p[2] * t[i])
        else:
            out[4, i] = reference_other(t[i], p)[4]
    return out
