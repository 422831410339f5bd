"""Velocity and position in NED by integrating linear acceleration, with zero-velocity updates (ZUPT).

Linear acceleration in NED from the specific force f (input frame) and the attitude q (input -> NED):

    a_ned = q f q* + (0, 0, g)          (at rest q f q* = (0, 0, -g))

ZUPT (the paper's rest test): the moving standard deviation of the accelerometer over ``window_s``,
σ = √(Σ_axes var(a_i)), stays under ``zupt_th_mps2`` for at least ``zupt_min_s``; then the velocity is
set to zero. At every ZUPT the local gravity magnitude and the residual acceleration in NED (tilt error and
accelerometer bias together) are re-estimated from the rest samples (the latest ``window_s`` count most)
and removed afterwards; when the velocity found at a ZUPT is not zero, the position is corrected by the
drift a linear velocity error would have caused (v·τ/2 over the τ since the previous ZUPT).

Threshold: the paper uses 0.05 m/s²; BROAD's rest noise is σ ≈ 0.09 m/s² (vector) so that finds no rest
there; the default 0.1 m/s² finds 93-96 % of BROAD's rest samples and none of its motion. A calibration
(:mod:`vimu_mav.calib`) measures the rest noise of the actual sensor and sets 1.25 × that.

Covariance (per axis, closed form since the last ZUPT at τ = 0, velocity known to σ_v0 there):
    var_v(τ) = σ_v0² + σ_b² τ² + q τ,    var_p(τ) = var_p(0) + σ_v0² τ² + σ_b² τ⁴ / 4 + q τ³ / 3
with q the white-noise PSD of the acceleration (rest noise² · dt) and σ_b the residual acceleration
uncertainty (g · tilt σ horizontally, accelerometer bias σ vertically). Positions are never corrected,
so their variance only grows. Pure computation: time comes from the samples.
"""
from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass
from operator import mul
from typing import Sequence

from .samples import NavState

log = logging.getLogger(__name__)

G0_MPS2 = 9.80665
Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]
_NAN3: Vec3 = (math.nan, math.nan, math.nan)     # att_var when the estimator gives none


@dataclass(frozen=True)
class NavParams:
    """ZUPT detector and covariance model (see the module docstring)."""

    zupt_th_mps2: float = 0.1
    window_s: float = 0.5
    zupt_min_s: float = 0.5
    acc_noise_mps2: float = 0.07        # white noise σ per sample (rest noise)
    acc_bias_mps2: float = 0.02         # residual accelerometer bias σ after a ZUPT
    tilt_sigma_rad: float = 0.5 * math.pi / 180.0   # used when the estimator gives no att_var
    zupt_vel_sigma_mps: float = 0.005
    learn_at_rest: bool = True          # re-estimate g and the NED residual acceleration at ZUPTs
    zupt_pos_correction: bool = True    # at a ZUPT, remove the position drift of a linear velocity drift
    # between ZUPTs rotate with the (bias-corrected) gyro from the attitude at the end of the rest, instead
    # of the estimator's attitude: its accelerometer corrections follow the very accelerations being
    # integrated, and the residual learned at rest stays valid only in the frame it was learned in.
    # Measured (bench/broad.py --nav): better on the simulator's 14 s circle, much worse on BROAD trial
    # 14 (motion phases of 21-32 s, where gyro-only tilt drifts), hence off by default
    free_inertial: bool = False
    # ... pulled towards the estimator's attitude with this time constant (s): gyro-only tilt error grows
    # with time, the estimator's stays bounded; the crossover is some seconds (0: estimator only)
    free_tau_s: float = 10.0


def linear_acc_ned(q: Sequence[float], f: Sequence[float], g_mps2: float = G0_MPS2) -> Vec3:
    """a_ned = q f q* + (0, 0, g): specific force (input frame) to linear acceleration in NED."""
    w, x, y, z = q
    fx, fy, fz = f
    tx = 2.0 * (y * fz - z * fy)
    ty = 2.0 * (z * fx - x * fz)
    tz = 2.0 * (x * fy - y * fx)
    return (fx + w * tx + y * tz - z * ty,
            fy + w * ty + z * tx - x * tz,
            fz + w * tz + x * ty - y * tx + g_mps2)


