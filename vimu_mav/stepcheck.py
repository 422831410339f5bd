"""Which of two IMUs made a step: each one's own series against its own prediction at the step's epoch.

Two IMUs on one rigid board see the same motion, vibration included; a bias step is in one of them only.
Where their disagreement ``d = y_a − y_b`` steps, the faulty IMU's own series jumps by the step and the
healthy one's goes on as its recent past predicts, however the vehicle moves: a landing's deceleration,
common to both, is smooth at the scale of a sample, and motor vibration is periodic. Each IMU's channels
are predicted by an autoregressive model AR(p) with a constant, fitted by least squares on its own
``fit_s`` before the step; its score is the sum over the channels of the squared one-step innovations at
the step's epoch and the next one, in units of that fit's residual variance. A healthy IMU's score is
about χ²(2·channels); the faulty one's holds (step/σ)². The step's epoch is the one that best splits
``d`` into two means (least squares, within the last ``search_s``, each channel over its own noise).

This is evidence of one sensor's own behaviour, read at one epoch. There is no test where the best split
is at the window's start (a disagreement that grows: a ramp, a drift), where the epochs around the step
or in the fit are not evenly spaced (an IMU absent or its reading repeated: the callers push None), or
where the two innovations at the step's epoch do not differ by the disagreement's step in the mean
(something else jumped there). Where the vibration is not predictable at the sampling rate both
residual variances are large and the scores small. Callers decide by a ratio and a floor
(:meth:`vimu_mav.attribution.TwoImuAttribution._step_decisive`). Pure computation, no I/O: numpy on the
decision's epoch only; each epoch just appends references to the aligned samples.
"""
from __future__ import annotations

from collections import deque
from typing import NamedTuple, Sequence

import numpy as np


# the largest χ² (three channels) of the innovations' difference at the step's epoch against the
# disagreement's step in the mean for the test to stand: χ²(3) exceeds 25 with a chance of 1.7e-5
CONSISTENCY_MAX = 25.0


class StepScores(NamedTuple):
    """The step test of a pair of IMUs: their scores (dimensionless, χ²-like; larger = that IMU's own
    series jumped) and the step's epoch (µs, the epoch clock)."""

    scores: tuple[float, float]
    t_step_us: int


class StepHistory:
    """The last ``span_s`` of the aligned body samples of every IMU (``[gx, gy, gz, ax, ay, az]``, rad/s and
    m/s², body FRD, before the fusion's offsets; None where an IMU had no fresh reading that epoch), and
    the step test on them."""

    __slots__ = ("span_us", "_rows", "consistency")

    def __init__(self, span_s: float) -> None:
        self.span_us = int(span_s * 1e6)
        self._rows: deque[tuple[int, tuple[Sequence[float] | None, ...]]] = deque()
        self.consistency = float("nan")   # the last test's consistency χ² (see scores)

    def push(self, t_us: int, ys: Sequence[Sequence[float] | None]) -> None:
        """Append one epoch (the samples are kept by reference: callers must not modify them later)."""
        rows = self._rows
        if rows and t_us < rows[-1][0]:
            rows.clear()             # the epoch clock went back (a board reset): a new history
        rows.append((t_us, tuple(ys)))
        lim = t_us - self.span_us
        while rows[0][0] < lim:
            rows.popleft()

    def scores(self, a: int, b: int, channels: slice, fit_s: float, search_s: float, order: int,
               var_floor: float) -> StepScores | None:
        """The step test of IMUs ``a`` and ``b`` on ``channels`` of the samples (``slice(0, 3)`` gyro,
        ``slice(3, 6)`` accelerometer), each fit's residual variance at least ``var_floor`` (the readings'
        quantisation, LSB²/12, in the channels' units squared: a still, coarse reading fits exactly): None
        until both have ``fit_s`` of samples before a candidate step and a few after it."""
        rows = [(t, ys[a], ys[b]) for t, ys in self._rows if ys[a] is not None and ys[b] is not None]
        n = len(rows)
        if n < 8:
            return None
        t = np.fromiter((r[0] for r in rows), dtype=np.int64, count=n)
        ya = np.array([r[1][channels] for r in rows], dtype=float)
        yb = np.array([r[2][channels] for r in rows], dtype=float)
        # the fit's length in epochs, from the epochs' own spacing
        period_us = max(float(np.median(np.diff(t))), 1.0)
        n_fit = int(round(fit_s * 1e6 / period_us))
        n_search = int(round(search_s * 1e6 / period_us))
        first = max(n_fit, n - n_search)
        last = n - 3                     # at least 3 epochs after the step
        if n_fit < 4 * (order + 1) or first > last:
            return None
        # an AR model holds on evenly spaced samples only: vibration near the Nyquist frequency changes
        # its phase across an epoch left out (one IMU absent), as much as a step would
        dt = np.diff(t)
        regular = np.concatenate([[False], np.abs(dt - period_us) <= 0.25 * period_us])
        cont = contiguous(regular, order)
        ok = cont[first:last + 1] & cont[first + 1:last + 2]
        if not ok.any():
            return None
        k = locate_step(ya - yb, first, last, n_fit, ok)
        if k <= first + 1:
            # the best split at the window's start: a disagreement that grows (a ramp, a drift) rather
            # than one that steps, whose split is best where the window lets it begin
            return None
        ia = innovations(ya, k, n_fit, order, var_floor, cont)
        ib = innovations(yb, k, n_fit, order, var_floor, cont)
        if ia is None or ib is None:
            return None
        # the jump at the step's epoch must be the step: the two innovations there differ by the
        # disagreement's step in the mean (one IMU stepped by it, the other by nothing), within their
        # noise and that mean's; else something else happened there (a chip sample skipped unseen: the
        # vibration's phase jumps in one series), and the scores would compare that, not the step
        d = ya - yb
        before, after = d[k - n_fit:k], d[k:]
        step = after.mean(axis=0) - before.mean(axis=0)
        var_step = before.var(axis=0) * (1.0 / len(before) + 1.0 / len(after))
        r = (ia[0][0] - ib[0][0]) - step
        self.consistency = float(np.sum(r * r / (ia[1] + ib[1] + var_step)))
        if self.consistency > CONSISTENCY_MAX:
            return None
        return StepScores((_score(ia), _score(ib)), int(t[k]))


