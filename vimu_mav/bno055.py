"""BNO055 chip model for the board simulator: errors, clock, registers (``../shared/protocol.md``).

One :class:`ChipParams` per chip, drawn from a seeded generator (a fleet of random boards for
Monte-Carlo). The model of one chip sample at chip time ``t`` (true seconds), in the chip's sensor axes:

    f_b   = R_nbᵀ (a_ned − g_ned) + α × r + ω × (ω × r)          specific force at the sensor, body FRD
    acc   = (I + S_a) R_bsᵀ f_b + b_a(t) + n_a                     m/s²
    gyr   = k_g (I + S_g) R_bsᵀ ω + b_g(t) + n_g                   rad/s, k_g = gyr_lsb_dps / 16
    mag   = A_soft R_bsᵀ R_nbᵀ m_ned + h_hard + n_m                µT

``b(t)`` = turn-on bias + temperature coefficient × (T − T₀) + random walk. White noise per sample has
σ = density · √(ODR / 2) (the output bandwidth taken as Nyquist). Readings are quantised to the LSB of
``unit_sel`` and clipped at the configured range (then SATURATED is set by the firmware).

The registers carry these errors in every operating mode (the real chip subtracts its own calibration
offsets in fusion modes once calibrated; a host that wants that behaviour estimates them itself), and
CALIB_STAT ramps up after power-on in every mode (the real chip reports it from its fusion modes).

The chip runs on its own oscillator: acc/gyr samples at ``odr_hz·(1 + clock_err)`` with a random phase,
the magnetometer at ``mag_odr_hz`` likewise; a register read returns the latest sample, so a poll faster
than the ODR returns the same bytes again (the firmware flags STALE).

**Chip quaternion (IMU_FULL).** The fused quaternion maps the sensor axes to the chip's earth frame,
taken here as ENU (x east, y north, z up): ``q_chip = exp(e(t)) ⊗ q_EN ⊗ q_nb ⊗ q_bs`` where ``q_EN`` is
the fixed NED→ENU rotation (:data:`Q_ENU_NED`) and ``e(t)`` a slow small error (tilt ≈ 0.3°, heading
≈ 1.5°, periods of tens of seconds) in the chip earth frame, written into the truth file.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .motion import GRAVITY_NED, MotionState
from .rotations import (quat_from_matrix, quat_from_rotvec, quat_mul, quat_rotate, quat_to_matrix,
                        rotation_matrix)

DEG = math.pi / 180.0
#: NED -> ENU (the chip's earth frame as modelled here): x_e = y_n, y_e = x_n, z_e = -z_n.
R_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
Q_ENU_NED = quat_from_matrix(R_ENU_NED)

# BNO055 register values (datasheet §4.3)
OPR_MODE_AMG = 0x07
OPR_MODE_NDOF = 0x0C
SYS_STATUS_FUSION = 5
SYS_STATUS_NO_FUSION = 6
ST_RESULT_ALL_OK = 0x0F
ACC_RANGE_CODE = {2: 0, 4: 1, 8: 2, 16: 3}
GYR_RANGE_CODE = {2000: 0, 1000: 1, 500: 2, 250: 3, 125: 4}


def earth_field_ned(total_ut: float = 50.0, inclination_deg: float = 68.0,
                    declination_deg: float = 4.0) -> np.ndarray:
    """Earth magnetic field in NED (µT) from intensity, inclination (down positive) and declination."""
    i, d = inclination_deg * DEG, declination_deg * DEG
    return total_ut * np.array([math.cos(i) * math.cos(d), math.cos(i) * math.sin(d), math.sin(i)])


@dataclass(frozen=True)
class NoiseSpec:
    """Nominal error figures of one BNO055 (protocol.md, datasheet-family values)."""

    acc_nd_ug_rthz: float = 150.0        # accel noise density, µg/√Hz
    gyr_nd_dps_rthz: float = 0.014       # gyro noise density, °/s/√Hz
    mag_noise_ut: float = 0.4            # magnetometer white noise per sample, µT
    gyr_bias_dps: float = 0.3            # σ of the gyro turn-on bias per axis, °/s (clipped at ±1 °/s)
    acc_bias_mps2: float = 0.05          # σ of the accel turn-on bias per axis, m/s²
    gyr_rw_dps_rts: float = 0.005        # gyro bias random walk, °/s/√s
    acc_rw_mps2_rts: float = 1e-4        # accel bias random walk, m/s²/√s
    gyr_scale_sigma: float = 0.003       # per-axis scale error σ (fraction)
    acc_scale_sigma: float = 0.005
    gyr_tempco_dps_k: float = 0.01       # σ of gyro bias temperature coefficient, °/s/K
    hard_iron_ut: float = 15.0           # σ of each hard-iron component, µT
    soft_iron_sigma: float = 0.04        # σ of the soft-iron matrix's deviation from identity
    clock_err_sigma: float = 0.003       # σ of the chip's internal oscillator error (fraction)
    ext_clock_err_sigma: float = 20e-6   # σ with the external 32.768 kHz crystal (EXT_CLOCK)
    spread: float = 0.2                  # chip-to-chip spread of the noise figures (uniform ±)


@dataclass(frozen=True)
class ChipParams:
    """All per-chip constants, sensor axes unless noted."""

    R_bs: np.ndarray            # (3, 3) sensor -> body FRD
    lever_m: np.ndarray         # (3,) sensor position relative to the reference point, body FRD
    acc_sigma_mps2: float       # white noise per sample
    gyr_sigma_rads: float
    mag_sigma_ut: float
    gyr_bias0_rads: np.ndarray
    acc_bias0_mps2: np.ndarray
    gyr_rw_rads_rts: float
    acc_rw_mps2_rts: float
    gyr_tempco_rads_k: np.ndarray
    acc_scale: np.ndarray       # (3, 3) I + S_a
    gyr_scale: np.ndarray       # (3, 3) k_g (I + S_g)
    soft_iron: np.ndarray       # (3, 3)
    hard_iron_ut: np.ndarray    # (3,)
    odr_hz: float               # true acc/gyr output rate (nominal · (1 + clock error))
    mag_odr_hz: float
    phase_s: float              # first acc/gyr sample time
    mag_phase_s: float
    temp_amb_c: float
    temp_rise_c: float
    temp_tau_s: float
    calib_times_s: np.ndarray   # (3 sensors gyr, acc, mag, 3 levels) times at which levels 1..3 are reached
    quat_err_amp_rad: np.ndarray   # (3,) amplitude of the chip quaternion error about ENU x, y, z
    quat_err_freq_hz: np.ndarray   # (3,)
    quat_err_phase: np.ndarray     # (3,)

    @property
    def q_bs(self) -> np.ndarray:
        return quat_from_matrix(self.R_bs)


def draw_chip(rng: np.random.Generator, mount: str | np.ndarray, lever_m: np.ndarray, odr_hz: float,
              mag_odr_hz: float, gyr_lsb_dps: float, spec: NoiseSpec = NoiseSpec(),
              mount_error_deg: float = 0.0, ext_clock: bool = False) -> ChipParams:
    """Draw one chip's constants from ``rng`` (the order of draws is fixed: deterministic per seed)."""
    u = lambda: 1.0 + spec.spread * rng.uniform(-1.0, 1.0)   # noqa: E731
    R = rotation_matrix(mount)
    if mount_error_deg > 0:
        R = R @ _rotvec_matrix(rng.normal(0.0, mount_error_deg * DEG, 3))
    else:
        rng.normal(size=3)                                   # keep the draw sequence fixed
    acc_sigma = spec.acc_nd_ug_rthz * 1e-6 * 9.80665 * math.sqrt(odr_hz / 2.0) * u()
    gyr_sigma = spec.gyr_nd_dps_rthz * DEG * math.sqrt(odr_hz / 2.0) * u()
    mag_sigma = spec.mag_noise_ut * u()
    gb = np.clip(rng.normal(0.0, spec.gyr_bias_dps, 3), -1.0, 1.0) * DEG
    ab = rng.normal(0.0, spec.acc_bias_mps2, 3)
    k_g = gyr_lsb_dps / 16.0
    acc_scale = np.eye(3) + np.diag(rng.normal(0.0, spec.acc_scale_sigma, 3))
    gyr_scale = k_g * (np.eye(3) + np.diag(rng.normal(0.0, spec.gyr_scale_sigma, 3)))
    a = rng.normal(0.0, spec.soft_iron_sigma, (3, 3))
    soft = np.eye(3) + 0.5 * (a + a.T)
    hard = rng.normal(0.0, spec.hard_iron_ut, 3)
    clk = 1.0 + rng.normal(0.0, spec.ext_clock_err_sigma if ext_clock else spec.clock_err_sigma)
    cal = np.sort(np.stack((rng.uniform(0.3, 3.0, 3), rng.uniform(1.0, 8.0, 3), rng.uniform(2.0, 15.0, 3))),
                  axis=1)
    return ChipParams(
        R_bs=R, lever_m=np.asarray(lever_m, dtype=float),
        acc_sigma_mps2=acc_sigma, gyr_sigma_rads=gyr_sigma, mag_sigma_ut=mag_sigma,
        gyr_bias0_rads=gb, acc_bias0_mps2=ab,
        gyr_rw_rads_rts=spec.gyr_rw_dps_rts * DEG * u(), acc_rw_mps2_rts=spec.acc_rw_mps2_rts * u(),
        gyr_tempco_rads_k=rng.normal(0.0, spec.gyr_tempco_dps_k, 3) * DEG,
        acc_scale=acc_scale, gyr_scale=gyr_scale, soft_iron=soft, hard_iron_ut=hard,
        odr_hz=odr_hz * clk, mag_odr_hz=mag_odr_hz * clk,
        phase_s=rng.uniform(0.0, 1.0 / odr_hz), mag_phase_s=rng.uniform(0.0, 1.0 / mag_odr_hz),
        temp_amb_c=22.0 + rng.normal(0.0, 1.0), temp_rise_c=rng.uniform(5.0, 10.0),
        temp_tau_s=rng.uniform(80.0, 200.0),
        calib_times_s=cal,
        quat_err_amp_rad=np.array([0.3, 0.3, 1.5]) * DEG * np.array([u(), u(), u()]),
        quat_err_freq_hz=rng.uniform(1 / 120.0, 1 / 20.0, 3),
        quat_err_phase=rng.uniform(0.0, 2 * math.pi, 3),
    )


