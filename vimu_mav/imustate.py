"""The state the virtual IMU keeps for each physical IMU (:class:`ImuState`), and the reason-bit, sample-flag
and health constants its per-epoch path compares (plain ints and enum members bound once)."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

from .noisefloor import NoiseFloor, NoiseFloorParams
from .samples import FaultReason, Health, SampleFlags, Vec3

if TYPE_CHECKING:
    from .fusion import FusionParams

G0_MPS2 = 9.80665
FLAG_I2C = int(SampleFlags.I2C_ERROR)
FLAG_STALE = int(SampleFlags.STALE)
FLAG_SAT = int(SampleFlags.SATURATED)
# FaultReason bits as plain ints on the hot path (IntFlag operators are slow)
R_TIMEOUT = int(FaultReason.TIMEOUT)
R_STUCK = int(FaultReason.STUCK)
R_SATURATION = int(FaultReason.SATURATION)
R_I2C_ERRORS = int(FaultReason.I2C_ERRORS)
R_LINK_ERRORS = int(FaultReason.LINK_ERRORS)
R_CHIP_ERROR = int(FaultReason.CHIP_ERROR)
R_CALIBRATION = int(FaultReason.CALIBRATION)
R_NOISE = int(FaultReason.NOISE)
R_DISAGREE_GYR = int(FaultReason.DISAGREE_GYR)
R_DISAGREE_ACC = int(FaultReason.DISAGREE_ACC)
R_REFERENCE = int(FaultReason.REFERENCE)
R_MAG_DISTURBED = int(FaultReason.MAG_DISTURBED)
R_UNRESOLVED = int(FaultReason.UNRESOLVED)
HARD_REASONS = R_TIMEOUT | R_STUCK | R_SATURATION | R_I2C_ERRORS | R_CHIP_ERROR | R_NOISE
#: exclusion reasons that say nothing against the values an IMU delivers: it was silent, or its bus failed
#: reads (the failed reads are flagged and never fused, the others are the chip's). An IMU excluded for
#: these alone may challenge the last IMU in use once it delivers cleanly again (attribution.py, _challenge)
R_NO_VALUE_EVIDENCE = R_TIMEOUT | R_I2C_ERRORS
#: per-sensor evidence against the values an IMU delivers now (its bus failing reads is not: those reads are
#: flagged and never reach the gates)
HARD_BUT_I2C = HARD_REASONS & ~R_I2C_ERRORS
#: exclusion reasons that leave an IMU's gyro in doubt (a noise blow-up is not among them: its white noise
#: integrates to little; an accelerometer split or a timeout says nothing against the gyro)
R_GYRO_IN_DOUBT = R_STUCK | R_DISAGREE_GYR | R_CHIP_ERROR
# Health members as module constants: looking a member up on the enum class costs ~0.1 µs, and the hot
# path compares states dozens of times per epoch
HEALTHY = Health.HEALTHY
SUSPECT = Health.SUSPECT
EXCLUDED = Health.EXCLUDED
READMITTING = Health.READMITTING


def no_value_evidence(excl_reasons: int) -> bool:
    """Whether an IMU was excluded for :data:`R_NO_VALUE_EVIDENCE` reasons alone (a timeout, I²C errors)."""
    return bool(excl_reasons) and not excl_reasons & ~R_NO_VALUE_EVIDENCE


def noise_powers(var: list[float], D: list[float]) -> tuple[float, float, float, float]:
    """Noise powers of one IMU for the noise test: (Σ gyro var, Σ accel var, Σ gyro D, Σ accel D),
    (rad/s)² and (m/s²)²; kept with ``var`` and ``D``, which change only when the noise is updated."""
    return (var[0] + var[1] + var[2], var[3] + var[4] + var[5], D[0] + D[1] + D[2], D[3] + D[4] + D[5])


class ImuState:
    """Mutable fusion state of one physical IMU."""

    __slots__ = (
        "k", "state", "reasons", "excl_reasons", "n_excl", "clean_s", "ramp_t0", "healthy_since",
        "last_acc_raw", "last_gyr_raw", "rep_n", "stuck_n", "stuck_t0", "last_sample_t", "fresh_last", "fresh_prev",
        "fresh_t", "fresh_share", "oversampled", "i2c_bucket",
        "chip_n", "sat_s", "noise_s", "calib_max", "calib_drop", "z0", "z1", "z2", "dd_new", "D", "var", "nvar", "o",
        "lp_r", "S_g", "S_a", "e_g", "e_a", "y", "y_body", "present", "fresh", "saturated", "temp_c", "t_host_s",
        "mag", "mag_t", "mag_new", "mag1", "mag2", "mag_D", "mag_nvar", "mag_lp_r", "mag_S", "mag_excl",
        "mag_clean_s", "mag_norm_s", "mag_ok_t", "mag_ok_n", "obs_a", "obs_m", "lp_y", "weight", "mag_weight",
        "calib_last", "acc_sum", "lp_slow", "e_slow", "mo", "Dbase", "obs_a_lp", "run_t0", "mag_pend", "pw",
        "agreed_t", "nf", "Fbase", "noise_fl_s", "e_fast", "lp_a", "svar", "mag_svar",
        "res_slow", "excl_t",
    )

    def __init__(self, k: int, p: FusionParams) -> None:
        self.k = k
        self.state = HEALTHY
        self.reasons = 0
        self.excl_reasons = 0
        self.n_excl = 0
        self.clean_s = 0.0
        self.ramp_t0 = 0
        self.healthy_since = 0
        self.last_acc_raw: tuple | None = None
        self.last_gyr_raw: tuple | None = None
        self.rep_n = 0                 # consecutive repeated readings
        self.stuck_n = 0               # ... in the chip's sample periods (the same at a poll of its ODR)
        self.stuck_t0 = 0
        self.last_sample_t: int | None = None
        self.fresh_last = None         # its latest two fresh (not repeated) samples (ImuSample)
        self.fresh_prev = None
        self.fresh_t: int | None = None  # board time of its latest fresh (not repeated) sample, µs
        self.fresh_share = 1.0         # the share of its received reads that are fresh (1/4: 100 Hz read at 400)
        self.oversampled = False       # polled at 1.5 × the chip's rate or faster
        self.run_t0 = 0                # board time of the first sample of the current run without a timeout gap
        self.i2c_bucket = 0.0
        self.chip_n = 0
        self.sat_s = 0.0
        self.noise_s = 0.0             # how long noise evidence has held (either test), s
        self.noise_fl_s = 0.0          # ... the spectral floor test alone, s
        self.calib_max = 0
        self.calib_drop = False
        self.calib_last = -1
        self.acc_sum = [0.0, 0.0, 0.0]
        self.lp_slow = [0.0, 0.0, 0.0]
        self.e_slow = 0.0
        self.e_fast = 0.0              # the fast gyro gate's statistic alone (e_g: the larger of both)
        self.agreed_t = 0              # board time its residuals were last all below half their gates (µs)
        self.mo = [0.0, 0.0, 0.0]      # learned relative magnetometer offset (hard-iron difference), µT
        # slow baseline of the gyro / accel second-difference powers (noise test)
        self.Dbase = (3 * p.gyr_var_init_rads2, 3 * p.acc_var_init_mps2_2)
        # spectral noise floors (gyro, accel) and their slow baselines (noise test under vibration)
        self.nf = NoiseFloor(NoiseFloorParams(block=p.noise_floor_block, spectra=p.noise_floor_spectra))
        self.Fbase: tuple[float, float] | None = None
        self.z0: list[float] | None = None   # its latest three fresh body-frame samples (noise estimate)
        self.z1: list[float] | None = None
        self.z2: list[float] | None = None
        self.dd_new = False            # a fresh sample since their second difference was last used
        gi, ai = p.gyr_var_init_rads2, p.acc_var_init_mps2_2
        self.D = [gi, gi, gi, ai, ai, ai]
        self.var = [gi, gi, gi, ai, ai, ai]
        self.svar = [0.0] * 6          # its share of the slow (bias-like) residual error (weighting)
        self.pw = noise_powers(self.var, self.D)
        self.nvar = 0
        self.o = [0.0] * 6
        self.lp_r = [0.0] * 6
        # excluded: |slow gyro residual| to the IMUs in use (rad/s) as of the last epoch none of them
        # repeated its reading (the fallback's measure of this IMU's gyro error; inf: not yet measured)
        self.res_slow = math.inf
        self.excl_t = 0                # board time of the latest exclusion
        self.S_g = 0.0
        self.S_a = 0.0
        self.e_g = 0.0
        self.e_a = 0.0
        self.y: list[float] = [0.0] * 6
        # this epoch's aligned sample before the offsets (gyro rad/s, accelerometer m/s², body FRD): the
        # sensor's own series, which an offset change (a release after an exclusion) does not step
        self.y_body: list[float] = [0.0] * 6
        self.present = False
        self.fresh = False
        self.saturated = False
        self.temp_c = math.nan
        self.t_host_s: float | None = None
        self.mag: Vec3 | None = None
        self.mag_t = 0
        self.mag_new = False
        self.mag_pend = False      # a reading not yet in an emitted fused field
        self.mag1: Vec3 | None = None
        self.mag2: Vec3 | None = None
        mi = p.mag_var_init_ut2
        self.mag_D = [mi, mi, mi]
        self.mag_svar = [0.0, 0.0, 0.0]   # its share of the slow residual field error (weighting), µT²
        self.mag_nvar = 0
        self.mag_lp_r = [0.0, 0.0, 0.0]
        self.mag_S = 0.0
        self.mag_excl = False
        self.mag_clean_s = 0.0
        self.mag_norm_s = 0.0
        self.mag_ok_t = 0                 # board time (µs) of its newest field with no excess against the rest
        self.mag_ok_n: Vec3 | None = None # that field in NED by the attitude reference (µT)
        self.obs_a: list[float] | None = None
        self.obs_a_lp: list[float] | None = None   # obs_a through the accelerometers' low-pass
        self.obs_m: list[float] | None = None
        self.lp_y: list[float] | None = None
        # specific force, body FRD, carried with the IMU's gyro and low-passed (tau_resid_s), every epoch
        self.lp_a: list[float] | None = None
        self.weight = 0.0
        self.mag_weight = 0.0

    @property
    def usable(self) -> bool:
        return self.state != EXCLUDED
