"""Counter-based Gaussian noise for the sensor models (SPEC §10).

A sample of noise is a pure function of ``(key, counter)``: the scenario's noise key and the
index of the draw (sample k, channel j → counter ``k * N_CHANNELS + j``). A scenario therefore
gets the same noise whatever batch it runs in, whichever gain set or controller it runs with,
and whether or not other lanes diverge. numpy's generators keep state and cannot be indexed
like this inside compiled code, hence this small generator.

Uniforms come from SplitMix64 (Steele, Lea and Flood, 2014; the finaliser of Stafford's
"Mix13"), which is a counter-based generator by construction: its n-th output is
``mix(seed + n·γ)``. The key is itself mixed, so the streams of nearby seeds do not overlap by
a shift. Standard normals come in Box–Muller pairs (cosine and sine branch) of two consecutive
uniforms; log, cos and sin are branch-free polynomial forms so that lane loops vectorise, their
Horner steps fused multiply-adds (:func:`fma`, correctly rounded, so scalar and packed code agree
bit for bit without ``fastmath``): the noise is most of the cost of the deployment effects.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from numba.core import types
from numba.cpython.unsafe.numbers import leading_zeros
from numba.extending import intrinsic

#: Noise channels drawn per sample, in this order: θ, ω, P1, P2.
NOISE_CHANNELS: tuple[str, ...] = ("theta", "omega", "p1", "p2")
N_CHANNELS = len(NOISE_CHANNELS)

_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_INV53 = 1.0 / 9007199254740992.0  # 2^-53


@nb.njit(cache=True, inline="always")
def mix64(z: np.uint64) -> np.uint64:
    """SplitMix64's finaliser: a bijection of 64-bit words with full avalanche."""
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@nb.njit(cache=True)
def _noise_key(seed: np.uint64, index: np.uint64) -> np.uint64:
    k = mix64(seed * _GAMMA + np.uint64(0x2545F4914F6CDD1D))
    return mix64(k ^ (index * _GAMMA + np.uint64(1)))


_MASK = (1 << 64) - 1


def _mix64_int(z: int) -> int:
    """:func:`mix64` on a Python int in [0, 2^64) (the same wrap-around arithmetic)."""
    z = ((z ^ (z >> 30)) * int(_M1)) & _MASK
    z = ((z ^ (z >> 27)) * int(_M2)) & _MASK
    return z ^ (z >> 31)


def noise_key(seed: int, index: int) -> np.uint64:
    """Key of the noise stream of scenario ``index`` of a study seeded with ``seed``.

    Keys are ``numpy.uint64``: pass them on as such (numba boxes a returned uint64 as a Python
    int, which a later call could type as int64). Computed in Python, bit for bit what the
    compiled :func:`_noise_key` gives (``tests/test_sensors.py``): a scenario set is built
    without loading any compiled code.
    """
    if not (0 <= seed < 2**64 and 0 <= index < 2**64):
        raise ValueError("seed and index must be in [0, 2**64)")
    k = _mix64_int((seed * int(_GAMMA) + 0x2545F4914F6CDD1D) & _MASK)
    return np.uint64(_mix64_int(k ^ ((index * int(_GAMMA) + 1) & _MASK)))


@nb.njit(cache=True, inline="always")
def uniform(key: np.uint64, counter: np.uint64) -> float:
    """Uniform draw in (0, 1] (53 random bits) of stream ``key`` at position ``counter``."""
    z = mix64(key + (counter + np.uint64(1)) * _GAMMA)
    return (float(z >> _S11) + 1.0) * _INV53


_LN2 = math.log(2.0)
_SQRT2 = math.sqrt(2.0)


@intrinsic
def _fma_intrinsic(typingctx, a, b, c):  # type: ignore[no-untyped-def]  # numba's signature
    if not all(isinstance(x, types.Float) for x in (a, b, c)):
        return None
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        return builder.fma(*args)  # numba casts the arguments to the signature's float64

    return sig, codegen


@nb.njit(cache=True, inline="always")
def fma(a: float, b: float, c: float) -> float:
    """a·b + c rounded once (LLVM's ``llvm.fma``: one ``vfmadd`` on x86-64 with FMA, packed in a
    vectorised loop). Exact rounding, so the scalar and the vector code give the same bits and
    no ``fastmath`` is needed."""
    return _fma_intrinsic(a, b, c)  # type: ignore[call-arg]  # typingctx is numba's


# ln(x) = 2·atanh(s) = 2·Σ s^(2j+1)/(2j + 1), s = (x − 1)/(x + 1): the coefficients 1/(2j + 1)
# of the series in s², highest first (j ≤ 10).
_LOG_C = tuple(1.0 / (2 * j + 1) for j in range(10, -1, -1))
# cos y = Σ_j (−z)^j/(2j)!, sin y = y·Σ_j (−z)^j/(2j + 1)!, z = y², highest first (j ≤ 8).
_COS_C = tuple((-1.0) ** j / math.factorial(2 * j) for j in range(8, -1, -1))
_SIN_C = tuple((-1.0) ** j / math.factorial(2 * j + 1) for j in range(8, -1, -1))
(_L10, _L9, _L8, _L7, _L6, _L5, _L4, _L3, _L2, _L1, _L0) = _LOG_C
#: The Horner coefficients (highest power first), public for the C port of the generator.
LOG_COEFFS, COS_COEFFS, SIN_COEFFS = _LOG_C, _COS_C, _SIN_C
(_C8, _C7, _C6, _C5, _C4, _C3, _C2, _C1, _C0) = _COS_C
(_S8, _S7, _S6, _S5, _S4, _S3, _S2, _S1, _S0) = _SIN_C


