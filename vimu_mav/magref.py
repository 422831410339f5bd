"""Whether the fused magnetometer is a valid direction reference for the two-IMU gyro attribution."""
from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

from .samples import Vec3
from .vecmath import norm3, propagate_dir, unit3

if TYPE_CHECKING:
    from .fusion import FusionParams

log = logging.getLogger("vimu_mav.fusion")


class MagRefMonitor:
    """Whether the fused magnetometer is a valid *direction reference* for gyro attribution.

    The two-IMU gyro attribution propagates the field direction with each gyro and compares it with the
    measured one; that assumes the measured field is fixed in NED. An uncalibrated magnetometer measures
    ``R_bn·m_n + h`` with a hard-iron offset ``h`` fixed in the body, which the gyros do not rotate: the
    comparison then errs by up to ``|h|/|B|`` per radian of rotation, for both IMUs alike, and can point
    at the healthy one. So the reference is checked on the data while the IMUs agree: over windows that
    end after ``mag_ref_min_rot_rad`` of rotation (within ``mag_ref_window_s``, else they are dropped),
    the fused field direction propagated by the fused gyro is compared with the measured one (rad of
    direction error per rad of rotation, less ``mag_ref_noise_rad``; the largest seen, decaying by 10 %
    per window: :attr:`rate`, the bound the attribution uses). Without a
    configured calibration it is trusted after ``mag_ref_min_windows`` windows while that stays below
    ``mag_ref_validate_rate`` (untrusted before: no rotation seen yet); with one (``configured``) it is
    trusted at ``mag_ref_max_rate``/2 until the first window, then while below ``mag_ref_max_rate``.
    """

    __slots__ = ("p", "v", "T", "rot", "rate", "n", "trusted", "configured")

    def __init__(self, p: FusionParams, configured: bool) -> None:
        self.p = p
        self.v: list[float] | None = None
        self.T = 0.0
        self.rot = 0.0
        self.configured = configured
        self.rate = 0.5 * p.mag_ref_max_rate if configured else math.inf
        self.n = 0
        self.trusted = configured

    def reset_window(self) -> None:
        """Drop the current window (a disagreement or an exclusion: the fused gyro is not trusted)."""
        self.v = None

    def step(self, dt: float, wx: float, wy: float, wz: float, mag: Vec3 | None, age_s: float = 0.0) -> None:
        """One epoch: fused gyro (rad/s, body FRD) and the fused field (µT, body FRD) when fresh, with the
        age of its readings (s; the fusion's field is already carried to its epoch, 0): their direction is
        carried forward by the gyro over that age, as the attribution's own field is (a reading up to a
        magnetometer period old stands ω·age behind: 0.05 rad at 1 rad/s and 20 Hz, against the 0.3 rad
        of rotation a window spans)."""
        v = self.v
        if v is not None:
            propagate_dir(v, wx, wy, wz, dt)
            self.T += dt
            self.rot += dt * math.sqrt(wx * wx + wy * wy + wz * wz)
        if mag is None:
            return
        u = unit3(mag)
        if u is None:
            return
        if age_s != 0.0:
            propagate_dir(u, wx, wy, wz, age_s)
        p = self.p
        if v is not None and (self.T >= p.mag_ref_window_s or self.rot >= p.mag_ref_min_rot_rad):
            if self.rot >= p.mag_ref_min_rot_rad:
                e = norm3(v[0] - u[0], v[1] - u[1], v[2] - u[2]) - p.mag_ref_noise_rad
                r = (e if e > 0.0 else 0.0) / self.rot
                self.n += 1
                # rises at once, decays slowly: the bound must hold for the worst rotation seen
                self.rate = r if self.n == 1 or r > self.rate else self.rate + 0.1 * (r - self.rate)
                ok = self.rate <= p.mag_ref_max_rate if self.configured else \
                    (self.n >= p.mag_ref_min_windows and self.rate <= p.mag_ref_validate_rate)
                if ok != self.trusted:
                    self.trusted = ok
                    log.info("magnetometer %s as a direction reference for attribution (%.3f rad/rad over "
                             "%d windows)", "trusted" if ok else "NOT trusted", self.rate, self.n)
                log.debug("mag reference window: %.3f rad over %.2f rad of rotation", r * self.rot, self.rot)
            v = None
        if v is None:
            self.v = list(u)
            self.T = 0.0
            self.rot = 0.0
