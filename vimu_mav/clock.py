"""Board time → host time: a drift-tracking lower-envelope estimator.

Model: a frame stamped ``t_board`` by the board arrives at host time

    t_rx = t_host(t_board) + d,    t_host(t_board) = h0 + (1 + skew) · t_board,    d ≥ d_min ≥ 0

with a jittery, heavy-tailed receive delay ``d`` (USB CDC 1 ms frames, OS scheduling) and a crystal
``skew`` of tens of ppm. The estimator tracks the *lower envelope* ``h0 + d_min + (1 + skew) t_board``:

1. observations are reduced to one minimum of ``r = t_rx − t_board`` per ``bin_s`` of board time
   (a delay minimum is the only robust statistic of a one-sided distribution);
2. the skew is the slope of the lower convex hull of the last ``window_s`` of bin minima at their mean
   time (the linear programme of Moon, Skelly & Towsley 1999: the line under all points closest to
   them); stalls lie above the hull and do not move it. The line is then lowered to pass through the
   lowest bin minimum, so that it lies under every observation (the envelope property);
3. an observation below the line lowers it at once (new evidence of a shorter delay);
4. an observation more than ``step_s`` below the line, or ``step_confirm_s`` of bins all more than
   ``step_s`` above it, means the host clock or the board time base stepped: the estimator restarts.

``host_s`` is non-decreasing for non-decreasing board times (a monotonic guard absorbs the small
backward corrections of step 3; it is released only on a detected host-clock step). Pure computation:
all times come from the arguments, nothing reads a clock.
"""
from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class ClockParams:
    """Tuning of :class:`ClockEstimator` (seconds, ppm)."""

    bin_s: float = 0.25          # board time per envelope point
    window_s: float = 60.0       # history of the skew fit (long: USB 1 ms frames make the envelope a
                                 # sawtooth of period 1 ms / skew; the hull needs its lower teeth)
    min_bins_for_skew: int = 4   # below this, skew is assumed 0 (nominal rate)
    max_skew_ppm: float = 1000.0  # |skew| beyond this is clamped (no real crystal is that far off)
    step_s: float = 0.05         # residual beyond which a clock step is suspected
    step_confirm_s: float = 1.0  # a positive step must persist this long (longer than an OS stall)
    latency_s: float = 0.0       # known fixed transport delay d_min, subtracted from the envelope


