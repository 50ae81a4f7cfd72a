"""Counter-based Gaussian noise for the sensor models (SPEC §10).

A sample of noise is a pure function of ``(key, counter)``: the scenario's noise key and the
index of the draw (sample k, channel j → counter ``k * N_CHANNELS + j``). A scenario therefore
gets the same noise whatever batch it runs in, whichever gain set or controller it runs with,
and whether or not other lanes diverge. numpy's generators keep state and cannot be indexed
like this inside compiled code, hence this small generator.

Uniforms come from SplitMix64 (Steele, Lea and Flood, 2014; the finaliser of Stafford's
"Mix13"), which is a counter-based generator by construction: its n-th output is
``mix(seed + n·γ)``. The key is itself mixed, so the streams of nearby seeds do not overlap by
a shift. A standard normal is Box–Muller's cosine branch of two consecutive uniforms.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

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


def noise_key(seed: int, index: int) -> np.uint64:
    """Key of the noise stream of scenario ``index`` of a study seeded with ``seed``.

    Keys are ``numpy.uint64``: pass them on as such (numba boxes a returned uint64 as a Python
    int, which a later call could type as int64).
    """
    if not (0 <= seed < 2**64 and 0 <= index < 2**64):
        raise ValueError("seed and index must be in [0, 2**64)")
    return np.uint64(_noise_key(np.uint64(seed), np.uint64(index)))


@nb.njit(cache=True, inline="always")
def uniform(key: np.uint64, counter: np.uint64) -> float:
    """Uniform draw in (0, 1] (53 random bits) of stream ``key`` at position ``counter``."""
    z = mix64(key + (counter + np.uint64(1)) * _GAMMA)
    return (float(z >> _S11) + 1.0) * _INV53


@nb.njit(cache=True, inline="always")
def normal(key: np.uint64, counter: np.uint64) -> float:
    """Standard normal draw number ``counter`` of stream ``key`` (uses uniforms 2c, 2c + 1)."""
    c2 = counter + counter
    u1 = uniform(key, c2)
    u2 = uniform(key, c2 + np.uint64(1))
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


@nb.njit(cache=True)
def normal_block(key: np.uint64, start: int, n: int) -> np.ndarray:
    """Draws ``start`` … ``start + n − 1`` of stream ``key``; shape (n,). For tests and tools."""
    out = np.empty(n)
    for i in range(n):
        out[i] = normal(key, np.uint64(start + i))
    return out
