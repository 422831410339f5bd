"""Small 3-vector and statistics helpers of the fusion modules: pure functions on plain floats. On the
per-epoch path numpy's call overhead outweighs a 3-vector's arithmetic: the length of one takes 0.2 µs here,
``numpy.linalg.norm`` 1.7 µs (``python -m timeit``)."""
from __future__ import annotations

import math
from typing import Sequence


def mean3(vs: Sequence[Sequence[float]]) -> list[float]:
    """Component-wise mean of 3-vectors, ``sum(v[c] for v in vs) / len(vs)``; for two vectors without the
    generators, with the same rounding (``sum`` starts from 0: ``0.0 + a + b``)."""
    n = len(vs)
    if n == 2:
        a, b = vs
        return [(0.0 + a[0] + b[0]) / n, (0.0 + a[1] + b[1]) / n, (0.0 + a[2] + b[2]) / n]
    return [sum(v[c] for v in vs) / n for c in range(3)]


def norm3(a: float, b: float, c: float) -> float:
    return math.sqrt(a * a + b * b + c * c)


def dead_norm3(x: Sequence[float], dz: Sequence[float]) -> float:
    """Length of ``x`` with a dead zone ``dz`` taken off each axis: |(max(0, |x_c| − dz_c))_c|."""
    s = 0.0
    for c in range(3):
        e = abs(x[c]) - dz[c]
        if e > 0.0:
            s += e * e
    return math.sqrt(s)


def unit3(v: Sequence[float]) -> list[float] | None:
    n = norm3(v[0], v[1], v[2])
    return [v[0] / n, v[1] / n, v[2] / n] if n > 0.0 else None


def _turn(x: float, y: float, z: float, wx: float, wy: float, wz: float,
          dt: float) -> tuple[float, float, float, float]:
    """v − dt·(ω × v) for v = (x, y, z), and its length: a vector fixed in NED, ``dt`` later in the body."""
    nx = x - dt * (wy * z - wz * y)
    ny = y - dt * (wz * x - wx * z)
    nz = z - dt * (wx * y - wy * x)
    return nx, ny, nz, math.sqrt(nx * nx + ny * ny + nz * nz)


def propagate_dir(v: list[float], wx: float, wy: float, wz: float, dt: float) -> None:
    """A direction fixed in NED seen from the body: dv/dt = −ω × v (in place, renormalised)."""
    nx, ny, nz, n = _turn(v[0], v[1], v[2], wx, wy, wz, dt)
    v[0], v[1], v[2] = nx / n, ny / n, nz / n


def carry_vec(v: Sequence[float], wx: float, wy: float, wz: float, dt: float) -> tuple[float, float, float]:
    """A vector fixed in NED seen from the body ``dt`` later: v − dt·(ω × v), its length kept."""
    x, y, z = v[0], v[1], v[2]
    nx, ny, nz, n = _turn(x, y, z, wx, wy, wz, dt)
    k = math.sqrt(x * x + y * y + z * z) / n if n > 0.0 else 1.0
    return (nx * k, ny * k, nz * k)


def ewma_winsorised(D: list[float], dd: list[float], a: float) -> list[float]:
    """D + a·(min(dd²/6, 9D) − D) per channel: winsorised running variance of second differences."""
    b = 1.0 - a
    a6 = a * (1.0 / 6.0)
    a9 = 9.0 * a
    return [(b * d + (a6 * e * e if e * e < 54.0 * d else a9 * d)) for d, e in zip(D, dd)]


def median(vals: list[float]) -> float:
    s = sorted(vals)
    n = len(s)
    m = n // 2
    return s[m] if n % 2 else 0.5 * (s[m - 1] + s[m])
