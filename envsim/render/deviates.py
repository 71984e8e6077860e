"""Random deviates drawn straight from a numpy Generator's bit stream, for the render kernels.

Every sensor's noise chain (the camera model, the sun sensor, its flash mode) draws from the
caller's ``numpy.random.Generator`` through its bit generator's ``ctypes.next_uint64`` and
``ctypes.state_address``, inside numba kernels: one seed, one stream, reproducible frames;
like numpy without its lock, one Generator must not be drawn from by two threads at once.

- :func:`uniform53`: 53 random bits → [0, 1), numpy's own ``next_double``.
- :func:`normal53` and :func:`zig32`: Marsaglia & Tsang's 256-layer ziggurat, one deviate
  from a whole word (x resolved to 2⁻⁵² of its layer) or from a 32-bit half of one (2⁻²³,
  4e-7 σ; two deviates a word). 99 % of deviates cost one word and a compare.
- :func:`poisson_exact`: Poisson by inversion below λ = 10 (one uniform), Hörmann's
  transformed rejection (PTRS, numpy's own algorithm) above, ≈ 2.3 uniforms.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

__all__ = [
    "POISSON_INVERSION_BELOW", "ZIG_F", "ZIG_R", "ZIG_X", "normal53", "poisson_exact",
    "uniform53", "zig32",
]

_jit = njit(cache=True, error_model="numpy", boundscheck=False, nogil=True)

POISSON_INVERSION_BELOW = 10.0


def _ziggurat_tables(layers: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Marsaglia & Tsang's ziggurat for the normal density f(x) = exp(−x²/2), bottom up.

    Layer 0 is the base strip (the rectangle under f(r) plus the tail beyond r); layer
    i ≥ 1 is the rectangle of width x[i] between the heights f(x[i]) and f(x[i+1]). All have
    the same area v. Returns (x, f(x)), each of length layers + 1 (x[layers] = 0).
    """
    r, v = 3.6541528853610088, 0.00492867323399  # the constants for 256 layers
    x = np.empty(layers + 1)
    x[0] = v / math.exp(-0.5 * r * r)
    x[1] = r
    for i in range(1, layers - 1):
        x[i + 1] = math.sqrt(-2.0 * math.log(v / x[i] + math.exp(-0.5 * x[i] * x[i])))
    x[layers] = 0.0
    return x, np.exp(-0.5 * x * x)


ZIG_X, ZIG_F = _ziggurat_tables()
ZIG_R = float(ZIG_X[1])


@_jit
def uniform53(next_u64: Any, state: int) -> float:
    """53 random bits → [0, 1), the construction of numpy's own next_double."""
    return float(np.int64(next_u64(state) >> np.uint64(11))) * (1.0 / 9007199254740992.0)


@_jit
def _zig_rest(layer: np.int64, negative: np.uint64, x: float, next_u64: Any,
              state: int) -> tuple[bool, float]:
    """The ziggurat past its fast test: (accepted, deviate). The base layer's tail beyond
    r by Marsaglia's exponential rejection; a wedge by one uniform against the density."""
    if layer == 0:
        while True:
            a = -math.log(1.0 - uniform53(next_u64, state)) / ZIG_R
            b = -math.log(1.0 - uniform53(next_u64, state))
            if b + b > a * a:
                break
        x = ZIG_R + a
        return True, -x if negative else x
    f_lo = ZIG_F[layer]
    y = f_lo + uniform53(next_u64, state) * (ZIG_F[layer + 1] - f_lo)
    if y < math.exp(-0.5 * x * x):
        return True, -x if negative else x
    return False, 0.0


@_jit
def normal53(next_u64: Any, state: int) -> float:
    """One standard normal deviate from a whole 64-bit word (8 bits choose the layer, 1 the
    sign, 52 the abscissa); rejections draw fresh words."""
    while True:
        w = next_u64(state)
        layer = np.int64(w & np.uint64(0xFF))
        negative = (w >> np.uint64(8)) & np.uint64(1)
        x = float(np.int64(w >> np.uint64(12))) * (1.0 / 4503599627370496.0) * ZIG_X[layer]
        if x < ZIG_X[layer + 1]:
            return -x if negative else x
        ok, z = _zig_rest(layer, negative, x, next_u64, state)
        if ok:
            return z


@_jit
def zig32(w: np.uint64, next_u64: Any, state: int) -> float:
    """A standard normal deviate from the 32 random bits in the low half of ``w`` (8 bits
    choose the layer, 1 the sign, 23 the abscissa); rejections draw fresh words."""
    while True:
        layer = np.int64(w & np.uint64(0xFF))
        negative = (w >> np.uint64(8)) & np.uint64(1)
        x = float(np.int64((w >> np.uint64(9)) & np.uint64(0x7FFFFF))) * (
            1.0 / 8388608.0) * ZIG_X[layer]
        if x < ZIG_X[layer + 1]:
            return -x if negative else x
        ok, z = _zig_rest(layer, negative, x, next_u64, state)
        if ok:
            return z
        w = next_u64(state)


@_jit
def poisson_exact(lam: float, next_u64: Any, state: int) -> float:
    """One Poisson(lam) deviate, exactly, as a float: inversion below λ = 10, Hörmann's
    transformed rejection (PTRS, numpy's algorithm) above."""
    if lam < POISSON_INVERSION_BELOW:
        u = uniform53(next_u64, state)
        p = math.exp(-lam)
        cdf = p
        x = 0
        while u > cdf and x < 1000:
            x += 1
            p *= lam / x
            cdf += p
        return float(x)
    slam = math.sqrt(lam)
    loglam = math.nan  # wanted by the slow branch only (one draw in ten)
    b = 0.931 + 2.53 * slam
    a = -0.059 + 0.02483 * b
    invalpha = 1.1239 + 1.1328 / (b - 3.4)
    vr = 0.9277 - 3.6224 / (b - 2.0)
    while True:
        u = uniform53(next_u64, state) - 0.5
        v = uniform53(next_u64, state)
        us = 0.5 - abs(u)
        k = math.floor((2.0 * a / us + b) * u + lam + 0.43)
        if us >= 0.07 and v <= vr:
            return float(k)
        if k < 0 or (us < 0.013 and v > us):
            continue
        if loglam != loglam:
            loglam = math.log(lam)
        if math.log(v) + math.log(invalpha) - math.log(a / (us * us) + b) <= (
            -lam + k * loglam - math.lgamma(k + 1.0)
        ):
            return float(k)