def contiguous(regular: np.ndarray, order: int) -> np.ndarray:
    """Per sample i: whether samples i − ``order`` … i are evenly spaced (``regular[j]``: the spacing from
    sample j − 1 to j is the period), so that an AR(``order``) model can predict sample i."""
    bad = np.concatenate([[0], np.cumsum(~regular)])
    i = np.arange(len(regular))
    lo = np.maximum(i - order + 1, 0)
    return (bad[i + 1] - bad[lo] == 0) & (i >= order)


def locate_step(d: np.ndarray, first: int, last: int, n_fit: int, ok: np.ndarray | None = None) -> int:
    """The epoch ``k`` in [``first``, ``last``] (where ``ok[k − first]``, if given) that best splits the
    disagreement ``d`` (epochs × channels) into a mean over the ``n_fit`` epochs before it and one from
    it on: the largest w·Σ_c (m₂ − m₁)²_c / σ²_c, w = n₁n₂ / (n₁ + n₂) (least squares for one step in
    the mean), each channel weighted by its own noise: σ²_c from the median square of its first
    differences, which one step barely moves (two chips read a vibration at different instants: along
    its axis their difference swings by 1 m/s² from one epoch to the next, and unweighted that channel
    placed the step two epochs late)."""
    n = len(d)
    dd = np.diff(d, axis=0)
    var = np.maximum(np.median(dd * dd, axis=0) / 0.4549, 1e-12)   # χ²(1) median: 0.4549
    cs = np.vstack([np.zeros((1, d.shape[1])), np.cumsum(d, axis=0)])
    c = np.arange(first, last + 1)
    lo = np.maximum(c - n_fit, 0)
    m1 = (cs[c] - cs[lo]) / (c - lo)[:, None]
    m2 = (cs[n] - cs[c]) / (n - c)[:, None]
    w = (c - lo) * (n - c) / (n - lo)
    split = w * np.sum((m2 - m1) ** 2 / var, axis=1)
    if ok is not None:
        split = np.where(ok, split, -1.0)
    return int(c[int(np.argmax(split))])


def innovations(y: np.ndarray, k: int, n_fit: int, order: int, var_floor: float,
                cont: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """The one-step innovations of ``y`` (epochs × channels) at epochs ``k`` and ``k`` + 1 (rows) per
    channel, of an AR(``order``) model with a constant fitted by least squares on the ``n_fit`` epochs
    before ``k``, and each channel's fit residual variance (at least ``var_floor``). ``cont``
    (:func:`contiguous`): the fit uses only the samples it holds; None where ``k`` or ``k`` + 1 is not
    predictable or fewer than 3 × (``order`` + 1) samples remain for the fit."""
    idx = np.arange(k - n_fit + order, k)
    if cont is not None:
        if not (cont[k] and cont[k + 1]):
            return None
        idx = idx[cont[idx]]
    if len(idx) < 3 * (order + 1):
        return None
    nch = y.shape[1]
    X = np.empty((len(idx), order + 1))
    X[:, order] = 1.0                       # the constant; columns 0..p-1: the p previous values
    e = np.empty((2, nch))
    var = np.empty(nch)
    for ch in range(nch):
        s = y[:, ch]
        for i in range(order):
            X[:, i] = s[idx - 1 - i]
        coef, *_ = np.linalg.lstsq(X, s[idx], rcond=None)
        res = s[idx] - X @ coef
        var[ch] = max(float(np.mean(res * res)), var_floor)
        for row, j in enumerate((k, k + 1)):
            e[row, ch] = s[j] - np.dot(s[j - order:j][::-1], coef[:order]) - coef[order]
    return e, var


def _score(inn: tuple[np.ndarray, np.ndarray]) -> float:
    e, var = inn
    return float(np.sum(e * e / var))


def innovation_score(y: np.ndarray, k: int, n_fit: int, order: int, var_floor: float,
                     cont: np.ndarray | None = None) -> float | None:
    """Σ over the channels of ``y`` of the squared one-step innovations at epochs ``k`` and ``k`` + 1
    (:func:`innovations`), each over its channel's fit residual variance: for a series the model fits,
    about χ²(2 × channels); a step of size s at ``k`` adds about (s/σ)² per channel."""
    inn = innovations(y, k, n_fit, order, var_floor, cont)
    return None if inn is None else _score(inn)