@nb.njit(cache=True, inline="always")
def log_uniform(key: np.uint64, counter: np.uint64) -> float:
    """ln of :func:`uniform` ``(key, counter)``, branch-free and vectorisable (libm's log is a
    call that stops LLVM from vectorising a lane loop). The draw is m·2^-53 with m in
    [1, 2^53]: m shifted to the top bit (count of leading zeros) is x·2^52, x in [1, 2], scaled
    to [√½, √2); then 2·atanh((x − 1)/(x + 1)) by its series to s²¹ in fused multiply-adds
    (|error| below 2e-15)."""
    z = mix64(key + (counter + np.uint64(1)) * _GAMMA)
    m = (z >> _S11) + np.uint64(1)
    lz: np.uint64 = leading_zeros(m)  # type: ignore[call-arg]  # 10 (m = 2^53) … 63
    sh = lz - np.uint64(11) if lz > np.uint64(10) else np.uint64(0)
    x = float(m << sh) * (1.0 / 4503599627370496.0)  # 2^-52
    big = x > _SQRT2
    x = 0.5 * x if big else x
    e = float(sh) + (0.0 if big else 1.0)  # ln u = ln x − e·ln 2
    s = (x - 1.0) / (x + 1.0)
    z2 = s * s
    p = fma(_L10, z2, _L9)
    p = fma(p, z2, _L8)
    p = fma(p, z2, _L7)
    p = fma(p, z2, _L6)
    p = fma(p, z2, _L5)
    p = fma(p, z2, _L4)
    p = fma(p, z2, _L3)
    p = fma(p, z2, _L2)
    p = fma(p, z2, _L1)
    p = fma(p, z2, _L0)
    return fma(s + s, p, -e * _LN2)


@nb.njit(cache=True, inline="always")
def sincos_turn(u: float) -> tuple[float, float]:
    """(cos 2πu, sin 2πu) for u in [0, 1], branch-free and vectorisable: the Taylor series of
    cos and sin of x/4 = π(u − ½)/2 in [−π/4, π/4] in fused multiply-adds, two double-angle
    steps, and a sign flip (|error| below 4e-15). Only cos costs when sin is unused."""
    y = 0.5 * math.pi * (u - 0.5)
    z = y * y
    c = fma(_C8, z, _C7)
    c = fma(c, z, _C6)
    c = fma(c, z, _C5)
    c = fma(c, z, _C4)
    c = fma(c, z, _C3)
    c = fma(c, z, _C2)
    c = fma(c, z, _C1)
    c = fma(c, z, _C0)
    s = fma(_S8, z, _S7)
    s = fma(s, z, _S6)
    s = fma(s, z, _S5)
    s = fma(s, z, _S4)
    s = fma(s, z, _S3)
    s = fma(s, z, _S2)
    s = fma(s, z, _S1)
    s = fma(s, z, _S0) * y
    s, c = (s + s) * c, fma(c + c, c, -1.0)  # sin 2a = 2 sin a cos a, cos 2a = 2cos²a − 1
    s, c = (s + s) * c, fma(c + c, c, -1.0)
    return -c, -s  # cos(x + π), sin(x + π) with x = 2π(u − ½)


@nb.njit(cache=True, inline="always")
def normal_pair(key: np.uint64, pair: np.uint64) -> tuple[float, float]:
    """Draws 2·pair and 2·pair + 1 of stream ``key``: Box–Muller's two independent standard
    normals √(−2 ln u1)·(cos 2πu2, sin 2πu2) from uniforms 2·pair, 2·pair + 1."""
    p2 = pair + pair
    r = math.sqrt(-2.0 * log_uniform(key, p2))
    c, s = sincos_turn(uniform(key, p2 + np.uint64(1)))
    return r * c, r * s


@nb.njit(cache=True, inline="always")
def normal(key: np.uint64, counter: np.uint64) -> float:
    """Standard normal draw number ``counter`` of stream ``key`` (one of :func:`normal_pair`'s
    two for pair counter // 2)."""
    a, b = normal_pair(key, counter >> np.uint64(1))
    return a if (counter & np.uint64(1)) == np.uint64(0) else b


@nb.njit(cache=True)
def normal_block(key: np.uint64, start: int, n: int) -> np.ndarray:
    """Draws ``start`` … ``start + n − 1`` of stream ``key``; shape (n,). For tests and tools."""
    out = np.empty(n)
    for i in range(n):
        out[i] = normal(key, np.uint64(start + i))
    return out
