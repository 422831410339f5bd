"""Per-IMU attitude estimators: the paper's Euler complementary filter, our quaternion filter, the chip's.

Every estimator follows the VQF layout (Laidig & Seel 2023): a frozen ``*Params`` dataclass, a mutable
``*State`` (``reset()``, readable and restorable through :attr:`state`), coefficients derived once from the
parameters, an online :meth:`update` and a batch wrapper (:func:`run_batch`) that loops over the same code.
They share one small protocol (:class:`AttitudeEstimator`) so the pipeline can swap them:

    est.update(gyr_rads, acc_mps2, mag_ut | None, dt_s) -> None
    est.quat          (w, x, y, z): input frame -> NED (v_ned = q v q*)
    est.rest          rest detected
    est.gyr_bias_rads gyroscope bias estimate, input frame
    est.att_var       (roll, pitch, yaw) error variances, rad², NaN where unknown
    est.reset(); est.reset_count

Frames: the input frame is whatever frame the samples are in (sensor axes, or body FRD after alignment);
the earth frame is NED, so at rest the specific force maps to (0, 0, -g) and the magnetic field to
(+north, 0, +down). No I/O, no clock: time comes only from ``dt_s``.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, fields, replace
from typing import Any, Protocol, Sequence, runtime_checkable

log = logging.getLogger(__name__)

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

G0_MPS2 = 9.80665
_DEG = math.pi / 180.0
#: restart(): the time over which a manoeuvre's linear acceleration decorrelates, s (att_var after a restart)
RESTART_TAU_C_S = 1.0
_NAN3: Vec3 = (math.nan, math.nan, math.nan)


@runtime_checkable
class AttitudeEstimator(Protocol):
    """The interface every per-IMU estimator offers (see the module docstring)."""

    reset_count: int

    def update(self, gyr_rads: Sequence[float], acc_mps2: Sequence[float],
               mag_ut: Sequence[float] | None, dt_s: float) -> None: ...

    @property
    def quat(self) -> Quat: ...

    @property
    def rest(self) -> bool: ...

    @property
    def gyr_bias_rads(self) -> Vec3: ...

    @property
    def att_var(self) -> Vec3: ...

    def reset(self) -> None: ...


# --------------------------------------------------------------------------------------------------
# small scalar helpers (also used by tests; the hot paths inline their own copies)
# --------------------------------------------------------------------------------------------------

def quat_mul(a: Sequence[float], b: Sequence[float]) -> Quat:
    """Hamilton product a ⊗ b, scalar first."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def quat_rotate(q: Sequence[float], v: Sequence[float]) -> Vec3:
    """v' = q v q* for a unit quaternion q (scalar first)."""
    w, x, y, z = q
    vx, vy, vz = v
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (vx + w * tx + y * tz - z * ty,
            vy + w * ty + z * tx - x * tz,
            vz + w * tz + x * ty - y * tx)