def _rotvec_matrix(rv: np.ndarray) -> np.ndarray:
    return quat_to_matrix(quat_from_rotvec(rv))


def temperature_c(p: ChipParams, t_s: np.ndarray) -> np.ndarray:
    """Die temperature: ambient plus a self-heating rise with time constant ``temp_tau_s``."""
    return p.temp_amb_c + p.temp_rise_c * (1.0 - np.exp(-np.maximum(t_s, 0.0) / p.temp_tau_s))


def calib_levels(p: ChipParams, t_s: np.ndarray) -> np.ndarray:
    """(N, 4) CALIB_STAT levels (sys, gyr, acc, mag), each 0..3, ramping up after power-on."""
    t = np.asarray(t_s)[:, None, None]
    lv = (t >= p.calib_times_s[None]).sum(axis=2)          # (N, 3) gyr, acc, mag
    sys = lv.min(axis=1)
    return np.column_stack((sys, lv))


def pack_calib(levels: np.ndarray) -> np.ndarray:
    """CALIB_STAT register: sys<<6 | gyr<<4 | acc<<2 | mag."""
    lv = np.asarray(levels, dtype=np.int64)
    return (lv[:, 0] << 6) | (lv[:, 1] << 4) | (lv[:, 2] << 2) | lv[:, 3]