class ClockEstimator:
    """Maps board time (µs, 64-bit unwrapped) to host time (s) from (t_board_us, t_host_rx_s) pairs."""

    def __init__(self, params: ClockParams | None = None) -> None:
        self.p = params or ClockParams()
        self.resets = 0              # restarts after a detected step
        self.rebases = 0             # explicit board resets
        self.observations = 0
        self._last_out: float | None = None
        self._last_tb: int | None = None
        self._start()

    # -- public API --------------------------------------------------------------------------------
    def observe(self, t_board_us: int, t_host_rx_s: float) -> None:
        """Add one receive observation: the frame stamped ``t_board_us`` arrived at ``t_host_rx_s``."""
        self.observations += 1
        if self._t0b is None:
            self._t0b = t_board_us
            self._t0h = t_host_rx_s
        x = (t_board_us - self._t0b) * 1e-6
        r = (t_host_rx_s - self._t0h) - x
        if self._fitted:
            res = r - (self._a + self._b * x)
            if res < -self.p.step_s:
                log.warning("clock: host/board time stepped by %.3f s; restarting the estimator", res)
                self._restart(t_board_us, t_host_rx_s, release_guard=True)
                return
        k = math.floor(x / self.p.bin_s)
        if self._bin_k is None:
            self._bin_k = k
        if k != self._bin_k:
            self._close_bin()
            self._bin_k = k
            self._bin_x = x
            self._bin_r = r
        elif r < self._bin_r:
            self._bin_x = x
            self._bin_r = r
        if not self._fitted or r < self._a + self._b * x:
            self._lower_to(x, r)

    def host_s(self, t_board_us: int) -> float | None:
        """Host time of board time ``t_board_us``; None before the first observation."""
        if self._t0b is None:
            return None
        x = (t_board_us - self._t0b) * 1e-6
        est = self._t0h + x + self._a + self._b * x - self.p.latency_s
        if self._last_out is not None and self._last_tb is not None:
            if t_board_us >= self._last_tb:
                est = max(est, self._last_out)
            else:
                return min(est, self._last_out)
        self._last_out = est
        self._last_tb = t_board_us
        return est

    def map(self, t_board_us: int, t_host_rx_s: float | None) -> float | None:
        """``observe`` (when a receive time is known) then ``host_s``: the usual call per sample."""
        if t_host_rx_s is not None:
            self.observe(t_board_us, t_host_rx_s)
        return self.host_s(t_board_us)

    def rebase(self) -> None:
        """The board's time base restarted (board reset): forget the history, keep output monotonic."""
        self.rebases += 1
        self._start()

    @property
    def skew_ppm(self) -> float:
        """d(host time)/d(board time) − 1 in ppm: about −x for a board crystal running x ppm fast."""
        return self._b * 1e6

    @property
    def ready(self) -> bool:
        """True once the skew is estimated from at least ``min_bins_for_skew`` envelope points."""
        return len(self._bins) >= self.p.min_bins_for_skew

    # -- internals -----------------------------------------------------------------------------------
    def _start(self) -> None:
        self._t0b: int | None = None
        self._t0h = 0.0
        self._bins: deque[tuple[float, float]] = deque(maxlen=max(2, int(self.p.window_s / self.p.bin_s)))
        self._bin_k: int | None = None
        self._bin_x = 0.0
        self._bin_r = math.inf
        self._a = 0.0
        self._b = 0.0
        self._fitted = False
        self._high_bins = 0

    def _restart(self, t_board_us: int, t_host_rx_s: float, release_guard: bool) -> None:
        self.resets += 1
        if release_guard:
            self._last_out = None
            self._last_tb = None
        self._start()
        self.observations -= 1
        self.observe(t_board_us, t_host_rx_s)

    def _lower_to(self, x: float, r: float) -> None:
        self._a = r - self._b * x
        self._fitted = True

    def _close_bin(self) -> None:
        x, r = self._bin_x, self._bin_r
        if math.isinf(r):
            return
        p = self.p
        if self._fitted and len(self._bins) >= p.min_bins_for_skew:
            if r - (self._a + self._b * x) > p.step_s:
                self._high_bins += 1
                if self._high_bins * p.bin_s >= p.step_confirm_s:
                    log.warning("clock: receive times jumped forward for %.1f s; restarting the estimator",
                                self._high_bins * p.bin_s)
                    self._restart_from_bin(x, r)
                return
            self._high_bins = 0
        self._bins.append((x, r))
        self._fit()

    def _restart_from_bin(self, x: float, r: float) -> None:
        t0b, t0h = self._t0b, self._t0h
        self.resets += 1
        self._start()
        self._t0b = t0b
        self._t0h = t0h
        self._bins.append((x, r))
        self._lower_to(x, r)

    def _fit(self) -> None:
        pts = list(self._bins)
        p = self.p
        b = 0.0
        if len(pts) >= p.min_bins_for_skew:
            lim = p.max_skew_ppm * 1e-6
            b = min(max(envelope_slope(pts), -lim), lim)
        if not math.isinf(self._bin_r):
            pts.append((self._bin_x, self._bin_r))
        self._b = b
        self._a = min(ri - b * xi for xi, ri in pts)
        self._fitted = True


def envelope_slope(pts: list[tuple[float, float]]) -> float:
    """Slope of the line under all points (sorted by x) minimising the summed vertical distance.

    The linear programme of Moon, Skelly & Towsley (1999) for one-way delay skew: its solution is the edge
    of the lower convex hull that spans the mean of x. Stalls (points far above) do not move it.
    """
    hull: list[tuple[float, float]] = []
    for q in pts:
        while len(hull) >= 2:
            (x1, y1), (x2, y2) = hull[-2], hull[-1]
            if (x2 - x1) * (q[1] - y1) - (y2 - y1) * (q[0] - x1) <= 0.0:
                hull.pop()            # hull[-1] lies on or above the chord hull[-2] -> q
            else:
                break
        hull.append(q)
    mx = sum(x for x, _ in pts) / len(pts)
    for (x1, y1), (x2, y2) in zip(hull, hull[1:]):
        if x1 <= mx <= x2 and x2 > x1:
            return (y2 - y1) / (x2 - x1)
    return 0.0