def quat_from_euler_zyx(roll: float, pitch: float, yaw: float) -> Quat:
    """q_nb from aerospace Z-Y-X Euler angles (yaw about down, then pitch, then roll), rad."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def quat_to_euler_zyx(q: Sequence[float]) -> Vec3:
    """(roll, pitch, yaw) in rad of q_nb, Z-Y-X; pitch clipped to ±90° at gimbal lock."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    pitch = math.asin(s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def wrap_pi(a: float) -> float:
    """Angle wrapped to [-π, π)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def tilt_quat_from_acc(acc_mps2: Sequence[float]) -> Quat:
    """Shortest rotation that maps the specific-force direction onto NED up, (0, 0, -1): zero heading."""
    ax, ay, az = acc_mps2
    n = math.sqrt(ax * ax + ay * ay + az * az)
    if n == 0.0:
        return (1.0, 0.0, 0.0, 0.0)
    ux, uy, uz = ax / n, ay / n, az / n
    w = 1.0 - uz                         # q ∝ (1 + u·v, u × v), v = (0, 0, -1)
    if w < 1e-9:                         # specific force along +z (z axis up): half turn about x
        return (0.0, 1.0, 0.0, 0.0)
    qx, qy = -uy, ux
    s = 1.0 / math.sqrt(w * w + qx * qx + qy * qy)
    return (w * s, qx * s, qy * s, 0.0)


def _up_turn(vx: float, vy: float, vz: float) -> tuple[float, float, float]:
    """(w, x, y) of the shortest rotation (z part 0) that takes the unit vector v onto up, (0, 0, -1); a
    half turn about x when v points down."""
    cw2 = 0.5 * (1.0 - vz)
    if cw2 > 1e-12:
        cw = math.sqrt(cw2)
        return cw, -0.5 * vy / cw, 0.5 * vx / cw
    return 0.0, 1.0, 0.0


def _turned(c: tuple[float, float, float], q: Sequence[float]) -> Quat:
    """(c_w, c_x, c_y, 0) ⊗ q, normalised."""
    cw, cx, cy = c
    w, x, y, z = q
    w, x, y, z = (cw * w - cx * x - cy * y, cw * x + cx * w + cy * z,
                  cw * y - cx * z + cy * w, cw * z + cx * y - cy * x)
    n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    return (w * n, x * n, y * n, z * n)


def butter2_coeffs(tau_s: float, dt_s: float) -> tuple[float, float, float, float, float]:
    """Second-order Butterworth low-pass (b0, b1, b2, a1, a2), cut-off f_c = √2 / (2π τ).

    The same definition of a time constant for a second-order filter as VQF (Laidig & Seel 2023, sec. III)
    so that τ keeps its meaning as the settling scale; bilinear transform with pre-warping.
    """
    fc = math.sqrt(2.0) / (2.0 * math.pi * tau_s)
    c = math.tan(math.pi * fc * dt_s)
    d = c * c + math.sqrt(2.0) * c + 1.0
    b0 = c * c / d
    return b0, 2.0 * b0, b0, 2.0 * (c * c - 1.0) / d, (1.0 - math.sqrt(2.0) * c + c * c) / d


def gain_from_tau(tau_s: float, dt_s: float) -> float:
    """Gain k of the first-order low-pass y += k (x - y) with time constant τ (exact discretisation)."""
    if tau_s < 0.0:
        return 0.0
    if tau_s == 0.0:
        return 1.0
    return 1.0 - math.exp(-dt_s / tau_s)


# --------------------------------------------------------------------------------------------------
# rest detection shared by the paper and chip estimators (the quaternion filter inlines its own)
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RestParams:
    """Rest when gyro and accelerometer stay near their own low-pass for ``min_s``.

    Thresholds as squared deviation from a first-order low-pass (τ = ``tau_s``): 2 °/s and 0.5 m/s², the
    values VQF uses; they sit far above BNO055 noise (0.014 °/s/√Hz, 150 µg/√Hz) and below slow motion.
    A steady turn has no deviation, so the low-passed rate itself must also stay under ``max_rate_rads``
    (above any plausible gyro bias).
    """

    tau_s: float = 0.5
    th_gyr_rads: float = 2.0 * _DEG
    th_acc_mps2: float = 0.5
    min_s: float = 1.5
    max_rate_rads: float = 2.0 * _DEG     # |low-passed rate| per axis above this is a steady turn, not rest


class _RestDetector:
    __slots__ = ("p", "gl", "al", "t_s", "rest", "init")

    def __init__(self, p: RestParams) -> None:
        self.p = p
        self.reset()

    def reset(self) -> None:
        self.gl = [0.0, 0.0, 0.0]
        self.al = [0.0, 0.0, 0.0]
        self.t_s = 0.0
        self.rest = False
        self.init = False

    def update(self, g: Sequence[float], a: Sequence[float], dt_s: float) -> bool:
        p = self.p
        if not self.init:
            self.gl = list(g)
            self.al = list(a)
            self.init = True
        k = gain_from_tau(p.tau_s, dt_s)
        gl, al = self.gl, self.al
        dg = da = 0.0
        for i in range(3):
            gl[i] += k * (g[i] - gl[i])
            al[i] += k * (a[i] - al[i])
            dg += (g[i] - gl[i]) ** 2
            da += (a[i] - al[i]) ** 2
        mr = p.max_rate_rads
        if (dg >= p.th_gyr_rads ** 2 or da >= p.th_acc_mps2 ** 2
                or abs(gl[0]) > mr or abs(gl[1]) > mr or abs(gl[2]) > mr):
            self.t_s = 0.0
            self.rest = False
        else:
            self.t_s += dt_s
            if self.t_s >= p.min_s:
                self.rest = True
        return self.rest


# --------------------------------------------------------------------------------------------------
# the paper's method: Euler-angle complementary filter, equations (1)-(8)
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PaperParams:
    """Parameters of the paper's pipeline.

    ``hard_iron_ut`` is the offset a_i of eq. (1) (from :func:`vimu_mav.calib.hard_iron_minmax`), subtracted
    from every magnetometer sample. ``lp_tau_s`` is τ of the gravity low-pass (2)-(4), ``cf_tau_s`` the τ of
    the complementary filter (8); both as α = τ / (τ + dt). ``euler_rates`` True feeds (8) with the rate of
    each Euler angle (kinematic equations); False adds the raw gyro axes, as the paper literally does
    (valid only near level).
    """

    lp_tau_s: float = 0.5
    cf_tau_s: float = 1.0
    hard_iron_ut: Vec3 = (0.0, 0.0, 0.0)
    euler_rates: bool = True
    rest: RestParams = field(default_factory=RestParams)


@dataclass
class PaperState:
    """Mutable state of :class:`PaperFilter` (angles in rad, gravity estimate in m/s², input frame)."""

    g_mps2: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    initialised: bool = False
    lin_acc_mps2: Vec3 = (0.0, 0.0, 0.0)


def paper_gravity_lp(g_prev: Sequence[float], a: Sequence[float], alpha: float) -> Vec3:
    """Eqs. (2)-(3): g[i] = α g[i-1] + (1 - α) a[i], α = τ / (τ + dt).

    The issue text writes g[i] = g[i-1] + (a[i] - g[i-1])·α; with α = τ/(τ+dt) → 1 that would not filter at
    all, so we implement the standard first-order form (Android SensorEvent gravity filter) that the
    definition of α belongs to. The gain on the new sample is 1 - α = dt / (τ + dt).
    """
    return tuple(alpha * gp + (1.0 - alpha) * ai for gp, ai in zip(g_prev, a))  # type: ignore[return-value]


def paper_roll_pitch(g: Sequence[float]) -> tuple[float, float]:
    """Eqs. (5)-(6) (Pedley, AN3461): φ = atan2(g_y, g_z), θ = atan(-g_x / (g_y sin φ + g_z cos φ)).

    ``g`` is the gravity reading in the app note's sign convention: (0, 0, +1 g) when the z axis points
    down, i.e. the negated specific force of an accelerometer (we pass -g_lp).
    """
    gx, gy, gz = g
    roll = math.atan2(gy, gz)
    den = gy * math.sin(roll) + gz * math.cos(roll)
    pitch = math.atan(-gx / den) if den != 0.0 else math.copysign(math.pi / 2.0, -gx)
    return roll, pitch


def paper_yaw(b: Sequence[float], roll: float, pitch: float) -> float:
    """Eq. (7), tilt-compensated compass (Ozyagcilar, AN4248 eq. 22).

    ψ = atan2(B_z sin φ - B_y cos φ, B_x cos θ + B_y sin θ sin φ + B_z sin θ cos φ).
    The paper prints this formula with a typo; this is the application note's form (the one that returns
    the heading: for a level sensor it reduces to atan2(-B_y, B_x)).
    """
    bx, by, bz = b
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    return math.atan2(bz * sr - by * cr, bx * cp + by * sp * sr + bz * sp * cr)


def paper_complementary(angle: float, rate: float, dt_s: float, ref: float, alpha: float) -> float:
    """Eq. (8): γ = α (γ + ω dt) + (1 - α) θ_ref, evaluated on the circle (no jump at ±π)."""
    pred = angle + rate * dt_s
    return wrap_pi(pred + (1.0 - alpha) * wrap_pi(ref - pred))


class PaperFilter:
    """The paper's estimator: gravity low-pass, Euler angles from gravity and compass, complementary filter.

    Known weaknesses, kept on purpose (it is the reference): the sensor-frame low-pass lags under rotation,
    Euler angles lock at pitch ±90°, the heading uses the magnetometer without disturbance rejection, no
    gyro bias estimation (``gyr_bias_rads`` stays zero).
    """

    def __init__(self, params: PaperParams | None = None) -> None:
        self.params = params or PaperParams()
        self.state = PaperState()
        self.reset_count = 0
        self._rest = _RestDetector(self.params.rest)
        self._q: Quat = (1.0, 0.0, 0.0, 0.0)

    def reset(self) -> None:
        self.state = PaperState()
        self._rest.reset()
        self._q = (1.0, 0.0, 0.0, 0.0)
        self.reset_count += 1

    def update(self, gyr_rads: Sequence[float], acc_mps2: Sequence[float],
               mag_ut: Sequence[float] | None, dt_s: float) -> None:
        p, s = self.params, self.state
        self._rest.update(gyr_rads, acc_mps2, dt_s)
        if not s.initialised:
            s.g_mps2 = list(acc_mps2)
        alpha_lp = p.lp_tau_s / (p.lp_tau_s + dt_s)
        g = paper_gravity_lp(s.g_mps2, acc_mps2, alpha_lp)            # (2)-(3)
        s.g_mps2 = list(g)
        s.lin_acc_mps2 = (acc_mps2[0] - g[0], acc_mps2[1] - g[1], acc_mps2[2] - g[2])   # (4)
        roll_ref, pitch_ref = paper_roll_pitch((-g[0], -g[1], -g[2]))  # (5)-(6)
        yaw_ref = None
        if mag_ut is not None:
            hi = p.hard_iron_ut
            b = (mag_ut[0] - hi[0], mag_ut[1] - hi[1], mag_ut[2] - hi[2])   # (1) applied
            yaw_ref = paper_yaw(b, roll_ref, pitch_ref)                  # (7)
        if not s.initialised:
            s.roll, s.pitch = roll_ref, pitch_ref
            s.yaw = yaw_ref if yaw_ref is not None else 0.0
            s.initialised = True
        else:
            gx, gy, gz = gyr_rads
            if p.euler_rates:
                sr, cr = math.sin(s.roll), math.cos(s.roll)
                cp = math.cos(s.pitch)
                cp = cp if abs(cp) > 1e-6 else math.copysign(1e-6, cp)
                tp = math.sin(s.pitch) / cp
                r_roll = gx + (gy * sr + gz * cr) * tp
                r_pitch = gy * cr - gz * sr
                r_yaw = (gy * sr + gz * cr) / cp
            else:
                r_roll, r_pitch, r_yaw = gx, gy, gz
            alpha = p.cf_tau_s / (p.cf_tau_s + dt_s)
            s.roll = paper_complementary(s.roll, r_roll, dt_s, roll_ref, alpha)         # (8)
            s.pitch = paper_complementary(s.pitch, r_pitch, dt_s, pitch_ref, alpha)
            if yaw_ref is not None:
                s.yaw = paper_complementary(s.yaw, r_yaw, dt_s, yaw_ref, alpha)
            else:
                s.yaw = wrap_pi(s.yaw + r_yaw * dt_s)
        self._q = quat_from_euler_zyx(s.roll, s.pitch, s.yaw)

    @property
    def quat(self) -> Quat:
        return self._q

    @property
    def euler(self) -> Vec3:
        """(roll, pitch, yaw) rad of the input frame relative to NED."""
        return self.state.roll, self.state.pitch, self.state.yaw

    @property
    def lin_acc_mps2(self) -> Vec3:
        """Eq. (4): linear acceleration a - g, input frame."""
        return self.state.lin_acc_mps2

    @property
    def rest(self) -> bool:
        return self._rest.rest

    @property
    def gyr_bias_rads(self) -> Vec3:
        return (0.0, 0.0, 0.0)

    @property
    def att_var(self) -> Vec3:
        return _NAN3


# --------------------------------------------------------------------------------------------------
# the default: quaternion filter with inertial-frame gravity low-pass, separate heading, bias KF
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class QuatParams:
    """Parameters of :class:`QuatFilter` (defaults from physics of the BNO055 class of MEMS sensors).

    Inclination: the specific force is rotated by the current 6D attitude into an almost-inertial frame and
    low-passed there (2nd-order, τ = ``tau_acc_s``): gravity is constant in that frame while linear
    accelerations of a vehicle that returns to where it was average out; the filtered direction is then
    aligned with NED up (the idea of VQF: D. Laidig, T. Seel, "VQF: Highly accurate IMU orientation
    estimation with bias estimation and magnetic disturbance rejection", Information Fusion 91, 2023;
    its reference code is MIT-licensed; this is our own implementation in one 6D quaternion).
    Acceleration rejection is that low-pass itself: the mean of a linear acceleration over a window is
    Δv / T, small for any vehicle that does not keep speeding up. A magnitude gate (``acc_reject_mps2``)
    is available but off: dropping only the large samples biases that mean (measured on BROAD trial 30,
    0.5 g gate: inclination RMSE 1.25° -> 14.9°).
    Heading: a separate scalar δ about NED down, first-order towards the magnetometer heading
    (τ = ``tau_mag_s``), so that magnetic disturbances never touch roll and pitch.
    Bias: a 3-state Kalman filter fed in motion by the inclination corrections (observable components only)
    and at rest by the low-passed gyroscope; ``bias_sigma_*`` are the steady-state standard deviations.
    The slow loop (bias Kalman filter, magnetometer) runs every ``slow_period_s``; the magnetometer may
    arrive at any lower rate (pass None when there is no new sample).
    """

    tau_acc_s: float = 3.0
    # 20 s, not VQF's 9 s: with the bias filter the gyro holds heading well over tens of seconds, while
    # magnetometer errors (residual calibration, a field that varies over the motion volume) average out
    # only over many positions. Simulator sweep (5 scenarios incl. a disturbance, heading RMS):
    # 9 s 0.97°, 15 s 0.91°, 20 s 0.90°, 25 s 0.90° (tests-style runs, seeds 10-14).
    tau_mag_s: float = 20.0
    slow_period_s: float = 0.02
    # gyroscope bias (Kalman filter)
    bias_est: bool = True
    bias_sigma_init_rads: float = 0.5 * _DEG
    bias_forgetting_s: float = 100.0
    bias_sigma_motion_rads: float = 0.1 * _DEG
    bias_sigma_rest_rads: float = 0.03 * _DEG
    bias_clip_rads: float = 2.0 * _DEG
    # rest detection
    rest: RestParams = field(default_factory=RestParams)
    # stationary alignment: when rest is first detected, take the gyro bias from the rest low-pass of the
    # gyro and re-level from the rest low-pass of the accelerometer (heading kept), as an INS aligns on the
    # ground (PX4 and ArduPilot calibrate the gyros at boot). Without it the drift of the turn-on bias
    # before rest is known (0.5-1 °/s over rest.min_s) stays as a tilt error that only the slow loop
    # (tau_acc_s) removes. The heading average is not restarted: that put one noisy magnetometer sample's
    # heading in at full gain (worse on 2 of 4 static simulator seeds).
    align_at_rest: bool = True
    # magnitude gate: skip the inclination correction while ||a| - g| exceeds this (off: see above), for at
    # most acc_reject_max_s, then accept again until |a| is back in range (recovery)
    acc_reject_mps2: float = math.inf
    acc_reject_max_s: float = 10.0
    # magnetic disturbance detection (norm and dip against a reference), rejection and recovery
    mag_dist_rejection: bool = True
    mag_current_tau_s: float = 0.05
    mag_ref_tau_s: float = 20.0
    mag_norm_th: float = 0.1
    mag_dip_th_rad: float = 10.0 * _DEG
    mag_new_s: float = 20.0
    mag_new_first_s: float = 5.0
    mag_new_min_gyr_rads: float = 20.0 * _DEG
    mag_min_undisturbed_s: float = 0.5
    mag_max_reject_s: float = 60.0
    mag_reject_factor: float = 2.0
    # magnetic declination (east positive): heading is referred to true north when set
    mag_declination_rad: float = 0.0
    # use the heading corrections as a measurement of the vertical gyro bias (not in VQF)
    mag_bias_est: bool = True
    # extrapolate the output over the sensor's own delay (group delay of its internal low-pass), s;
    # 0 = report the attitude at the time the sample was taken. A property of the sensor, not a tuning knob.
    output_lead_s: float = 0.0


@dataclass(slots=True)
class QuatState:
    """Mutable state of :class:`QuatFilter`. All vectors in the filter's 6D earth frame unless noted.

    ``q6`` maps the input frame to a frame whose vertical is NED down but whose heading is arbitrary;
    the output is Rz(δ) ⊗ q6. ``lp1``/``lp2`` are the direct-form-II-transposed states of the
    specific-force low-pass (rotated together with every correction so they stay in the q6 frame).
    """

    init: bool = False
    stale: bool = False                          # restart() pending: applied at the next sample
    fast: bool = False                           # after a restart: the running mean instead of the low-pass
    fast_n: int = 0
    fast_n0: int = 0                             # of them, the prior's
    fast_h2: float = 0.0                         # mean squared horizontal specific force since the restart
    fast_m: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    prior_s: float = 0.0                         # restart(): the stale attitude's weight, s of samples
    mag_prior_s: float = -1.0                    # the same for the heading, until its next sample (-1: none)
    # after a restart, while the heading's fast start lasts: the mean of the field's unit vectors in the 6D
    # earth frame, turned with every inclination correction since ([] until its first sample; None: none),
    # and the stale heading δ it started from with its share of the estimate
    mag_fast_e: list[float] | None = None
    mag_fast_d0: float = 0.0
    mag_fast_r: float = 1.0
    dt_nom: float = 0.0                          # slow average of the sample period (coefficients)
    qw: float = 1.0
    qx: float = 0.0
    qy: float = 0.0
    qz: float = 0.0
    delta: float = 0.0
    lp1: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    lp2: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    acc_reject_s: float = 0.0
    # rest detector (input frame)
    rgl: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    ral: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    rest_s: float = 0.0
    rest: bool = False
    aligned: bool = False                        # stationary alignment done (QuatParams.align_at_rest)
    # slow loop accumulators
    n_slow: int = 0
    t_slow: float = 0.0
    corr_x: float = 0.0
    corr_y: float = 0.0
    mag: Vec3 | None = None
    # bias Kalman filter (input frame, rad/s; P symmetric: p00 p01 p02 p11 p12 p22)
    bias: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    p: list[float] = field(default_factory=lambda: [math.nan] * 6)
    r_lp: list[float] = field(default_factory=lambda: [math.nan] * 12)     # LP(R rows 0, 1): (s1, s2) x 6
    rb_lp: list[float] = field(default_factory=lambda: [math.nan] * 4)
    r2_lp: list[float] = field(default_factory=lambda: [math.nan] * 4)      # LP1(R row 2), LP1(R row 2 · b)
    # magnetometer
    mag_norm: float = 0.0
    mag_dip: float = 0.0
    mag_ref_norm: float = 0.0
    mag_ref_dip: float = 0.0
    mag_cand_norm: float = -1.0
    mag_cand_dip: float = 0.0
    mag_cand_s: float = 0.0
    mag_undist_s: float = 0.0
    mag_reject_s: float = 0.0
    mag_disturbed: bool = True
    mag_k_init: float = 1.0
    mag_used: bool = False
    t_since_mag_s: float = math.inf
    mag_dt: float = 0.0                          # time since the last magnetometer update
    th_prev: Vec3 = (0.0, 0.0, 0.0)              # previous rotation increment (coning term)
    bridge_rp: float = 0.0                       # bridge(): its error's variance, roll and pitch (rad²)
    bridge_y: float = 0.0                        # and heading, at the bridge (decaying since, att_var)
    bridge_t_s: float = 0.0                      # time since the last bridge
    rate: Vec3 = (0.0, 0.0, 0.0)                 # last bias-corrected rate, input frame (for output_lead_s)


@dataclass(frozen=True)
class QuatCoeffs:
    """Coefficients derived from :class:`QuatParams` and the nominal sample period."""

    dt_s: float
    acc_b: tuple[float, float, float, float, float]
    slow_n: int
    slow_dt_s: float
    slow_b: tuple[float, float, float, float, float]
    k_rest: float
    k_mag: float                 # heading gain per slow step (models the heading loop for the bias filter)
    bias_p0: float
    bias_v: float
    bias_w_motion: float
    bias_w_rest: float
    acc_lo2: float
    acc_hi2: float


def quat_coeffs(p: QuatParams, dt_s: float) -> QuatCoeffs:
    """Derive the filter coefficients for a nominal sample period ``dt_s``."""
    n = max(1, int(round(p.slow_period_s / dt_s)))
    ts = n * dt_s
    v = (0.1 * _DEG) ** 2 * ts / p.bias_forgetting_s     # variance growth per slow step (VQF's choice)
    pm = p.bias_sigma_motion_rads ** 2
    pr = p.bias_sigma_rest_rads ** 2
    lo = max(G0_MPS2 - p.acc_reject_mps2, 0.0)
    hi = G0_MPS2 + p.acc_reject_mps2
    return QuatCoeffs(
        dt_s=dt_s, acc_b=butter2_coeffs(p.tau_acc_s, dt_s), slow_n=n, slow_dt_s=ts,
        slow_b=butter2_coeffs(p.tau_acc_s, ts), k_rest=gain_from_tau(p.rest.tau_s, dt_s),
        k_mag=gain_from_tau(p.tau_mag_s, ts), bias_p0=p.bias_sigma_init_rads ** 2,
        bias_v=v, bias_w_motion=pm * pm / v + pm, bias_w_rest=pr * pr / v + pr,
        acc_lo2=lo * lo, acc_hi2=hi * hi)


def _kf_scalar(b: list[float], p: list[float], h0: float, h1: float, h2: float, z: float, w: float,
               clip: float) -> None:
    """One scalar Kalman measurement z = h·b + noise(w) on bias b with symmetric covariance p (6 entries)."""
    p00, p01, p02, p11, p12, p22 = p
    ph0 = p00 * h0 + p01 * h1 + p02 * h2
    ph1 = p01 * h0 + p11 * h1 + p12 * h2
    ph2 = p02 * h0 + p12 * h1 + p22 * h2
    s = h0 * ph0 + h1 * ph1 + h2 * ph2 + w
    k0, k1, k2 = ph0 / s, ph1 / s, ph2 / s
    e = z - (h0 * b[0] + h1 * b[1] + h2 * b[2])
    e = clip if e > clip else (-clip if e < -clip else e)
    b[0] += k0 * e
    b[1] += k1 * e
    b[2] += k2 * e
    p[0] = p00 - k0 * ph0
    p[1] = p01 - k0 * ph1
    p[2] = p02 - k0 * ph2
    p[3] = p11 - k1 * ph1
    p[4] = p12 - k1 * ph2
    p[5] = p22 - k2 * ph2


def lp2_vec(x: Sequence[float], st: list[float], c: tuple[float, float, float, float, float]) -> list[float]:
    """Second-order low-pass of a vector; ``st`` holds (s1, s2) per component, NaN = start at x."""
    b0, b1, b2, a1, a2 = c
    out = []
    for i, xi in enumerate(x):
        j = 2 * i
        if st[j] != st[j]:                    # NaN: steady state for a constant input
            st[j] = (1.0 - b0) * xi
            st[j + 1] = (b2 - a2) * xi
        y = b0 * xi + st[j]
        st[j] = b1 * xi - a1 * y + st[j + 1]
        st[j + 1] = b2 * xi - a2 * y
        out.append(y)
    return out


#: the coefficients are recomputed when the nominal period has moved this far from theirs; where the
#: start-up leaves them differs between filters on the same samples (2.46 and 2.61 ms for 2.50 ms at
#: 400 Hz), which is why :meth:`QuatFilter.adopt` takes another's coefficients at a nominal rate within
#: twice this (1 % recomputed about 3 times a second at 400 Hz, to no measurable gain)
_COEFF_TOL = 0.05


def _convert_lp2(s1: float, s2: float, old: tuple[float, float, float, float, float],
                 new: tuple[float, float, float, float, float], r: float) -> tuple[float, float]:
    """The states (s1, s2) of a second-order low-pass (DF-II transposed, :func:`lp2_vec`) moved from
    coefficients ``old`` to ``new``, ``r`` = new period / old period: the last two outputs are recovered
    from the old states for a slowly varying input x ≈ y (s2 = (b2 − a2)·y1, s1 = (b1 + b2 − a1)·y1 −
    a2·y2), the older one placed at the new period on the same slope, and the new states built from them."""
    _, b1, b2, a1, a2 = old
    _, B1, B2, A1, A2 = new
    y1 = s2 / (b2 - a2)
    y2 = ((b1 + b2 - a1) * y1 - s1) / a2
    y2 = y1 - (y1 - y2) * r
    return (B1 + B2 - A1) * y1 - A2 * y2, (B2 - A2) * y1


class QuatFilter:
    """The default per-IMU estimator: gimbal-lock-free quaternion AHRS with bias estimation.

    Per sample (:meth:`update`): strapdown gyro integration, rest detection, specific force rotated into
    the 6D earth frame and low-passed there, full alignment of the filtered direction with up (the
    low-pass sets the time constant), states rotated along. Every ``slow_period_s``: bias Kalman filter
    and heading update from the newest magnetometer sample with disturbance detection (norm and dip
    against a slowly adapted reference), rejection for at most ``mag_max_reject_s``, recovery by
    accepting a new, consistent field seen while moving for ``mag_new_s``.

    Start-up: the first sample sets roll and pitch from the accelerometer at once; the heading gain starts
    at 1 and falls as 1/N until it reaches the steady gain (average of the first samples). When rest is
    first detected, a stationary alignment (``align_at_rest``) takes the gyro bias from the rest low-pass
    and re-levels from the accelerometer's, so the drift of the unknown turn-on bias before then does not
    stay in the attitude for several τ_acc.
    """

    def __init__(self, params: QuatParams | None = None) -> None:
        self.params = params or QuatParams()
        self._c: QuatCoeffs | None = None
        self.s = QuatState()
        self.reset_count = 0
        #: the input gyro's bias variance relative to the one sensor ``bias_sigma_*`` describe (att_var)
        self.gyr_var_scale = 1.0

    # -- protocol ------------------------------------------------------------------------------------
    def reset(self) -> None:
        self.s = QuatState()
        self.reset_count += 1

    def restart(self, prior_s: float = 0.0) -> None:
        """The attitude went stale over a silence of the input (a link outage, a board reset: the body turned
        and no gyro sample saw it). From the next sample the inclination and the heading are running means
        of their references, as the heading is at start-up, in which the stale attitude counts as
        ``prior_s`` seconds of samples (0: the next sample re-levels at once); the low-pass takes over
        once the mean spans ``tau_acc_s`` (``tau_mag_s`` for the heading). The heading's mean is of the
        field's directions in the 6D earth frame, turned with every inclination correction since, so that
        the heading is the mean field's at the current tilt: the first samples' tilt is the short mean's,
        in a manoeuvre tens of degrees off, and the mean of their own headings kept that for τ_mag
        (bench/link_gap.py). What belongs to the sensor is kept: the gyro bias and its covariance, the
        rest detector, the magnetometer's reference field. Counts in ``reset_count``; before the first
        sample there is nothing to restart.

        While the mean is short, :attr:`att_var` adds its own error: a manoeuvre's linear acceleration
        that the mean still holds, (h / g)² · τ_c / (T + τ_c) rad² with h² the mean squared horizontal
        specific force since the restart, T the span of the mean (the prior's included) and τ_c
        (``RESTART_TAU_C_S``) the time over which a manoeuvre's acceleration decorrelates."""
        if not self.s.init:
            return
        self.s.stale = True
        self.s.prior_s = max(0.0, float(prior_s))
        self.s.bridge_rp = self.s.bridge_y = 0.0     # (the restart's own variance takes over)
        self.reset_count += 1

    def bridge(self, gyr_rads: Sequence[float], dt_s: float, spread_rads: Sequence[float] = (0.0, 0.0, 0.0)
               ) -> None:
        """The input was silent for ``dt_s`` while the body turned (a gap of the link; a :meth:`restart`
        after a long one starts from the bridged attitude): the attitude turns through the gap by the mean
        rate ``gyr_rads`` (rad/s, input frame, the bias removed here), for which the pipeline gives the
        trapezoid of the rates either side. Nothing else changes: no rest, inclination or heading step, and
        no coning term across the gap.

        Its error, the rate's curvature over the gap, adds to :attr:`att_var`: a rotation vector of
        ``spread_rads`` · ``dt_s`` / 2 (input frame), where the pipeline gives the change of rate across
        the gap Δω (the trapezoid lies halfway between holding either side's rate; bench/bridge.py measures
        how often the error is within twice that), split by its direction in NED into inclination and
        heading, and corrected since as the filter corrects them (e^(-t/τ_acc); e^(-t/τ_mag) while the
        magnetometer is used)."""
        s = self.s
        if not s.init or dt_s <= 0.0:
            return
        b = s.bias
        tx, ty, tz = ((gyr_rads[0] - b[0]) * dt_s, (gyr_rads[1] - b[1]) * dt_s, (gyr_rads[2] - b[2]) * dt_s)
        q = (s.qw, s.qx, s.qy, s.qz)
        h = 0.5 * dt_s
        ex, ey, ez = quat_rotate(q, (spread_rads[0] * h, spread_rads[1] * h, spread_rads[2] * h))
        v_rp, v_y = self._bridge_var()
        s.bridge_rp = v_rp + 0.5 * (ex * ex + ey * ey)
        s.bridge_y = v_y + ez * ez
        s.bridge_t_s = 0.0
        s.th_prev = (0.0, 0.0, 0.0)                      # (no coning term across the gap)
        wn = math.sqrt(tx * tx + ty * ty + tz * tz)
        if wn <= 1e-15:
            return
        sk = math.sin(0.5 * wn) / wn
        w, x, y, z = quat_mul(q, (math.cos(0.5 * wn), tx * sk, ty * sk, tz * sk))
        n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
        s.qw, s.qx, s.qy, s.qz = w * n, x * n, y * n, z * n

    def _bridge_var(self) -> tuple[float, float]:
        """The bridges' error variance left now (roll and pitch, heading; rad²)."""
        s, p = self.s, self.params
        if not (s.bridge_rp or s.bridge_y):
            return 0.0, 0.0
        t = s.bridge_t_s
        k_y = math.exp(-2.0 * t / p.tau_mag_s) if s.mag_used and not s.mag_disturbed else 1.0
        return s.bridge_rp * math.exp(-2.0 * t / p.tau_acc_s), s.bridge_y * k_y

    @property
    def state(self) -> QuatState:
        """A copy of the full state (restorable with ``est.state = saved``)."""
        s = self.s
        return QuatState(**{f.name: (list(getattr(s, f.name)) if isinstance(getattr(s, f.name), list)
                                     else getattr(s, f.name)) for f in fields(QuatState)})

    @state.setter
    def state(self, saved: QuatState) -> None:
        self.s = QuatState(**{f.name: (list(getattr(saved, f.name)) if isinstance(getattr(saved, f.name), list)
                                       else getattr(saved, f.name)) for f in fields(QuatState)})

    @property
    def coeffs(self) -> QuatCoeffs | None:
        return self._c

    @property
    def quat6(self) -> Quat:
        """Input frame -> NED with the heading left arbitrary (no magnetometer): the 6D estimate."""
        s = self.s
        return (s.qw, s.qx, s.qy, s.qz)

    def set_attitude(self, q: Sequence[float]) -> None:
        """Replace the attitude (input frame -> NED), keeping the heading offset δ and the gyro bias: the
        pipeline's lane recovery after a faulty IMU is excluded (pipeline.py).

        The 6D earth frame turns with q6 by Δ = q6_new ⊗ q6_old*. The states kept in it (the specific-force
        low-pass; the bias filter's low-passed rows 0 and 1 of R, R·b, and its accumulated corrections)
        turn with Δ's twist about the vertical, its heading part. Left in the old frame, the low-pass's
        horizontal part (a manoeuvre's linear acceleration over τ_acc) pointed elsewhere after a heading
        change and tilted the estimate for about τ_acc (three IMUs with uncalibrated magnetometers, whose
        lanes' headings differ by tens of degrees). Δ's tilt is not applied to them: the low-pass would
        then still hold the old inclination and pull the new one back to it over τ_acc (three IMUs,
        calibrated: largest fused / healthy ratio 0.99–1.03 → 1.06–1.13)."""
        s = self.s
        s.mag_fast_e = None              # (a restart's field mean is of the old frame: the fast start goes on)
        h = -0.5 * s.delta
        c, sn = math.cos(h), math.sin(h)
        w, x, y, z = q
        qw, qx, qy, qz = c * w - sn * z, c * x - sn * y, c * y + sn * x, c * z + sn * w   # Rz(-δ) ⊗ q
        n = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw, qx, qy, qz = qw * n, qx * n, qy * n, qz * n
        dw, _, _, dz = quat_mul((qw, qx, qy, qz), (s.qw, -s.qx, -s.qy, -s.qz))
        s.qw, s.qx, s.qy, s.qz = qw, qx, qy, qz
        n = math.hypot(dw, dz)
        if n == 0.0:
            return                       # a half turn about a horizontal axis: no heading part
        dw, dz = dw / n, dz / n          # the turn's twist about the vertical (swing-twist)
        for st in (s.lp1, s.lp2):
            st[0], st[1], st[2] = quat_rotate((dw, 0.0, 0.0, dz), st)
        a00 = a11 = 1.0 - 2.0 * dz * dz  # cos ψ
        a10 = 2.0 * dw * dz              # sin ψ
        a01 = -a10
        rl, rb = s.r_lp, s.rb_lp
        if rl[0] == rl[0]:               # (NaN: not started)
            for j in range(6):           # (s1, s2) of R[0][c] at 2c + k, R[1][c] at 6 + 2c + k
                r0, r1 = rl[j], rl[6 + j]
                rl[j], rl[6 + j] = a00 * r0 + a01 * r1, a10 * r0 + a11 * r1
        if rb[0] == rb[0]:
            for k in range(2):
                r0, r1 = rb[k], rb[2 + k]
                rb[k], rb[2 + k] = a00 * r0 + a01 * r1, a10 * r0 + a11 * r1
        cx, cy = s.corr_x, s.corr_y          # the corrections since the last slow step (E frame x, y)
        s.corr_x, s.corr_y = a00 * cx + a01 * cy, a10 * cx + a11 * cy

    @property
    def heading_offset_rad(self) -> float:
        """δ, the heading offset of the output Rz(δ) ⊗ q6 (rad): only magnetometer corrections move it."""
        return self.s.delta

    def set_heading_offset(self, delta_rad: float) -> None:
        """Replace δ, the rest of the state kept: the pipeline undoes the heading corrections of a
        magnetometer the fusion set aside (pipeline.HeadingRewind)."""
        self.s.delta = (float(delta_rad) + math.pi) % (2.0 * math.pi) - math.pi
        self.s.mag_fast_e = None         # (a restart's field mean held the samples undone)

    def adopt(self, other: "QuatFilter") -> None:
        """Take over ``other``'s whole state (attitude, heading offset, low-pass, bias and its covariance,
        magnetometer references) and its ``tau_acc_s``: the pipeline's lane switch after an exclusion
        (pipeline.py), as an autopilot switches to another EKF lane.

        At the same rate (coefficient periods within 2 × ``_COEFF_TOL``) this filter becomes a copy,
        coefficients included. At another (the pipeline's lanes run at ``lane_rate_hz``) it keeps its
        own period, and the specific-force low-pass's states, which belong to their coefficients, are
        converted (:func:`_convert_lp2`). Copied as they were, another rate's states gave errors up to
        0.38° (RMS 0.19°) over 30 s of a simulated flight (50 Hz lane, 400 Hz filter, τ_acc 20 s;
        converted: 0.02° RMS). So is the span of a restart's running mean (its count of samples).
        """
        dt_nom, c = self.s.dt_nom, self._c
        co = other._c
        self.state = other.state
        self.gyr_var_scale = other.gyr_var_scale
        if self.params.tau_acc_s != other.params.tau_acc_s:
            self.params = replace(self.params, tau_acc_s=other.params.tau_acc_s)
            if c is not None:
                c = quat_coeffs(self.params, c.dt_s)
        if not dt_nom or c is None or co is None or abs(co.dt_s - c.dt_s) <= 2.0 * _COEFF_TOL * c.dt_s:
            self._c = co if co is not None else c
            return
        s = self.s
        s.dt_nom = dt_nom
        self._c = c
        r = c.dt_s / co.dt_s
        l1, l2 = s.lp1, s.lp2
        for i in range(3):
            l1[i], l2[i] = _convert_lp2(l1[i], l2[i], co.acc_b, c.acc_b, r)
        if s.fast:
            # the restart's running mean counts samples: the same span in this filter's periods (counted
            # as the lane's, a 50 Hz lane's mean spanned half its time in a 100 Hz filter, which then took
            # a manoeuvre's linear acceleration at twice the lane's weight: 5.9° against 3.5–3.8° for the
            # lanes, bench/fault_combos.py --seed 3, case 25)
            s.fast_n = int(round(s.fast_n / r))
            s.fast_n0 = int(round(s.fast_n0 / r))

    def set_tau_acc(self, tau_s: float, gyr_var_scale: float = 1.0) -> None:
        """Change the inclination low-pass's time constant ``tau_acc_s`` in flight: the pipeline derives it
        from the number of IMUs the virtual IMU averages (pipeline.py, ``tau_acc_scaling``), whose gyro
        has ``gyr_var_scale`` of one sensor's bias variance (for :attr:`att_var`). The low-passes that run
        on τ_acc (the specific force, and the bias filter's LP(R), LP(R·b)) are converted to the new
        coefficients with their last outputs kept (:func:`_convert_lp2`), so the attitude does not step."""
        self.gyr_var_scale = gyr_var_scale
        if tau_s == self.params.tau_acc_s:
            return
        self.params = replace(self.params, tau_acc_s=tau_s)
        c = self._c
        if c is None:
            return                       # before the first sample: the coefficients come with it
        n = quat_coeffs(self.params, c.dt_s)
        self._c = n
        s = self.s
        l1, l2 = s.lp1, s.lp2
        for i in range(3):
            l1[i], l2[i] = _convert_lp2(l1[i], l2[i], c.acc_b, n.acc_b, 1.0)
        for st in (s.r_lp, s.rb_lp):
            if st[0] == st[0]:           # (NaN: not started, starts at its input)
                for j in range(0, len(st), 2):
                    st[j], st[j + 1] = _convert_lp2(st[j], st[j + 1], c.slow_b, n.slow_b, 1.0)

    def set_gyr_bias(self, b: Sequence[float]) -> None:
        """Replace the gyro bias estimate (input frame, rad/s; clipped at ``bias_clip_rads``), keeping its
        covariance: after an exclusion the pipeline hands the healthy lane's estimate over (pipeline.py)."""
        clip = self.params.bias_clip_rads
        self.s.bias = [min(clip, max(-clip, float(x))) for x in b]

    def resume_gyr_bias(self, b: Sequence[float], var_rad2s2: Sequence[float]) -> None:
        """Take over a bias estimate (input frame, rad/s, clipped) with its variance per axis (rad²/s², at
        least the rest's ``bias_sigma_rest_rads``²) that another process learned on the same sensors
        (resume.py): before the first sample or at any time after it. The stationary alignment replaces
        it as it replaces any estimate."""
        self.set_gyr_bias(b)
        lo = self.params.bias_sigma_rest_rads ** 2
        v = [max(lo, float(x)) for x in var_rad2s2]
        self.s.p = [v[0], 0.0, 0.0, v[1], 0.0, v[2]]

    def shift_gyr_bias(self, d: Sequence[float]) -> None:
        """Move the gyro bias estimate by ``d`` (input frame, rad/s): the input's own bias moved by that much
        (the virtual IMU's offset release, :attr:`vimu_mav.fusion.VirtualImu.gyr_bias_shift_rads`; the
        lane switch, pipeline.py).

        The filter continues as if its input had carried the shift all along: the low-passes that hold
        the bias estimate (LP(R·b) of the bias filter's motion measurement, LP1(R row 2 · b) of the heading
        one) and the rest low-pass of the gyro move with it. Shifting the estimate alone made the next
        bias measurements wrong by the low-passes' lag (τ_acc): a fused attitude 0.24° from the lane it
        adopted 15 s before (2 × 400 Hz, τ_acc 20 s)."""
        s = self.s
        b = s.bias
        clip = self.params.bias_clip_rads
        nb = [min(clip, max(-clip, b[i] + float(d[i]))) for i in range(3)]
        e = (nb[0] - b[0], nb[1] - b[1], nb[2] - b[2])
        s.bias = nb
        # linear filters: the state for input R·(b + e) is the state for R·b plus the state for R times e
        r, rb = s.r_lp, s.rb_lp
        if rb[0] == rb[0] and r[0] == r[0]:
            for row in (0, 1):
                for j in (0, 1):
                    rb[2 * row + j] += sum(r[2 * (3 * row + c) + j] * e[c] for c in range(3))
        r2 = s.r2_lp
        if r2[0] == r2[0]:
            r2[3] += r2[0] * e[0] + r2[1] * e[1] + r2[2] * e[2]
        g = s.rgl
        g[0] += e[0]
        g[1] += e[1]
        g[2] += e[2]

    @property
    def quat(self) -> Quat:
        """Input frame -> NED (9D when a magnetometer has been used, else the 6D estimate)."""
        s = self.s
        h = 0.5 * s.delta
        c, sn = math.cos(h), math.sin(h)
        w, x, y, z = s.qw, s.qx, s.qy, s.qz
        q = (c * w - sn * z, c * x - sn * y, c * y + sn * x, c * z + sn * w)
        lead = self.params.output_lead_s
        if lead:
            wx, wy, wz = s.rate
            wn = math.sqrt(wx * wx + wy * wy + wz * wz)
            if wn > 1e-12:
                ha = 0.5 * wn * lead
                sk = math.sin(ha) / wn
                q = quat_mul(q, (math.cos(ha), wx * sk, wy * sk, wz * sk))
        return q

    @property
    def rest(self) -> bool:
        return self.s.rest

    @property
    def mag_disturbed(self) -> bool:
        return self.s.mag_disturbed

    @property
    def mag_used(self) -> bool:
        return self.s.mag_used

    @property
    def gyr_bias_rads(self) -> Vec3:
        b = self.s.bias
        return (b[0], b[1], b[2])

    @property
    def att_var(self) -> Vec3:
        """Model (not a measurement): inclination floor (0.3°)² plus bias uncertainty over τ_acc; heading
        (1°)² plus bias uncertainty over τ_mag while the magnetometer is used, growing without it; after a
        :meth:`restart`, plus the short mean's own error in both; after a :meth:`bridge`, plus its error
        (see there)."""
        s, p = self.s, self.params
        pb = s.p[0] + s.p[3] + s.p[5]
        pb = ((self.params.bias_sigma_init_rads ** 2) * 3 if pb != pb else pb) * self.gyr_var_scale
        v_rp = (0.3 * _DEG) ** 2 + pb / 3.0 * p.tau_acc_s ** 2
        v_fast = 0.0
        if s.fast:                       # restart(): the linear acceleration the short mean still holds
            t_c = RESTART_TAU_C_S
            v_fast = s.fast_h2 / (G0_MPS2 * G0_MPS2) * t_c / (s.fast_n * s.dt_nom + t_c)
        if s.mag_used and not s.mag_disturbed:
            v_y = (1.0 * _DEG) ** 2 + pb / 3.0 * p.tau_mag_s ** 2
        elif s.mag_used and s.t_since_mag_s < math.inf:
            v_y = (1.0 * _DEG) ** 2 + pb / 3.0 * (p.tau_mag_s + s.t_since_mag_s) ** 2
        else:
            v_y = math.nan
        if v_fast:                       # (the tilt compensation passes a tilt on to the heading, by 1/cos dip)
            v_rp += v_fast
            if v_y == v_y:               # (no heading yet: NaN, the one math.nan)
                v_y += v_fast / max(math.cos(s.mag_dip) ** 2, 0.1)
        if s.bridge_rp or s.bridge_y:    # bridge(): a gap's rotation, the trapezoid's error
            b_rp, b_y = self._bridge_var()
            v_rp += b_rp
            v_y += b_y
        return (v_rp, v_rp, v_y)

    # -- online update ---------------------------------------------------------------------------------
    def _start(self, acc: Sequence[float], dt_s: float) -> None:
        s = self.s
        s.qw, s.qx, s.qy, s.qz = tilt_quat_from_acc(acc)
        self._lp_steady(math.sqrt(acc[0] ** 2 + acc[1] ** 2 + acc[2] ** 2))
        s.rgl = [0.0, 0.0, 0.0]
        s.ral = list(acc)
        if s.p[0] != s.p[0]:                     # (not resumed: resume_gyr_bias set the bias and its variance)
            s.p = [self.params.bias_sigma_init_rads ** 2, 0.0, 0.0,
                   self.params.bias_sigma_init_rads ** 2, 0.0, self.params.bias_sigma_init_rads ** 2]
        s.mag_reject_s = self.params.mag_max_reject_s   # until a reference field exists: reduced gain
        s.init = True
        # the start is a restart without a prior (:meth:`_restart`): a service restarted in flight starts on
        # a manoeuvre; the stationary alignment ends both means on the ground (:meth:`_align`)
        s.stale = True
        s.prior_s = 0.0

    def _lp_steady(self, an: float) -> None:
        """The specific-force low-pass at steady state for a constant input (0, 0, −an)."""
        b0, b1, b2, a1, a2 = self._c.acc_b  # type: ignore[union-attr]
        self.s.lp1 = [0.0, 0.0, -(1.0 - b0) * an]
        self.s.lp2 = [0.0, 0.0, -(b2 - a2) * an]

    def _restart(self, acc: Sequence[float]) -> None:
        """:meth:`restart` at the first sample after it: the inclination's fast start (:meth:`_fast_level`),
        the bias filter's motion low-passes started again (they hold R·b over the stale attitude), the
        heading's fast start again."""
        s = self.s
        s.stale = False
        ax, ay, az = acc
        # the stale vertical, worth prior_s of samples (the mean is kept turned onto up)
        s.fast_n = s.fast_n0 = int(round(s.prior_s / s.dt_nom)) if s.dt_nom > 0.0 else 0
        s.fast_h2 = 0.0
        s.fast = s.prior_s < self.params.tau_acc_s          # (else the low-pass goes on)
        s.fast_m = [0.0, 0.0, -math.sqrt(ax * ax + ay * ay + az * az)]
        s.r_lp = [math.nan] * 12
        s.rb_lp = [math.nan] * 4
        s.r2_lp = [math.nan] * 4
        s.corr_x = s.corr_y = 0.0
        s.acc_reject_s = 0.0
        s.th_prev = (0.0, 0.0, 0.0)
        s.mag_prior_s = s.prior_s
        s.mag_fast_e = []

    def _fast_level(self, w: float, x: float, y: float, z: float, ex: float, ey: float, ez: float,
                    dt_s: float) -> Quat:
        """The inclination after a :meth:`restart`: the running mean of the specific force (6D earth frame)
        since the restart (the stale vertical counting as ``prior_s`` of samples), in place of the low-pass,
        aligned with up at every sample (heading kept); once the mean spans ``tau_acc_s``, the low-pass
        starts on it at steady state. A mean over the last T s holds a manoeuvre's linear acceleration as
        Δv / T; the low-pass started at steady state on the first sample held all of it and forgot it over
        τ_acc. The corrections are no bias measurements (the bias filter skips the motion update meanwhile)."""
        s = self.s
        n = s.fast_n = s.fast_n + 1
        k = 1.0 / n
        s.fast_h2 += (ex * ex + ey * ey - s.fast_h2) / (n - s.fast_n0)
        m = s.fast_m
        fx, fy, fz = m[0] + k * (ex - m[0]), m[1] + k * (ey - m[1]), m[2] + k * (ez - m[2])
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        if fn > 0.0:
            c = _up_turn(fx / fn, fy / fn, fz / fn)
            w, x, y, z = _turned(c, (w, x, y, z))
            if s.mag_fast_e:
                self._turn_mag_mean(c)
        s.fast_m = [0.0, 0.0, -fn]                # the mean, turned with the correction onto up
        if n * s.dt_nom >= self.params.tau_acc_s:
            s.fast = False
            self._lp_steady(fn)
        return (w, x, y, z)

    def _turn_mag_mean(self, c: tuple[float, float, float]) -> None:
        """An inclination correction (c_w, c_x, c_y, 0) turns the 6D earth frame: the field mean of the
        heading's fast start after a restart turns with it, as if its samples were seen at today's tilt."""
        m = self.s.mag_fast_e
        m[0], m[1], m[2] = quat_rotate((c[0], c[1], c[2], 0.0), m)  # type: ignore[index]

    def _mag_mean_heading(self) -> float:
        """The heading δ (rad) of the fast start's field mean (``mag_fast_e``, not empty) and of the stale
        heading it started from, each by its share."""
        s = self.s
        fm, d0 = s.mag_fast_e, s.mag_fast_d0
        dm = self.params.mag_declination_rad - math.atan2(fm[1], fm[0]) - d0  # type: ignore[index]
        return d0 + (1.0 - s.mag_fast_r) * ((dm + math.pi) % (2.0 * math.pi) - math.pi)

    def _align(self, w: float, x: float, y: float, z: float) -> Quat:
        """Stationary alignment at the first rest (``QuatParams.align_at_rest``); returns the re-levelled
        q6 (heading kept).

        Bias ← the rest low-pass of the gyro (input frame) with the rest variance; inclination ← the rest
        low-pass of the specific force, by the rotation about a horizontal axis that takes it onto up (the
        correction of step 3 applied in full); specific-force low-pass at steady state; the bias filter's
        motion low-passes restart (they hold R·b of the old bias). The start's running means end here
        (:meth:`_start`): the inclination is the rest's, and the heading's fast start goes on as the mean
        of each sample's own heading from the field mean's, turned onto the new tilt (a heading at the
        current tilt carries the tilt's transient errors in a manoeuvre, where each sample's own
        averages them).
        """
        s, p = self.s, self.params
        s.aligned = True
        clip = p.bias_clip_rads
        s.bias = [min(clip, max(-clip, g)) for g in s.rgl]
        pr = p.bias_sigma_rest_rads ** 2
        s.p = [pr, 0.0, 0.0, pr, 0.0, pr]
        s.r_lp = [math.nan] * 12
        s.rb_lp = [math.nan] * 4
        s.r2_lp = [math.nan] * 4
        ax, ay, az = s.ral
        an = math.sqrt(ax * ax + ay * ay + az * az)
        if an > 0.0:
            vx, vy, vz = quat_rotate((w, x, y, z), (ax / an, ay / an, az / an))
            if 0.5 * (1.0 - vz) > 1e-12:
                c = _up_turn(vx, vy, vz)
                w, x, y, z = _turned(c, (w, x, y, z))
                if s.mag_fast_e:
                    self._turn_mag_mean(c)
            self._lp_steady(an)
        s.fast = False
        if s.mag_fast_e:
            s.delta = (self._mag_mean_heading() + math.pi) % (2.0 * math.pi) - math.pi
        s.mag_fast_e = None
        log.debug("stationary alignment: gyro bias %s °/s", [round(b / _DEG, 3) for b in s.bias])
        return (w, x, y, z)

    def update(self, gyr_rads: Sequence[float], acc_mps2: Sequence[float],
               mag_ut: Sequence[float] | None, dt_s: float) -> None:
        """One sample: gyro (rad/s), specific force (m/s²), magnetometer (µT, or None), period (s)."""
        c = self._c
        if dt_s <= 0.0:
            return
        s = self.s
        # coefficients follow the nominal period (a slow average of dt), not every jittered sample;
        # the strapdown step always uses the actual dt
        s.dt_nom = dt_s if s.dt_nom == 0.0 else s.dt_nom + 0.01 * (dt_s - s.dt_nom)
        if c is None or abs(s.dt_nom - c.dt_s) > _COEFF_TOL * c.dt_s:
            c = self._c = quat_coeffs(self.params, s.dt_nom)
        if not s.init:
            self._start(acc_mps2, dt_s)
        if s.stale:
            self._restart(acc_mps2)
        gx, gy, gz = gyr_rads
        ax, ay, az = acc_mps2
        bias = s.bias
        wx = gx - bias[0]
        wy = gy - bias[1]
        wz = gz - bias[2]
        if self.params.output_lead_s:
            s.rate = (wx, wy, wz)

        # 1) strapdown: q6 <- q6 ⊗ exp(½ θ), θ = ω dt + (1/12) θ_prev × ω dt (two-sample coning term)
        w, x, y, z = s.qw, s.qx, s.qy, s.qz
        tx_, ty_, tz_ = wx * dt_s, wy * dt_s, wz * dt_s
        # (Ignagni/Savage: a sample is the mean rate over its interval, so consecutive increments that
        # do not share an axis leave a non-commutativity error; measured on BROAD at 100 Hz: 9D total
        # 1.65° -> 1.35°, at 285.7 Hz 1.094° -> 1.090°)
        px, py, pz = s.th_prev
        s.th_prev = (tx_, ty_, tz_)
        tx_, ty_, tz_ = (tx_ + (py * tz_ - pz * ty_) / 12.0, ty_ + (pz * tx_ - px * tz_) / 12.0,
                         tz_ + (px * ty_ - py * tx_) / 12.0)
        wn = math.sqrt(tx_ * tx_ + ty_ * ty_ + tz_ * tz_)
        if wn > 1e-15:
            ha = 0.5 * wn
            dw = math.cos(ha)
            sk = math.sin(ha) / wn
            dx, dy, dz = tx_ * sk, ty_ * sk, tz_ * sk
            w, x, y, z = (w * dw - x * dx - y * dy - z * dz,
                          w * dx + x * dw + y * dz - z * dy,
                          w * dy - x * dz + y * dw + z * dx,
                          w * dz + x * dy - y * dx + z * dw)

        # 2) rest detection: squared deviation from a first-order low-pass (input frame)
        k = c.k_rest
        rgl, ral = s.rgl, s.ral
        rgl[0] += k * (gx - rgl[0])
        rgl[1] += k * (gy - rgl[1])
        rgl[2] += k * (gz - rgl[2])
        ral[0] += k * (ax - ral[0])
        ral[1] += k * (ay - ral[1])
        ral[2] += k * (az - ral[2])
        e0, e1, e2 = gx - rgl[0], gy - rgl[1], gz - rgl[2]
        f0, f1, f2 = ax - ral[0], ay - ral[1], az - ral[2]
        rp = self.params.rest
        mr = rp.max_rate_rads
        if (e0 * e0 + e1 * e1 + e2 * e2 >= rp.th_gyr_rads * rp.th_gyr_rads
                or f0 * f0 + f1 * f1 + f2 * f2 >= rp.th_acc_mps2 * rp.th_acc_mps2
                or rgl[0] > mr or rgl[0] < -mr or rgl[1] > mr or rgl[1] < -mr or rgl[2] > mr or rgl[2] < -mr):
            s.rest_s = 0.0
            s.rest = False
        else:
            s.rest_s += dt_s
            if s.rest_s >= rp.min_s:
                s.rest = True
                if not s.aligned and self.params.align_at_rest:
                    w, x, y, z = self._align(w, x, y, z)

        # 3) inclination: specific force in the 6D earth frame, low-pass there, align with up
        an2 = ax * ax + ay * ay + az * az
        if c.acc_lo2 <= an2 <= c.acc_hi2:
            s.acc_reject_s = 0.0
            use_acc = True
        elif s.acc_reject_s <= self.params.acc_reject_max_s:
            s.acc_reject_s += dt_s              # gated: gyro only, for at most acc_reject_max_s
            use_acc = False
        else:
            use_acc = True                      # recovery: accept again until |a| is back in range
        if use_acc:
            tx = 2.0 * (y * az - z * ay)
            ty = 2.0 * (z * ax - x * az)
            tz = 2.0 * (x * ay - y * ax)
            ex = ax + w * tx + y * tz - z * ty
            ey = ay + w * ty + z * tx - x * tz
            ez = az + w * tz + x * ty - y * tx
        if use_acc and s.fast:
            w, x, y, z = self._fast_level(w, x, y, z, ex, ey, ez, dt_s)
        elif use_acc:
            b0, b1, b2, a1, a2 = c.acc_b
            l1, l2 = s.lp1, s.lp2
            fx = b0 * ex + l1[0]
            fy = b0 * ey + l1[1]
            fz = b0 * ez + l1[2]
            s1x = b1 * ex - a1 * fx + l2[0]
            s1y = b1 * ey - a1 * fy + l2[1]
            s1z = b1 * ez - a1 * fz + l2[2]
            s2x = b2 * ex - a2 * fx
            s2y = b2 * ey - a2 * fy
            s2z = b2 * ez - a2 * fz
            fn = math.sqrt(fx * fx + fy * fy + fz * fz)
            if fn > 0.0:
                vx, vy, vz = fx / fn, fy / fn, fz / fn
                # rotation taking v onto up (0, 0, -1): c ∝ (1 - v_z, -v_y, v_x, 0)
                cw2 = 0.5 * (1.0 - vz)
                if cw2 > 1e-12:
                    cw = math.sqrt(cw2)
                    cx = -0.5 * vy / cw
                    cy = 0.5 * vx / cw
                else:
                    cw, cx, cy = 0.0, 1.0, 0.0
                w, x, y, z = (cw * w - cx * x - cy * y,
                              cw * x + cx * w + cy * z,
                              cw * y - cx * z + cy * w,
                              cw * z + cx * y - cy * x)
                if s.mag_fast_e:
                    self._turn_mag_mean((cw, cx, cy))
                # rotation vector of the correction (E frame), accumulated for the bias filter
                rx, ry = 2.0 * cx, 2.0 * cy
                if cw < 0.9999:                   # large correction: exact rotation of the states
                    q_c = (cw, cx, cy, 0.0)
                    s1x, s1y, s1z = quat_rotate(q_c, (s1x, s1y, s1z))
                    s2x, s2y, s2z = quat_rotate(q_c, (s2x, s2y, s2z))
                    ang = 2.0 * math.acos(max(-1.0, min(1.0, cw)))
                    sn = math.sqrt(cx * cx + cy * cy)
                    rx, ry = (ang * cx / sn, ang * cy / sn) if sn > 0.0 else (0.0, 0.0)
                else:                             # small angle: s += r × s, r = (rx, ry, 0)
                    s1x, s1y, s1z = s1x + ry * s1z, s1y - rx * s1z, s1z + rx * s1y - ry * s1x
                    s2x, s2y, s2z = s2x + ry * s2z, s2y - rx * s2z, s2z + rx * s2y - ry * s2x
                s.corr_x += rx
                s.corr_y += ry
            l1[0], l1[1], l1[2] = s1x, s1y, s1z
            l2[0], l2[1], l2[2] = s2x, s2y, s2z

        n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
        s.qw, s.qx, s.qy, s.qz = w * n, x * n, y * n, z * n

        # 4) slow loop: bias filter and magnetometer
        if mag_ut is not None:
            s.mag = mag_ut  # type: ignore[assignment]
        s.t_slow += dt_s
        s.n_slow += 1
        if s.bridge_rp or s.bridge_y:
            s.bridge_t_s += dt_s
            if s.bridge_t_s > 5.0 * self.params.tau_acc_s:       # (e^-10 of it left)
                s.bridge_rp = 0.0
                if s.mag_used and s.bridge_t_s > 5.0 * self.params.tau_mag_s:
                    s.bridge_y = 0.0
        if s.n_slow >= c.slow_n:
            self._slow(c)

    def _slow(self, c: QuatCoeffs) -> None:
        s, p = self.s, self.params
        ts = s.t_slow
        w, x, y, z = s.qw, s.qx, s.qy, s.qz
        if p.bias_est:
            b = s.bias
            P = s.p
            # rows 0 and 1 of R (input -> 6D earth), and their product with the bias estimate
            r00 = 1.0 - 2.0 * (y * y + z * z)
            r01 = 2.0 * (x * y - w * z)
            r02 = 2.0 * (x * z + w * y)
            r10 = 2.0 * (x * y + w * z)
            r11 = 1.0 - 2.0 * (x * x + z * z)
            r12 = 2.0 * (y * z - w * x)
            r20 = 2.0 * (x * z - w * y)
            r21 = 2.0 * (y * z + w * x)
            r22 = 1.0 - 2.0 * (x * x + y * y)
            r2 = s.r2_lp
            if r2[0] != r2[0]:
                r2[0], r2[1], r2[2] = r20, r21, r22
                r2[3] = r20 * b[0] + r21 * b[1] + r22 * b[2]
            km = c.k_mag
            r2[0] += km * (r20 - r2[0])
            r2[1] += km * (r21 - r2[1])
            r2[2] += km * (r22 - r2[2])
            r2[3] += km * (r20 * b[0] + r21 * b[1] + r22 * b[2] - r2[3])
            rl = lp2_vec((r00, r01, r02, r10, r11, r12), s.r_lp, c.slow_b)
            rb = lp2_vec((r00 * b[0] + r01 * b[1] + r02 * b[2], r10 * b[0] + r11 * b[1] + r12 * b[2]),
                          s.rb_lp, c.slow_b)
            v, p0 = c.bias_v, c.bias_p0
            if P[0] < p0:
                P[0] += v
            if P[3] < p0:
                P[3] += v
            if P[5] < p0:
                P[5] += v
            clip = p.bias_clip_rads
            if s.rest:
                wr = c.bias_w_rest
                g = s.rgl
                _kf_scalar(b, P, 1.0, 0.0, 0.0, g[0], wr, clip)
                _kf_scalar(b, P, 0.0, 1.0, 0.0, g[1], wr, clip)
                _kf_scalar(b, P, 0.0, 0.0, 1.0, g[2], wr, clip)
            elif ts > 0.0 and s.acc_reject_s == 0.0 and not s.fast:
                # the corrections undo the drift LP(R (b_true - b)); measurement of LP(R) b_true:
                wm = c.bias_w_motion
                _kf_scalar(b, P, rl[0], rl[1], rl[2], -s.corr_x / ts + rb[0], wm, clip)
                _kf_scalar(b, P, rl[3], rl[4], rl[5], -s.corr_y / ts + rb[1], wm, clip)
            for i in range(3):
                b[i] = clip if b[i] > clip else (-clip if b[i] < -clip else b[i])
        s.corr_x = s.corr_y = 0.0
        s.n_slow = 0
        s.t_slow = 0.0
        s.t_since_mag_s += ts
        s.mag_dt += ts

        m = s.mag
        if m is None:
            return
        s.mag = None
        tm = s.mag_dt                           # the magnetometer's own period (any rate ≤ slow loop)
        s.mag_dt = 0.0
        mx, my, mz = m
        tx = 2.0 * (y * mz - z * my)
        ty = 2.0 * (z * mx - x * mz)
        tz = 2.0 * (x * my - y * mx)
        en = mx + w * tx + y * tz - z * ty
        ee = my + w * ty + z * tx - x * tz
        ed = mz + w * tz + x * ty - y * tx
        norm = math.sqrt(en * en + ee * ee + ed * ed)
        if norm == 0.0:
            return
        k = k_mag = gain_from_tau(p.tau_mag_s, tm)
        if p.mag_dist_rejection:
            k = self._mag_disturbance(norm, math.asin(ed / norm), tm, k)
        # heading disagreement: Rz(δ) must bring the horizontal field onto north
        dis = p.mag_declination_rad - math.atan2(ee, en) - s.delta
        dis = (dis + math.pi) % (2.0 * math.pi) - math.pi
        if s.mag_prior_s >= 0.0:                 # restart(): the stale heading worth mag_prior_s of samples
            s.mag_k_init = 1.0 / (1.0 + s.mag_prior_s / tm) if tm > 0.0 else 1.0
            s.mag_prior_s = -1.0
        kd = k
        if s.mag_k_init != 0.0:                  # fast start: gain at least 1/N for the first samples
            if k < s.mag_k_init:
                k = kd = s.mag_k_init
            fm = s.mag_fast_e
            if fm is not None:
                # after a restart: the heading of the mean field, each sample seen at today's tilt (the
                # first samples' tilt is the restart's short mean: their own headings, averaged, kept its
                # error for τ_mag), blended with the stale heading by its share (the running mean
                # δ ← δ + k (h − δ) split into the stale heading, share r ← (1 − k) r, and the samples')
                ux, uy, uz = en / norm, ee / norm, ed / norm
                if not fm:
                    fm.extend((ux, uy, uz))
                    s.mag_fast_d0, s.mag_fast_r = s.delta, 1.0 - k
                else:
                    r = s.mag_fast_r = (1.0 - k) * s.mag_fast_r
                    g = k / (1.0 - r)
                    fm[0] += g * (ux - fm[0])
                    fm[1] += g * (uy - fm[1])
                    fm[2] += g * (uz - fm[2])
                dis = self._mag_mean_heading() - s.delta
                dis = (dis + math.pi) % (2.0 * math.pi) - math.pi
                kd = 1.0                         # (δ is the mean's: no correction by a gain, no bias measurement)
            s.mag_k_init = s.mag_k_init / (s.mag_k_init + 1.0)
            if s.mag_k_init * p.tau_mag_s < tm:
                s.mag_k_init = 0.0
                s.mag_fast_e = None
        if k > 0.0:
            if (p.bias_est and p.mag_bias_est and s.mag_k_init == 0.0 and k == k_mag and kd == k and not s.rest
                    and s.r2_lp[0] == s.r2_lp[0]):
                # heading corrections undo the vertical drift LP1(R (b_true - b))_z: a measurement of the
                # bias component about the vertical, unobservable from the accelerometer alone
                r2 = s.r2_lp
                _kf_scalar(s.bias, s.p, r2[0], r2[1], r2[2], -k * dis / tm + r2[3], c.bias_w_motion,
                           p.bias_clip_rads)
            s.delta = (s.delta + kd * dis + math.pi) % (2.0 * math.pi) - math.pi
            s.mag_used = True
            s.t_since_mag_s = 0.0

    def _mag_disturbance(self, norm: float, dip: float, ts: float, k: float) -> float:
        """Disturbance detection from field norm and dip (``ts``: time since the previous magnetometer
        update); returns the heading gain to use."""
        s, p = self.s, self.params
        k_ref = gain_from_tau(p.mag_ref_tau_s, ts)
        if s.mag_cand_norm < 0.0:               # first sample
            s.mag_norm, s.mag_dip = norm, dip
        kc = gain_from_tau(p.mag_current_tau_s, ts)
        s.mag_norm += kc * (norm - s.mag_norm)
        s.mag_dip += kc * (dip - s.mag_dip)
        norm, dip = s.mag_norm, s.mag_dip
        if (abs(norm - s.mag_ref_norm) < p.mag_norm_th * s.mag_ref_norm
                and abs(dip - s.mag_ref_dip) < p.mag_dip_th_rad):
            s.mag_undist_s += ts
            if s.mag_undist_s >= p.mag_min_undisturbed_s:
                s.mag_disturbed = False
                s.mag_ref_norm += k_ref * (norm - s.mag_ref_norm)
                s.mag_ref_dip += k_ref * (dip - s.mag_ref_dip)
        else:
            s.mag_undist_s = 0.0
            s.mag_disturbed = True
        # a new homogeneous field: consistent for mag_new_s while turning (so not a local magnet at rest)
        if (abs(norm - s.mag_cand_norm) < p.mag_norm_th * s.mag_cand_norm
                and abs(dip - s.mag_cand_dip) < p.mag_dip_th_rad):
            g = s.rgl
            # only while turning: a field that stays consistent over many orientations is homogeneous
            # (a reference learned at rest would be the local field of that one spot; measured worse on
            # BROAD, where the lab field differs between the rest spot and the motion volume)
            if g[0] * g[0] + g[1] * g[1] + g[2] * g[2] >= p.mag_new_min_gyr_rads ** 2:
                s.mag_cand_s += ts
            s.mag_cand_norm += k_ref * (norm - s.mag_cand_norm)
            s.mag_cand_dip += k_ref * (dip - s.mag_cand_dip)
            if s.mag_disturbed and (s.mag_cand_s >= p.mag_new_s or
                                    (s.mag_ref_norm == 0.0 and s.mag_cand_s >= p.mag_new_first_s)):
                s.mag_ref_norm, s.mag_ref_dip = s.mag_cand_norm, s.mag_cand_dip
                s.mag_disturbed = False
                s.mag_undist_s = p.mag_min_undisturbed_s
                log.debug("magnetometer: new reference field %.1f µT, dip %.1f°", norm, dip / _DEG)
        else:
            s.mag_cand_s = 0.0
            s.mag_cand_norm, s.mag_cand_dip = norm, dip
        if s.mag_disturbed:
            if s.mag_reject_s <= p.mag_max_reject_s:
                s.mag_reject_s += ts
                return 0.0
            return k / p.mag_reject_factor
        s.mag_reject_s = max(s.mag_reject_s - p.mag_reject_factor * ts, 0.0)
        return k


# --------------------------------------------------------------------------------------------------
# the chip's own fusion (BNO055 NDOF quaternion)
# --------------------------------------------------------------------------------------------------

#: BNO055 fusion output: the chip's earth frame is taken as ENU (x east, y north, z up), the convention of
#: the BNO055 quaternion with the default axis map, and the one the simulator models (``bno055.py``:
#: q_chip = q_ENU_NED ⊗ q_nb ⊗ q_bs; its truth file stores ``q_chip_earth_ned`` and
#: ``chip_earth_frame = "ENU"``). Rotation ENU -> NED: half turn about (1, 1, 0)/√2 (its own inverse).
Q_NED_ENU: Quat = (0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0)


@dataclass(frozen=True)
class ChipParams:
    """``q_ned_chip`` maps the chip's earth frame to NED. The chip quaternion maps the sensor axes, so
    :class:`ChipAttitude` reports sensor -> NED; rotate by the mounting (q_ns ⊗ q_sb) for body FRD."""

    q_ned_chip: Quat = Q_NED_ENU
    rest: RestParams = field(default_factory=RestParams)


class ChipAttitude:
    """The BNO055's on-chip NDOF quaternion as an estimator.

    :meth:`update_quat` takes the chip quaternion (sensor -> chip earth frame) whenever an IMU_FULL sample
    carries one; :meth:`update` propagates the last one with the gyro between chip outputs (the chip fuses
    at 100 Hz, the board may poll faster), so the estimator answers at every sample.
    """

    def __init__(self, params: ChipParams | None = None) -> None:
        self.params = params or ChipParams()
        self.reset_count = 0
        self._rest = _RestDetector(self.params.rest)
        self._q: Quat = (1.0, 0.0, 0.0, 0.0)
        self._valid = False

    def reset(self) -> None:
        self._rest.reset()
        self._q = (1.0, 0.0, 0.0, 0.0)
        self._valid = False
        self.reset_count += 1

    def update_quat(self, q_chip: Sequence[float], gyr_rads: Sequence[float] | None = None,
                    acc_mps2: Sequence[float] | None = None, dt_s: float = 0.0) -> None:
        """Take the chip quaternion (w, x, y, z; sensor -> chip earth), optionally with the raw sample."""
        if gyr_rads is not None and acc_mps2 is not None and dt_s > 0.0:
            self._rest.update(gyr_rads, acc_mps2, dt_s)
        w, x, y, z = q_chip
        n = math.sqrt(w * w + x * x + y * y + z * z)
        if n == 0.0:
            return
        q = quat_mul(self.params.q_ned_chip, (w / n, x / n, y / n, z / n))
        self._q = q if q[0] >= 0.0 else (-q[0], -q[1], -q[2], -q[3])
        self._valid = True

    def update(self, gyr_rads: Sequence[float], acc_mps2: Sequence[float],
               mag_ut: Sequence[float] | None, dt_s: float) -> None:
        self._rest.update(gyr_rads, acc_mps2, dt_s)
        if not self._valid:
            self._q = tilt_quat_from_acc(acc_mps2)
            self._valid = True
            return
        wx, wy, wz = gyr_rads
        wn = math.sqrt(wx * wx + wy * wy + wz * wz)
        if wn > 1e-12:
            ha = 0.5 * wn * dt_s
            sk = math.sin(ha) / wn
            q = quat_mul(self._q, (math.cos(ha), wx * sk, wy * sk, wz * sk))
            n = 1.0 / math.sqrt(sum(v * v for v in q))
            self._q = (q[0] * n, q[1] * n, q[2] * n, q[3] * n)

    @property
    def quat(self) -> Quat:
        return self._q

    @property
    def rest(self) -> bool:
        return self._rest.rest

    @property
    def gyr_bias_rads(self) -> Vec3:
        return (0.0, 0.0, 0.0)

    @property
    def att_var(self) -> Vec3:
        return _NAN3


# --------------------------------------------------------------------------------------------------
# factory and batch wrapper
# --------------------------------------------------------------------------------------------------

METHODS = ("quaternion", "paper", "chip")


def make_estimator(method: str = "quaternion", params: Any = None) -> AttitudeEstimator:
    """Build an estimator by name: "quaternion" (default, :class:`QuatFilter`), "paper"
    (:class:`PaperFilter`) or "chip" (:class:`ChipAttitude`). ``params`` is the matching Params dataclass,
    a dict of its fields, or None for the defaults."""
    table: dict[str, tuple[type, type]] = {"quaternion": (QuatFilter, QuatParams),
                                           "paper": (PaperFilter, PaperParams),
                                           "chip": (ChipAttitude, ChipParams)}
    if method not in table:
        raise ValueError(f"unknown estimator method {method!r}; choose one of {', '.join(METHODS)}")
    cls, pcls = table[method]
    if isinstance(params, dict):
        params = pcls(**params)
    elif params is not None and not isinstance(params, pcls):
        raise TypeError(f"method {method!r} takes {pcls.__name__}, not {type(params).__name__}")
    return cls(params)


def run_batch(est: AttitudeEstimator, gyr_rads: Sequence[Sequence[float]], acc_mps2: Sequence[Sequence[float]],
              mag_ut: Sequence[Sequence[float]] | None, dt_s: float | Sequence[float]
              ) -> tuple[list[Quat], list[bool]]:
    """Run ``est.update`` over a recording (rows of 3 values; ``mag_ut`` None for 6D, or rows that may be
    None or contain NaN for missing samples); returns the quaternion and rest flag after every sample."""
    n = len(gyr_rads)
    dts = [float(dt_s)] * n if isinstance(dt_s, (int, float)) else [float(d) for d in dt_s]
    quats: list[Quat] = []
    rest: list[bool] = []
    upd = est.update
    for i in range(n):
        m = None
        if mag_ut is not None:
            m = mag_ut[i]
            if m is not None and (m[0] != m[0] or m[1] != m[1] or m[2] != m[2]):
                m = None
        upd(gyr_rads[i], acc_mps2[i], m, dts[i])
        quats.append(est.quat)
        rest.append(est.rest)
    return quats, rest