class MovingStd:
    """σ = √(Σ_i var(a_i)) over the last ``n`` vectors, O(1) per sample (running sums, re-summed every
    ``n`` pushes against rounding drift)."""

    __slots__ = ("n", "buf", "_sums", "_k")

    def __init__(self, n: int) -> None:
        self.n = max(2, n)
        self.buf: deque[tuple[float, float, float]] = deque()
        self._sums = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)      # Σx, Σy, Σz, Σx², Σy², Σz² over buf
        self._k = 0

    def push(self, a: Sequence[float]) -> float:
        """Add one sample; returns σ, or inf until the window is full."""
        buf = self.buf
        x, y, z = float(a[0]), float(a[1]), float(a[2])
        buf.append((x, y, z))
        sx, sy, sz, qx, qy, qz = self._sums
        sx += x
        sy += y
        sz += z
        qx += x * x
        qy += y * y
        qz += z * z
        n = self.n
        m = len(buf)
        if m > n:
            x, y, z = buf.popleft()
            m = n
            sx -= x
            sy -= y
            sz -= z
            qx -= x * x
            qy -= y * y
            qz -= z * z
        self._k += 1
        if self._k >= n:
            self._k = 0
            xs, ys, zs = zip(*buf)
            sx, sy, sz = sum(xs), sum(ys), sum(zs)
            qx, qy, qz = _sum_sq(xs), _sum_sq(ys), _sum_sq(zs)
        self._sums = (sx, sy, sz, qx, qy, qz)
        if m < n:
            return math.inf
        vx = qx / m - (sx / m) ** 2
        vy = qy / m - (sy / m) ** 2
        vz = qz / m - (sz / m) ** 2
        return math.sqrt((vx if vx > 0.0 else 0.0) + (vy if vy > 0.0 else 0.0) + (vz if vz > 0.0 else 0.0))


def _sum_sq(v: Sequence[float]) -> float:
    """Σ v_i², summed left to right as ``sum`` does."""
    return sum(map(mul, v, v))


