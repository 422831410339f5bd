"""Inverse-variance weighting, paper eqs. (9)-(10), as pure functions: the weight cap's water filling, and the
output-level fusion of per-IMU vectors and attitudes (the paper's Figs. 6 and 8)."""
from __future__ import annotations

import math
from typing import Sequence

from .samples import Quat, Vec3

NAN3: Vec3 = (math.nan, math.nan, math.nan)


def cap_weights(w: list[float], cap: float, ramp: Sequence[float]) -> list[float]:
    """Clip weights at ``cap`` and give the excess to the others in proportion (water filling)."""
    w = list(w)
    n = len(w)
    for _ in range(n):
        over = [i for i in range(n) if w[i] > cap + 1e-12]
        if not over:
            break
        excess = sum(w[i] - cap for i in over)
        for i in over:
            w[i] = cap
        free = [i for i in range(n) if w[i] < cap and ramp[i] > 0.0]
        tot = sum(w[i] for i in free)
        if not free:
            break
        for i in free:
            w[i] += excess * (w[i] / tot if tot > 0.0 else 1.0 / len(free))
    s = sum(w)
    return [x / s for x in w]


def fuse_vectors(vecs: Sequence[Sequence[float] | None], variances: Sequence[Sequence[float] | None] | None,
                 weights: Sequence[float] | None = None) -> tuple[Vec3, Vec3]:
    """Per-axis inverse-variance fusion, eqs. (9)–(10), of per-IMU vectors (e.g. positions, NED m).

    ``variances`` per vector and axis (None: equal); ``weights`` a health mask/share (0 drops a vector).
    Returns the fused vector and its variance 1/Γ (NaN where unknown)."""
    idx = [i for i, v in enumerate(vecs) if v is not None and (weights is None or weights[i] > 0.0)]
    if not idx:
        raise ValueError("no vector to fuse")
    out = [0.0, 0.0, 0.0]
    var = [math.nan] * 3
    for c in range(3):
        inv = []
        for i in idx:
            u = variances[i][c] if variances is not None and variances[i] is not None else math.nan
            h = 1.0 if weights is None else weights[i]
            inv.append(h / u if u == u and u > 0.0 else h)
        G = sum(inv)
        out[c] = sum(w * vecs[i][c] for w, i in zip(inv, idx)) / G
        if variances is not None and all(variances[i] is not None and variances[i][c] == variances[i][c]
                                         for i in idx) and weights is None:
            var[c] = 1.0 / G
    return (out[0], out[1], out[2]), (var[0], var[1], var[2])


def fuse_attitudes(quats: Sequence[Sequence[float] | None], att_vars: Sequence[Sequence[float] | None] | None,
                   weights: Sequence[float] | None = None) -> tuple[Quat, Vec3]:
    """Weighted mean of unit quaternions (sign-aligned to the first, normalised): eq. (9) applied to
    nearby attitudes, weights ∝ 1/mean attitude variance (or equal), masked by ``weights``."""
    idx = [i for i, q in enumerate(quats) if q is not None and (weights is None or weights[i] > 0.0)]
    if not idx:
        raise ValueError("no attitude to fuse")
    q0 = quats[idx[0]]
    acc = [0.0, 0.0, 0.0, 0.0]
    G = 0.0
    vsum = [0.0, 0.0, 0.0]
    known = att_vars is not None
    for i in idx:
        q = quats[i]
        v = att_vars[i] if att_vars is not None else None
        m = sum(v) / 3.0 if v is not None and all(x == x for x in v) else math.nan
        if m != m or m <= 0.0:
            known = False
            inv = 1.0
        else:
            inv = 1.0 / m
        if weights is not None:
            inv *= weights[i]
        s = 1.0 if q0[0] * q[0] + q0[1] * q[1] + q0[2] * q[2] + q0[3] * q[3] >= 0.0 else -1.0
        for c in range(4):
            acc[c] += inv * s * q[c]
        G += inv
        if v is not None:
            for c in range(3):
                vsum[c] += inv * inv * v[c]
    n = math.sqrt(sum(x * x for x in acc))
    q = tuple(x / n for x in acc)
    if q[0] < 0.0:
        q = tuple(-x for x in q)
    var = tuple(x / (G * G) for x in vsum) if known else NAN3
    return q, var  # type: ignore[return-value]