def chip_quat_error(p: ChipParams, t_s: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vector of the chip quaternion's error, chip earth frame (ENU)."""
    t = np.asarray(t_s)[:, None]
    return p.quat_err_amp_rad * np.sin(2 * math.pi * p.quat_err_freq_hz * t + p.quat_err_phase)


def chip_quaternion(p: ChipParams, q_nb: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """(N, 4) the chip's fused quaternion, sensor -> chip earth (ENU), before quantisation."""
    q = quat_mul(Q_ENU_NED, quat_mul(q_nb, p.q_bs))
    return quat_mul(quat_from_rotvec(chip_quat_error(p, t_s)), q)


def ideal_readings(p: ChipParams, m: MotionState, mag_ned_ut: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Error-free specific force (m/s²), rate (rad/s) and field (µT) in sensor axes at the states ``m``."""
    w = m.gyr_body_rads
    al = m.alpha_body_rads2
    r = p.lever_m
    q_bn = m.q_nb * np.array([1.0, -1.0, -1.0, -1.0])
    f_b = quat_rotate(q_bn, m.acc_ned_mps2 - GRAVITY_NED) + np.cross(al, r) + np.cross(w, np.cross(w, r))
    mag_b = quat_rotate(q_bn, np.broadcast_to(mag_ned_ut, f_b.shape))
    Rt = p.R_bs.T
    return f_b @ Rt.T, w @ Rt.T, mag_b @ Rt.T
