"""Each sensor's share of the slow (bias-like) residual error, for the weighting variance (fusion eqs. (9)-(10))."""
from __future__ import annotations

from typing import Sequence


class SlowError:
    """Each sensor's share ``s_k²`` of the slow (bias-like) error, per channel, for the weighting variance
    ``u_k² = white_k + s_k²``. Second differences see only the white part of a sensor's error; what is
    left of its turn-on bias after the relative offsets, its bias walk since, scale and misalignment errors
    times the motion are slow, and with the white part averaged away by an estimator they are what sets
    the attitude error. They show in the pairwise residuals y_i − y_j low-passed over ``lp_s``: their mean
    square (running mean at start, then ``tau_s``) is M_ij = s_i² + s_j² for independent errors. Two
    sensors share it equally; three or more split it by the pairs (three-cornered hat,
    s_i² = mean over pairs j, l of (M_ij + M_il − M_jl)/2, at least 0), so a drifting one stands out,
    except on the ``pooled`` channels, where each gets the mean share (mean M_ij / 2)."""

    __slots__ = ("nch", "lp_s", "tau_s", "lp", "ms", "cnt", "pooled")

    def __init__(self, nch: int, lp_s: float, tau_s: float, pooled: Sequence[int] = ()) -> None:
        self.nch = nch
        self.pooled = tuple(pooled)
        self.lp_s = lp_s
        self.tau_s = tau_s
        self.lp: dict[tuple[int, int], list[float]] = {}
        self.ms: dict[tuple[int, int], list[float]] = {}
        self.cnt: dict[tuple[int, int], int] = {}

    def _pair(self, key: tuple[int, int], yi: Sequence[float], yj: Sequence[float], kl: float,
              km: float) -> list[float] | None:
        """Low-pass one pair's residual y_i − y_j and update its mean square M_ij (None before it has one)."""
        nch = self.nch
        lp = self.lp.get(key)
        if lp is None:
            self.lp[key] = [yi[c] - yj[c] for c in range(nch)]
            return None
        for c in range(nch):
            lp[c] += kl * ((yi[c] - yj[c]) - lp[c])
        cnt = self.cnt.get(key, 0) + 1
        self.cnt[key] = cnt
        m = self.ms.get(key)
        if m is None:
            self.ms[key] = m = [u * u for u in lp]
            return m
        g = 1.0 / cnt if 1.0 / cnt > km else km
        for c in range(nch):
            m[c] += g * (lp[c] * lp[c] - m[c])
        return m

    def update(self, ks: Sequence[int], ys: Sequence[Sequence[float]], dt_s: float) -> list[list[float] | None]:
        """One step for sensors ``ks`` (values ``ys``, the same offset-corrected frame), ``dt_s`` since the
        last step; returns each one's shares (None until its pairs have a mean square)."""
        nch = self.nch
        kl = dt_s / (self.lp_s + dt_s)
        km = dt_s / self.tau_s
        n = len(ks)
        m: list[float] | None = None
        for x in range(n):
            for z in range(x + 1, n):
                i, j = (x, z) if ks[x] < ks[z] else (z, x)
                m = self._pair((ks[i], ks[j]), ys[i], ys[j], kl, km)
        if n == 2:
            if m is None:
                return [None, None]
            sh = [0.5 * u for u in m]
            return [sh, list(sh)]
        ms = self.ms
        out: list[list[float] | None] = []
        for x in range(n):
            k = ks[x]
            others = [o for o in ks if o != k]
            acc = [0.0] * nch
            npair = 0
            for y in range(len(others)):
                for o2 in others[y + 1:]:
                    o1 = others[y]
                    m1 = ms.get((min(k, o1), max(k, o1)))
                    m2 = ms.get((min(k, o2), max(k, o2)))
                    m12 = ms.get((min(o1, o2), max(o1, o2)))
                    if m1 is None or m2 is None or m12 is None:
                        continue
                    for c in range(nch):
                        acc[c] += 0.5 * (m1[c] + m2[c] - m12[c])
                    npair += 1
            out.append([(u / npair if u > 0.0 else 0.0) for u in acc] if npair else None)
        if self.pooled:
            mine = [m for key, m in ms.items() if key[0] in ks and key[1] in ks]
            for c in self.pooled:
                sc = 0.5 * sum(m[c] for m in mine) / len(mine) if mine else 0.0
                for o in out:
                    if o is not None:
                        o[c] = sc
        return out
