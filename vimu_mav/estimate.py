"""``vimu-mav estimate``: run one IMU's estimator offline on a CSV or a BROAD ``.npz`` (I/O shell)."""
from __future__ import annotations

import numpy as np


def block_average(t_s: np.ndarray, arrays, rate_hz: float):
    """Average samples in consecutive blocks of 1/rate_hz seconds (bins floor((t - t0)·rate)).

    Returns (averaged arrays, index of the last input sample of every block): the average of a block is
    the measurement over that interval, so a filter fed it at dt = 1/rate describes the block's end.
    NaN rows (e.g. missing magnetometer) are left out of a block's mean; an all-NaN block stays NaN.
    """
    t = np.asarray(t_s, float)
    b = np.floor((t - t[0]) * rate_hz + 1e-9).astype(np.int64)
    starts = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
    last = np.r_[starts[1:] - 1, len(t) - 1]
    out = []
    for a in arrays:
        a = np.asarray(a, float)
        ok = np.isfinite(a)
        s = np.add.reduceat(np.where(ok, a, 0.0), starts, axis=0)
        c = np.add.reduceat(ok.astype(float), starts, axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            out.append(np.where(c > 0, s / np.maximum(c, 1), np.nan))
    return out, last