class Navigator:
    """Strapdown velocity/position with ZUPT; :meth:`update` per sample returns a :class:`NavState`.

    ``params`` are read at construction (the covariance model's constants are derived from them once).
    """

    def __init__(self, params: NavParams | None = None) -> None:
        self.params = p = params or NavParams()
        self.reset_count = 0
        self._std: MovingStd | None = None
        self._dt = 0.0                    # the latest sample period (s): white-noise growth per step
        self._noise2 = p.acc_noise_mps2 ** 2        # σ_n² of one sample: q = σ_n² · dt
        self._bias2 = p.acc_bias_mps2 ** 2          # σ_b² vertically
        self._free = p.free_inertial and not p.free_tau_s <= 0.0     # (a NaN τ keeps it on)
        self._reset_state()

    def _reset_state(self) -> None:
        self.vel = [0.0, 0.0, 0.0]
        self.pos = [0.0, 0.0, 0.0]
        self.g_mps2 = G0_MPS2
        self.acc_res_ned = [0.0, 0.0, 0.0]
        self.rest = False
        self.zupt_count = 0
        self._below_s = 0.0
        self._tau_s = 0.0                 # time since the last ZUPT
        self._pos_var0 = [0.0, 0.0, 0.0]
        self._vel_var0 = 0.0
        self._rest_sum = [0.0, 0.0, 0.0, 0.0, 0]   # mean f_ned (3), mean |f|, n during the current rest
        self.sigma_mps2 = math.inf
        self._std = None
        self._q: tuple[float, float, float, float] | None = None

    def reset(self) -> None:
        """Re-initialise (counts as a reset in ``reset_counter``)."""
        self._reset_state()
        self.reset_count += 1

    def bridge(self, gap_s: float) -> None:
        """No sample for ``gap_s`` (a silence of the link the estimator bridged, pipeline.GapBridge): between
        ZUPTs the position goes on at the velocity before it (the acceleration over the gap is unknown) and
        the gap counts in the time since the last ZUPT, so the covariance grows with it; the free-inertial
        attitude takes the estimator's again at the next sample. At rest nothing moves."""
        if gap_s <= 0.0:
            return
        self._q = None
        if self.rest:
            return
        v = self.vel
        self.pos = [self.pos[0] + v[0] * gap_s, self.pos[1] + v[1] * gap_s, self.pos[2] + v[2] * gap_s]
        self._tau_s += gap_s

    @property
    def pos_var(self) -> Vec3:
        return self.covariance()[1]

    @property
    def vel_var(self) -> Vec3:
        return self.covariance()[0]

    def covariance(self, att_var: Sequence[float] | None = None) -> tuple[Vec3, Vec3]:
        """(velocity, position) variance per NED axis since the last ZUPT: white acceleration noise
        plus a constant acceleration error (tilt × g horizontally from ``att_var``, or from the parameters'
        ``tilt_sigma_rad`` without one; accelerometer bias)."""
        t = self._tau_s
        q = self._noise2 * self._dt
        sb_v2 = self._bias2
        if att_var is not None and math.isfinite(att_var[0]) and math.isfinite(att_var[1]):
            sb_h2 = self.g_mps2 ** 2 * 0.5 * (att_var[0] + att_var[1]) + sb_v2
        else:
            sb_h2 = (self.g_mps2 * self.params.tilt_sigma_rad) ** 2 + sb_v2
        v0 = self._vel_var0
        p0 = self._pos_var0
        qt = q * t
        vh = v0 + sb_h2 * t * t + qt
        vz = v0 + sb_v2 * t * t + qt
        a, c = v0 * t * t, q * t ** 3 / 3.0
        t4 = t ** 4
        bh, bz = sb_h2 * t4 / 4.0, sb_v2 * t4 / 4.0
        return (vh, vh, vz), (p0[0] + a + bh + c, p0[1] + a + bh + c, p0[2] + a + bz + c)

    def _free_attitude(self, q_nb: Sequence[float], gyr_rads: Sequence[float], gyr_bias_rads: Sequence[float],
                       dt_s: float) -> tuple[float, float, float, float]:
        """``free_inertial`` between ZUPTs: the previous attitude rotated by the bias-corrected gyro, pulled
        towards the estimator's ``q_nb`` with the time constant ``free_tau_s``."""
        wx = gyr_rads[0] - gyr_bias_rads[0]
        wy = gyr_rads[1] - gyr_bias_rads[1]
        wz = gyr_rads[2] - gyr_bias_rads[2]
        wn = math.sqrt(wx * wx + wy * wy + wz * wz)
        if wn > 1e-12:
            ha = 0.5 * wn * dt_s
            sk = math.sin(ha) / wn
            dw, dx, dy, dz = math.cos(ha), wx * sk, wy * sk, wz * sk
            w, x, y, z = self._q
            q = (w * dw - x * dx - y * dy - z * dz, w * dx + x * dw + y * dz - z * dy,
                 w * dy - x * dz + y * dw + z * dx, w * dz + x * dy - y * dx + z * dw)
        else:
            q = self._q
        # pull towards the estimator: q <- exp(k/2 · θ) ⊗ q with θ the rotation from q to q_nb
        k = dt_s / self.params.free_tau_s
        ew, ex, ey, ez = q_nb
        w, x, y, z = q                       # e = q_nb ⊗ q*
        rw = ew * w + ex * x + ey * y + ez * z
        rx = -ew * x + ex * w - ey * z + ez * y
        ry = -ew * y + ex * z + ey * w - ez * x
        rz = -ew * z - ex * y + ey * x + ez * w
        if rw < 0.0:
            rx, ry, rz = -rx, -ry, -rz
        cx, cy, cz = k * rx, k * ry, k * rz     # small-angle half-rotation vector
        q = (w - cx * x - cy * y - cz * z, x + cx * w + cy * z - cz * y,
             y - cx * z + cy * w + cz * x, z + cx * y - cy * x + cz * w)
        n = 1.0 / math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
        return (q[0] * n, q[1] * n, q[2] * n, q[3] * n)

    def update(self, t_us: int, q_nb: Sequence[float], acc_mps2: Sequence[float], dt_s: float,
               gyr_rads: Sequence[float] = (0.0, 0.0, 0.0), att_var: Sequence[float] | None = None,
               est_reset_count: int = 0, gyr_bias_rads: Sequence[float] = (0.0, 0.0, 0.0)) -> NavState:
        """One sample: attitude q_nb (input -> NED) from the estimator, specific force, rate and the
        estimator's gyro bias (input frame), period dt_s."""
        p = self.params
        self._dt = dt_s
        std = self._std
        if std is None:
            std = self._std = MovingStd(int(round(p.window_s / dt_s)))
        sigma = self.sigma_mps2 = std.push(acc_mps2)
        if sigma < p.zupt_th_mps2:
            self._below_s += dt_s
        else:
            self._below_s = 0.0
        was_rest = self.rest
        rest = self.rest = self._below_s >= p.zupt_min_s

        if rest or not self._free or self._q is None:
            q = tuple(q_nb)
        else:
            q = self._free_attitude(q_nb, gyr_rads, gyr_bias_rads, dt_s)
        self._q = q
        fx, fy, fz = linear_acc_ned(q, acc_mps2, 0.0)     # f in NED
        if rest:
            # ZUPT: velocity is zero; learn gravity and the residual acceleration from the rest samples
            rs = self._rest_sum
            if not was_rest:
                rs[:] = [0.0, 0.0, 0.0, 0.0, 0]
                self.zupt_count += 1
                if p.zupt_pos_correction and self._tau_s > 0.0:
                    # the velocity found at the ZUPT is the drift accumulated since the last one; for a
                    # constant acceleration error it grew linearly, so the position drifted by v·τ/2
                    for i in range(3):
                        self.pos[i] -= 0.5 * self.vel[i] * self._tau_s
                self._pos_var0 = list(self.covariance(att_var)[1])
            # running mean for the first window of the rest, then a first-order low-pass (τ = window_s):
            # the residual that counts is the one at the end of the rest, where the motion starts
            rs[4] += 1
            k = max(1.0 / rs[4], dt_s / p.window_s)
            fn = math.sqrt(acc_mps2[0] ** 2 + acc_mps2[1] ** 2 + acc_mps2[2] ** 2)
            rs[0] += k * (fx - rs[0])
            rs[1] += k * (fy - rs[1])
            rs[2] += k * (fz - rs[2])
            rs[3] += k * (fn - rs[3])
            if p.learn_at_rest:
                self.g_mps2 = rs[3]
                self.acc_res_ned = [rs[0], rs[1], rs[2] + self.g_mps2]
            self.vel = [0.0, 0.0, 0.0]
            self._tau_s = 0.0
            self._vel_var0 = p.zupt_vel_sigma_mps ** 2
            vel = (0.0, 0.0, 0.0)
            pos = tuple(self.pos)
        else:
            r = self.acc_res_ned
            ax, ay, az = fx - r[0], fy - r[1], fz + self.g_mps2 - r[2]
            vx, vy, vz = self.vel
            px, py, pz = self.pos
            px += (vx + 0.5 * ax * dt_s) * dt_s
            py += (vy + 0.5 * ay * dt_s) * dt_s
            pz += (vz + 0.5 * az * dt_s) * dt_s
            vx += ax * dt_s
            vy += ay * dt_s
            vz += az * dt_s
            self.pos = [px, py, pz]
            self.vel = [vx, vy, vz]
            self._tau_s += dt_s
            vel = (vx, vy, vz)
            pos = (px, py, pz)
        vel_var, pos_var = self.covariance(att_var)
        # positional, in field order (keyword arguments cost about 1 µs more per NavState)
        return NavState(int(t_us), tuple(q_nb), tuple(gyr_rads),              # t_us, q_nb, rate_body_rads
                        vel, pos,                                               # vel_ned_mps, pos_ned_m
                        tuple(att_var) if att_var is not None else _NAN3,       # att_var
                        vel_var, pos_var, rest,                                 # vel_var, pos_var, rest
                        self.reset_count + int(est_reset_count), self.zupt_count)   # reset_counter, zupt_count

