"""Broadband noise floor of one IMU from short-time spectra (evidence for the noise blow-up test).

On a rigid board, vibration and manoeuvres reach every IMU alike and are narrowband: motor and propeller
lines, aliased near Nyquist by a 100 Hz chip, and low-frequency motion. Sampled at unsynchronised chip
instants, the vibration does not cancel in the difference of two IMUs, and a second-difference noise
estimate (fusion.py) is dominated by it: ×10 white noise on one BNO055 then raises its power by a few
per cent only. A noise blow-up is white, though: it lifts *every* frequency bin of that IMU's spectrum,
the vibration lines only a few. So the test compares noise floors, each a low quantile over frequency of
the IMU's own averaged power spectrum (the minimum-statistics idea of noise estimation in speech
processing), which the narrow lines do not reach.

Per IMU and sensor group (gyro, accel): blocks of ``block`` fresh samples, hop ``block/2``, each axis
detrended (mean and slope: the manoeuvre within the block) and Hann-windowed; the periodogram
``|X_j|² / Σw²`` is summed over the three axes, each bin's median over the last ``spectra`` blocks is
taken, and the floor is the ``quantile`` of those medians over the bins 2 … block/2 − 1 (DC, the slope's
bin and Nyquist left out). White noise of variance σ² per axis gives every bin an expected 3σ², so the
floor is a (low-biased) white-noise variance in (unit)², blind to lines.

The median over blocks, rather than an average, is for the chips' own clocks: a BNO055 whose oscillator
runs faster than the board polls it loses a sample now and then (the register holds only the latest),
unseen by the host. The vibration line then jumps in phase within a block and leaks into every bin of
that block and the one overlapping it; the median of five ignores two such blocks. Where the host can
see the irregularity, the caller starts a new block (:meth:`NoiseFloor.reset`): where the gap between
two fresh samples exceeds 1.5 of the chip's period, and for a chip polled at its own rate also after a
repeated sample (a chip slower than the poll, or poll jitter near its sample instant) and after a bus
stall longer than 1.5 periods (fusion.py). The repeats of a chip polled faster than its ODR are no gap:
its fresh samples are its own regular sequence.

Parameters, state and update are separate, as in VQF; pure computation, no I/O.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = ["NoiseFloorParams", "NoiseFloor"]


@dataclass(frozen=True)
class NoiseFloorParams:
    """``block`` [24] samples per spectrum (0.24 s at 100 Hz, 4.2 Hz bins), a new one every ``block/2``;
    ``spectra`` [5] blocks whose per-bin median is taken; ``quantile`` [0.25] of the bins taken as the
    floor."""

    block: int = 24
    spectra: int = 5
    quantile: float = 0.25

    def __post_init__(self) -> None:
        if not (isinstance(self.block, int) and self.block >= 16 and self.block % 2 == 0):
            raise ValueError("block must be an even integer >= 16")
        if not (isinstance(self.spectra, int) and self.spectra >= 1):
            raise ValueError("spectra must be an integer >= 1")
        if not 0.0 <= self.quantile <= 1.0:
            raise ValueError("quantile must be within [0, 1]")


class NoiseFloor:
    """Noise floors of the channel groups of one sample stream (default: gyro 0–2, accel 3–5).

    ``update(v)`` takes one fresh sample and returns True when a new spectrum changed :attr:`floors`
    (NaN before the first) and :attr:`recent`; ``n`` counts the spectra so far; ``reset()`` after a gap (a
    block must be contiguous).

    :attr:`recent` is the smaller of two single spectra's floors, the newest one's and the one's two
    before it, the latest two blocks that do not overlap (NaN before the third spectrum). A white blow-up
    lifts both once it has lasted a block and a half; a step in the signal (a bias fault) lifts only the
    two overlapping blocks it lies in, and with two blocks a lost chip sample had disturbed just before,
    it lifted the median of five too (flight seed 1, a 5 °/s gyro step, excluded as noise in 0.21 s).
    """

    __slots__ = ("params", "groups", "floors", "n", "_buf", "_since", "_ring", "_bq", "_recent", "_proj", "_norm",
                 "_lo", "_iq", "_G", "_N", "_hop")

    def __init__(self, params: NoiseFloorParams = NoiseFloorParams(),
                 groups: Sequence[Sequence[int]] = ((0, 1, 2), (3, 4, 5))) -> None:
        self.params = params
        self.groups = tuple(tuple(g) for g in groups)
        N = params.block
        t = np.arange(N, dtype=float)
        A = np.stack((np.ones(N), t - t.mean()), axis=1)
        # detrend and window in one matrix: x_w = diag(w) · (I − A (AᵀA)⁻¹ Aᵀ) · x
        win = 0.5 - 0.5 * np.cos(2.0 * math.pi * (t + 0.5) / N)
        self._proj = win[:, None] * (np.eye(N) - A @ np.linalg.solve(A.T @ A, A.T))
        self._norm = 1.0 / float(np.sum(win ** 2))
        n_ch = 1 + max(c for g in self.groups for c in g)
        self._G = np.zeros((n_ch, len(self.groups)))          # channel -> group sums, one product
        for j, g in enumerate(self.groups):
            self._G[list(g), j] = 1.0
        self._N, self._hop = N, N // 2
        self._lo = 2
        nb = N // 2 - self._lo             # bins 2 … N/2 − 1
        self._iq = min(nb - 1, int(params.quantile * (nb - 1) + 0.5))
        self.floors: tuple[float, ...] = tuple(math.nan for _ in self.groups)
        self._recent: tuple[float, ...] | None = self.floors     # (recent, made when asked for: None)
        self.n = 0                         # spectra taken so far
        self._buf: list[Sequence[float]] = []
        self._since = 0
        self._ring = np.zeros((params.spectra, nb, len(self.groups)))   # the last spectra, circular
        self._bq: list[np.ndarray] = []    # the last three spectra (bins × groups)

    def reset(self) -> None:
        """Forget the current block (a gap in the samples); the spectra already taken are kept."""
        self._buf = []
        self._since = 0

    def update(self, v: Sequence[float]) -> bool:
        buf = self._buf
        buf.append(v)
        N = self._N
        if len(buf) > N:
            del buf[0]
        self._since += 1
        if self._since < self._hop or len(buf) < N:
            return False
        self._since = 0
        x = self._proj @ np.asarray(buf, dtype=float)
        X = np.fft.rfft(x, axis=0)[self._lo:self._hop]
        ring = self._ring
        m = ring.shape[0]
        P = ring[self.n % m] = ((X.real ** 2 + X.imag ** 2) * self._norm) @ self._G
        self.n += 1
        bq = self._bq
        bq.append(P)
        if len(bq) > 3:
            del bq[0]
        if len(bq) == 3:
            self._recent = None
        iq = self._iq
        if self.n >= m:
            # per-bin median of the last m spectra (m odd: the middle order statistic)
            S = np.partition(ring, m // 2, axis=0)[m // 2] if m % 2 else np.median(ring, axis=0)
        else:
            S = np.median(ring[:self.n], axis=0)
        self.floors = tuple(float(f) for f in np.partition(S, iq, axis=0)[iq])
        return True

    @property
    def recent(self) -> tuple[float, ...]:
        """The smaller of the floors of the newest spectrum alone and of the one two before it, the latest
        two blocks that do not overlap (NaN before the third spectrum); made when asked for, which the
        noise test does only where the median floor has risen."""
        r = self._recent
        if r is None:
            bq = self._bq
            iq = self._iq
            lo = np.minimum(np.partition(bq[0], iq, axis=0)[iq], np.partition(bq[2], iq, axis=0)[iq])
            r = self._recent = tuple(float(f) for f in lo)
        return r
