"""Alignment of each IMU to the body frame and of all IMUs to common epochs (before fusion).

Three jobs, in the order a sample meets them:

1. **Mounting rotation** ``R_bs`` (sensor axes → body FRD) from an ArduPilot rotation name or a 3×3
   matrix (:func:`vimu_mav.rotations.rotation_matrix`): ``v_body = R_bs · v_sensor`` for acc, gyr and mag.
2. **Lever arm**: the IMU sits at ``r`` (body FRD, metres) from the reference point. A rigid body's
   specific force there is ``f_imu = f_ref + α×r + ω×(ω×r)``, so the reference-point value is
   ``f_ref = f_imu − ω×(ω×r) − α×r`` (centripetal and tangential terms). ω is the IMU's own body-frame
   gyro (so one IMU's fault never leaks into another's acceleration) and α its low-passed finite
   difference (first order, ``tau_alpha_s``; a raw difference of a 100 Hz gyro is too noisy).
3. **Epochs**: the board reads the IMUs one after another (≈0.5 ms apart) and their chips are not
   synchronised. :class:`EpochAligner` groups samples of different IMUs into one epoch by **zero-order
   hold without interpolation** (interpolating needs the next sample and costs one period of latency):
   an epoch closes as soon as every *expected* IMU has delivered a sample; a second sample of an IMU
   already in the open epoch, or a sample more than ``max_skew_frac`` of a period after the epoch's
   first (or before it: arrival order need not be time order in a third-party log), closes it first, so
   samples further apart than that are never mixed. An IMU is no longer expected (fusion declares it
   TIMEOUT) once it has been silent for ``timeout_periods`` of its own period *and* another IMU has
   delivered at least ``timeout_others`` samples since its last one (and, optionally, for at least
   ``timeout_min_us``). The second condition is what tells a dropout from a bus stall: the board reads
   the IMUs one after another on one bus, so a BNO055 clock stretch (tails of a few milliseconds,
   protocol.md; the simulator caps them at 8 ms, more than three periods at 400 Hz) delays every read
   behind it, and the other IMU delivers at most one sample (the one read right after the stretched
   burst) before the stalled IMU's next round; an IMU that stopped misses whole rounds the other
   completes. (With IMUs at different rates the timeout is the later of its own periods and the other's
   samples; a silence all IMUs share is no timeout of any, fusion.py.)
   The epoch time is the mean of its samples' times (the time the average of the values refers to).
4. **Link loss**: frames lost in transit leave gaps in an IMU's ``seq`` (protocol.md), a board-side
   dropout does not (its ``seq`` does not advance). The frames lost before each sample, bounded by the
   periods its silence spans (a board reset or a reorder is no loss), give the link's frame-loss rate p
   (:meth:`EpochAligner.loss_rate`, the larger over 0.5 s and 4 s). A silence of n periods is then the
   link's alone with a chance of about pⁿ, so the timeout is ``timeout_periods`` or the n with
   pⁿ = ``loss_risk``, whichever is longer, and at most ``loss_max_periods`` (at the default 1e-6:
   5 % lost, 4.6 periods; 10 %, 6; 20 %, 8.6; 47 %, 18). On a sound link it is ``timeout_periods``.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Sequence

from .rotations import rotation_matrix
from .samples import BodyImuSample, ImuSample, SampleFlags, Vec3

log = logging.getLogger(__name__)

_MAG_NEW = int(SampleFlags.MAG_NEW)

#: samples another IMU must have delivered since a silent IMU's last one before it can time out (module
#: docstring: a clock stretch on the shared bus lets the other IMU deliver one)
TIMEOUT_OTHERS = 2

Matrix3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True)
class MountConfig:
    """Where and how one IMU is mounted on the body.

    ``rotation``: ArduPilot rotation name (``"ROLL_180_YAW_90"``, ``ROTATION_`` prefix optional), its enum
    value, or a 3×3 matrix ``R_bs`` (sensor → body FRD); default ``"NONE"``.
    ``lever_arm_m``: the IMU's position relative to the body reference point, body FRD, metres.
    ``mag_offset_ut`` / ``mag_matrix``: magnetometer calibration in sensor axes (hard-iron offset, µT,
    and soft-iron correction matrix): ``m = mag_matrix · (m_raw − mag_offset_ut)``; default none.
    """

    rotation: str | int | Matrix3 = "NONE"
    lever_arm_m: Vec3 = (0.0, 0.0, 0.0)
    mag_offset_ut: Vec3 = (0.0, 0.0, 0.0)
    mag_matrix: Matrix3 | None = None

    def __post_init__(self) -> None:
        R = rotation_matrix(self.rotation)  # validates (orthonormal, det +1) or raises ValueError
        if not isinstance(self.rotation, (str, int)):
            object.__setattr__(self, "rotation", tuple(tuple(float(x) for x in row) for row in R))
        arm = tuple(float(x) for x in self.lever_arm_m)
        if len(arm) != 3 or not all(math.isfinite(x) for x in arm):
            raise ValueError(f"lever_arm_m must be three finite numbers (m), got {self.lever_arm_m!r}")
        object.__setattr__(self, "lever_arm_m", arm)
        off = tuple(float(x) for x in self.mag_offset_ut)
        if len(off) != 3 or not all(math.isfinite(x) for x in off):
            raise ValueError(f"mag_offset_ut must be three finite numbers (µT), got {self.mag_offset_ut!r}")
        object.__setattr__(self, "mag_offset_ut", off)
        if self.mag_matrix is not None:
            M = tuple(tuple(float(x) for x in row) for row in self.mag_matrix)
            if len(M) != 3 or any(len(r) != 3 for r in M) or not all(math.isfinite(x) for r in M for x in r):
                raise ValueError("mag_matrix must be a finite 3x3 matrix")
            object.__setattr__(self, "mag_matrix", M)

    @property
    def R_bs(self) -> Matrix3:
        """The mounting rotation as nested tuples (row-major)."""
        R = rotation_matrix(self.rotation)
        return tuple(tuple(float(x) for x in row) for row in R)  # type: ignore[return-value]


@dataclass(frozen=True)
class AlignParams:
    """Parameters of the alignment stage.

    tau_alpha_s: time constant of the low-pass on the angular acceleration used for the tangential
        lever-arm term α×r, s (default 0.02; 0 disables the low-pass).
    tangential: apply the α×r term at all (default True).
    max_gap_s: a gap between two samples of one IMU longer than this resets its α estimate, s (0.1).
    """

    tau_alpha_s: float = 0.02
    tangential: bool = True
    max_gap_s: float = 0.1


class ImuAligner:
    """Rotates one IMU's samples into body FRD and transfers acceleration to the reference point.

    The rotation is applied with a precomputed 3×3 tuple (scalar maths: cheaper than numpy on
    3-vectors); for identity mounts without a lever arm the sample is only repackaged.
    """

    __slots__ = ("imu", "mount", "params", "_R", "_identity", "_r", "_has_arm", "_prev_gyr", "_prev_t",
                 "_alpha", "_Rm", "_moff", "_mag_plain", "_tangential", "_tau_alpha_s", "_max_gap_s")

    def __init__(self, imu: int, mount: MountConfig, params: AlignParams | None = None) -> None:
        self.imu = imu
        self.mount = mount
        self.params = params or AlignParams()
        R = mount.R_bs
        self._R = R
        self._identity = all(R[i][j] == (1.0 if i == j else 0.0) for i in range(3) for j in range(3))
        self._r = mount.lever_arm_m
        self._has_arm = any(x != 0.0 for x in self._r)
        self._prev_gyr: Vec3 | None = None
        self._prev_t = 0
        self._alpha: list[float] = [0.0, 0.0, 0.0]
        M = mount.mag_matrix or ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
        self._Rm = tuple(tuple(sum(R[i][k] * M[k][j] for k in range(3)) for j in range(3)) for i in range(3))
        self._moff = mount.mag_offset_ut
        self._mag_plain = mount.mag_matrix is None and not any(mount.mag_offset_ut)
        # the parameters _transfer reads on every sample (AlignParams is frozen)
        self._tangential = self.params.tangential
        self._tau_alpha_s = self.params.tau_alpha_s
        self._max_gap_s = self.params.max_gap_s

    def reset(self) -> None:
        self._prev_gyr = None
        self._alpha = [0.0, 0.0, 0.0]

    def rotate(self, v: Sequence[float]) -> Vec3:
        """``R_bs · v`` (sensor axes → body FRD)."""
        (a, b, c), (d, e, f), (g, h, i) = self._R
        x, y, z = v
        return (a * x + b * y + c * z, d * x + e * y + f * z, g * x + h * y + i * z)

    def mag_to_body(self, m: Sequence[float]) -> Vec3:
        """Calibrated magnetic field in body FRD: ``R_bs · M · (m − offset)``, µT."""
        if self._identity and self._mag_plain:
            return (m[0], m[1], m[2])
        ox, oy, oz = self._moff
        x, y, z = m[0] - ox, m[1] - oy, m[2] - oz
        (a, b, c), (d, e, f), (g, h, i) = self._Rm
        return (a * x + b * y + c * z, d * x + e * y + f * z, g * x + h * y + i * z)

    def align(self, s: ImuSample) -> tuple[Vec3, Vec3, Vec3 | None]:
        """``(acc_mps2, gyr_rads, mag_ut | None)`` in body FRD at the reference point (mag only with
        MAG_NEW): the hot path, without building a :class:`BodyImuSample`."""
        if self._identity:
            acc = s.acc_mps2
            gyr = s.gyr_rads
        else:
            (a, b, c), (d, e, f), (g, h, i) = self._R
            x, y, z = s.acc_mps2
            acc = (a * x + b * y + c * z, d * x + e * y + f * z, g * x + h * y + i * z)
            x, y, z = s.gyr_rads
            gyr = (a * x + b * y + c * z, d * x + e * y + f * z, g * x + h * y + i * z)
        if s.flags & _MAG_NEW:
            m = s.mag_ut
            if self._identity and self._mag_plain:
                mag = (m[0], m[1], m[2])
            else:   # R_bs · M · (m − offset), as mag_to_body
                ox, oy, oz = self._moff
                x, y, z = m[0] - ox, m[1] - oy, m[2] - oz
                (a, b, c), (d, e, f), (g, h, i) = self._Rm
                mag = (a * x + b * y + c * z, d * x + e * y + f * z, g * x + h * y + i * z)
        else:
            mag = None
        if self._has_arm:
            acc = self._transfer(s.t_us, acc, gyr)
        return acc, gyr, mag

    def to_body(self, s: ImuSample) -> BodyImuSample:
        """The sample in body FRD at the reference point. ``mag_ut`` is None unless MAG_NEW is set."""
        acc, gyr, mag = self.align(s)
        return BodyImuSample(s.imu, s.t_us, acc, gyr, mag)

    def _transfer(self, t_us: int, acc: Vec3, gyr: Vec3) -> Vec3:
        """``f_ref = f_imu − ω×(ω×r) − α×r`` with ω the body gyro and α its low-passed derivative."""
        wx, wy, wz = gyr
        rx, ry, rz = self._r
        tangential = self._tangential
        al = self._alpha
        prev = self._prev_gyr
        if tangential and prev is not None:
            dt = (t_us - self._prev_t) * 1e-6
            if 0.0 < dt <= self._max_gap_s:
                tau = self._tau_alpha_s
                k = 1.0 if tau <= 0.0 else dt / (tau + dt)
                al[0] += k * ((wx - prev[0]) / dt - al[0])
                al[1] += k * ((wy - prev[1]) / dt - al[1])
                al[2] += k * ((wz - prev[2]) / dt - al[2])
            else:
                al[0] = al[1] = al[2] = 0.0
        self._prev_gyr = gyr
        self._prev_t = t_us
        # ω×r, then ω×(ω×r)
        cx = wy * rz - wz * ry
        cy = wz * rx - wx * rz
        cz = wx * ry - wy * rx
        ccx = wy * cz - wz * cy
        ccy = wz * cx - wx * cz
        ccz = wx * cy - wy * cx
        if tangential:
            ax, ay, az = al
            ccx += ay * rz - az * ry
            ccy += az * rx - ax * rz
            ccz += ax * ry - ay * rx
        return (acc[0] - ccx, acc[1] - ccy, acc[2] - ccz)


class EpochAligner:
    """Groups the samples of N IMUs into common epochs (zero-order hold, see the module docstring).

    ``push(raw, body)`` takes one IMU's sample and its aligned form (any object, e.g. a
    :class:`BodyImuSample` or the tuple of :meth:`ImuAligner.align`; None when the sample is unusable,
    e.g. I2C_ERROR) and returns the epochs that closed, oldest first: a list of ``(t_us, bodies, raws)``.
    """

    __slots__ = ("n", "max_skew_frac", "timeout_periods", "timeout_min_us", "timeout_others", "_bodies",
                 "_raws", "_count", "_first_t", "last_t", "period_us", "_t0", "initial_skew_us", "_n_rx",
                 "_rx_at_last", "loss_risk", "loss_max_periods", "_loss_k", "_seq", "_loss_l", "_loss_n",
                 "_loss_t", "_periods")

    #: the two averaging times of the frame-loss rate (s): the larger rate counts, so that a link that
    #: starts to lose frames lengthens the timeout within a fraction of a second and a steady loss is
    #: measured over seconds
    LOSS_TAUS_S = (0.5, 4.0)
    #: the longest board time between two applications of the decay, µs (_account_loss)
    LOSS_DECAY_US = 10_000

    def __init__(self, n_imu: int, max_skew_frac: float = 0.5, timeout_periods: float = 3.0,
                 initial_skew_us: float = 2000.0, timeout_min_us: float = 0.0,
                 timeout_others: int = TIMEOUT_OTHERS, loss_risk: float = 1e-6,
                 loss_max_periods: float = 20.0) -> None:
        if n_imu < 1:
            raise ValueError("need at least one IMU")
        self.n = n_imu
        self.max_skew_frac = max_skew_frac
        self.timeout_periods = timeout_periods
        #: silence shorter than this is never a timeout, µs (0: the periods alone)
        self.timeout_min_us = timeout_min_us
        #: another IMU's samples since a silent IMU's last one, at least, for a timeout (module docstring)
        self.timeout_others = timeout_others
        #: skew limit before any sample period is known (the first round), µs
        self.initial_skew_us = initial_skew_us
        self._bodies: list[BodyImuSample | None] = [None] * n_imu
        self._raws: list[ImuSample | None] = [None] * n_imu
        self._count = 0
        self._first_t = 0
        #: board time of each IMU's latest sample (µs); None before the first sample of any IMU
        self.last_t: list[int | None] = [None] * n_imu
        #: estimated sample period of each IMU, µs (0 until two samples were seen)
        self.period_us: list[float] = [0.0] * n_imu
        self._t0: int | None = None
        #: samples received from each IMU, and those counts as they were at each IMU's latest sample
        self._n_rx: list[int] = [0] * n_imu
        self._rx_at_last: list[list[int]] = [[0] * n_imu for _ in range(n_imu)]
        #: chance that a silence of the timeout's length is the link's loss alone (module docstring, 4.)
        self.loss_risk = loss_risk
        #: the longest timeout the link loss may ask for, in periods
        self.loss_max_periods = loss_max_periods
        self._loss_k = [1.0 / (tau * 1e6) for tau in self.LOSS_TAUS_S]
        #: each IMU's latest seq (None before its first sample)
        self._seq: list[int | None] = [None] * n_imu
        # frames lost and frames sent (lost + received), decayed over each of LOSS_TAUS_S; the board time
        # of the update
        self._loss_l = [0.0, 0.0]
        self._loss_n = [0.0, 0.0]
        self._loss_t: int | None = None
        #: the timeout in periods now (timeout_periods on a sound link)
        self._periods = timeout_periods

    def expected(self, k: int, t_us: int) -> bool:
        """IMU k is expected in the epoch at ``t_us``, i.e. not timed out: silent for at most
        ``timeout_periods`` periods (and ``timeout_min_us``), or silent longer while no other IMU has
        delivered ``timeout_others`` samples since its last one (a bus stall, module docstring)."""
        last = self.last_t[k]
        if last is None:
            last = self._t0 if self._t0 is not None else t_us
        silent = t_us - last
        # timeout_us(k) is never below timeout_min_us: a silence within the floor needs no period
        return silent <= self.timeout_min_us or silent <= self.timeout_us(k) or \
            self.others_since(k) < self.timeout_others

    def others_since(self, k: int) -> int:
        """The most samples any other IMU has delivered since IMU k's latest one (since the start if it
        never spoke)."""
        n_rx, at = self._n_rx, self._rx_at_last[k]
        most = 0
        for j in range(self.n):
            if j != k and n_rx[j] - at[j] > most:
                most = n_rx[j] - at[j]
        return most

    def timeout_us(self, k: int) -> float:
        """Silence (µs) after which IMU k is no longer expected: ``timeout_periods`` of its period, at
        least ``timeout_min_us`` (``inf`` before any period is known)."""
        per = self.period_us[k] or self._typical_period()
        if per <= 0.0:
            return math.inf
        lim = self._periods * per
        return lim if lim > self.timeout_min_us else self.timeout_min_us

    def lost_frames(self, k: int, seq: int, t_us: int) -> int:
        """Frames of IMU k lost in transit between its latest sample and one with ``seq`` at ``t_us``:
        the ``seq`` gap less one, 0 when it is not one (a duplicate, a reorder, a board reset) or spans
        more than the periods in between allow (a new sequence after a reset)."""
        ps, last = self._seq[k], self.last_t[k]
        if ps is None or last is None:
            return 0
        d = (seq - ps) & 0xFFFF
        if d < 2 or d > 32768:
            return 0
        per = self.period_us[k]
        if per <= 0.0 or d - 1 > (t_us - last) / per + 1.0:
            return 0
        return d - 1

    @property
    def loss_rate(self) -> float:
        """The link's frame-loss rate (module docstring, 4.): frames lost over frames sent, every IMU's,
        the larger over 0.5 s and 4 s (``LOSS_TAUS_S``), with a prior of 20 frames received so that one
        early loss is no rate."""
        L, N = self._loss_l, self._loss_n
        a, b = L[0] / (N[0] + 20.0), L[1] / (N[1] + 20.0)
        return a if a > b else b

    @property
    def timeout_periods_now(self) -> float:
        """The timeout in sample periods for the link loss measured now (``timeout_periods`` on a sound
        link)."""
        return self._periods

    def _account_loss(self, t_us: int, lost: int) -> None:
        """One frame received after ``lost`` lost: the decayed counts, and the timeout they ask for. The
        decay is applied at a loss or every ``LOSS_DECAY_US`` (two exponentials per frame were 3 µs of an
        epoch's 170 on a sound link, bench/pipeline.py); frames counted in between decay from then."""
        t0 = self._loss_t
        L, N = self._loss_l, self._loss_n
        if t0 is None or t_us < t0:
            self._loss_t = t_us                      # the first frame, or board time restarted
        elif lost or t_us - t0 >= self.LOSS_DECAY_US:
            for i, k in enumerate(self._loss_k):
                f = math.exp((t0 - t_us) * k)
                L[i] *= f
                N[i] *= f
            self._loss_t = t_us
        else:
            N[0] += 1.0
            N[1] += 1.0
            return                                   # no loss and no decay: the rate has not risen
        N[0] += lost + 1.0
        N[1] += lost + 1.0
        if lost:
            L[0] += lost
            L[1] += lost
        elif self._periods == self.timeout_periods:
            return                                   # a sound link: the rate can only have fallen
        p = self.loss_rate
        n = self.timeout_periods
        if p > 0.0:
            need = math.log(self.loss_risk) / math.log(p) if p < 1.0 else math.inf
            if need > n:
                n = need if need < self.loss_max_periods else max(n, self.loss_max_periods)
        self._periods = n

    @property
    def first_t(self) -> int | None:
        """Board time of the first sample of any IMU (µs), None before it."""
        return self._t0

    def _typical_period(self) -> float:
        ps = [p for p in self.period_us if p > 0.0]
        return min(ps) if ps else 0.0

    def silent_us(self, k: int, t_us: int) -> float:
        """Time since IMU k's last sample (since the first sample of any IMU if it never spoke), µs."""
        last = self.last_t[k]
        if last is None:
            last = self._t0 if self._t0 is not None else t_us
        return float(t_us - last)

    def push(self, raw: ImuSample, body: BodyImuSample | None
             ) -> list[tuple[int, list[BodyImuSample | None], list[ImuSample | None]]]:
        k = raw.imu
        if not 0 <= k < self.n:
            raise ValueError(f"sample from IMU {k}, but {self.n} IMUs are configured")
        t = raw.t_us
        if self._t0 is None:
            self._t0 = t
        last = self.last_t[k]
        self._account_loss(t, self.lost_frames(k, raw.seq, t))
        self._seq[k] = raw.seq
        if last is not None:
            dt = t - last
            per = self.period_us[k]
            if dt > 0 and (per == 0.0 or dt < 1.5 * per):
                self.period_us[k] = float(dt) if per == 0.0 else per + 0.05 * (dt - per)
        out = []
        if self._count:
            per = self.period_us[k] or self._typical_period()
            lim = self.max_skew_frac * per if per > 0.0 else self.initial_skew_us
            # an earlier sample within the skew joins the epoch too (autopilot tlogs: SCALED_IMU2 can arrive
            # after SCALED_IMU with a time 1 ms before it); one further away than the skew never does
            d = t - self._first_t
            if self._raws[k] is not None or d > lim or d < -lim:
                out.append(self._close())
        if not self._count:
            self._first_t = t
        elif t < self._first_t:
            self._first_t = t
        self._raws[k] = raw
        self._bodies[k] = body
        self._count += 1
        self.last_t[k] = t
        n_rx = self._n_rx
        n_rx[k] += 1
        self._rx_at_last[k] = n_rx.copy()
        if self._count == self.n or self._all_in(t):
            out.append(self._close())
        return out

    def _all_in(self, t_us: int) -> bool:
        """Every IMU has delivered to the open epoch or is no longer expected at ``t_us``."""
        raws = self._raws
        for j in range(self.n):
            if raws[j] is None and self.expected(j, t_us):
                return False
        return True

    def flush(self) -> list[tuple[int, list[BodyImuSample | None], list[ImuSample | None]]]:
        """Close the open epoch, if any (end of a recording)."""
        return [self._close()] if self._count else []

    def _close(self) -> tuple[int, list[BodyImuSample | None], list[ImuSample | None]]:
        raws = self._raws
        bodies = self._bodies
        tot = cnt = 0               # integer µs: exact
        for r in raws:
            if r is not None:
                tot += r.t_us
                cnt += 1
        t = tot // cnt
        self._raws = [None] * self.n
        self._bodies = [None] * self.n
        self._count = 0
        return t, bodies, raws


def lever_arm_accel(gyr_rads: Sequence[float], alpha_rads2: Sequence[float],
                    r_m: Sequence[float]) -> Vec3:
    """``α×r + ω×(ω×r)``: the specific-force difference between a point at ``r`` and the reference
    point of a rigid body (body FRD, m/s²). Reference implementation for tests and benchmarks."""
    wx, wy, wz = gyr_rads
    ax, ay, az = alpha_rads2
    rx, ry, rz = r_m
    cx, cy, cz = wy * rz - wz * ry, wz * rx - wx * rz, wx * ry - wy * rx
    return (ay * rz - az * ry + wy * cz - wz * cy,
            az * rx - ax * rz + wz * cx - wx * cz,
            ax * ry - ay * rx + wx * cy - wy * cx)
