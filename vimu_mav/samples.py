"""Frozen value types that flow between the stages of vimu-mav.

Conventions, once for the whole package:

* SI units everywhere, named in the field: ``acc_mps2`` (m/s², specific force), ``gyr_rads`` (rad/s),
  ``mag_ut`` (µT; MAVLink wants gauss: 1 gauss = 100 µT), ``t_us`` (µs), ``temp_c`` (°C).
* ``ImuSample`` is still in the BNO055's own sensor axes; everything after alignment is in the body frame
  **FRD** (x forward, y right, z down). The earth frame is **NED**.
* Quaternions are ``(w, x, y, z)``, scalar first, Hamilton product. ``q_nb`` maps body to earth:
  ``v_ned = q_nb ⊗ v_body ⊗ q_nb*``. Sensor-frame estimators use ``q_ns`` the same way.
* IMU indices are 0-based (``src`` of the board protocol); MAVLink ``HIGHRES_IMU.id`` is index + 1.
* Time inside the core comes only from the samples: ``t_us`` is board time unwrapped to 64 bits. The
  host-time estimate ``t_host_s`` is carried for the I/O shell (MAVLink timestamps), never used by the
  algorithms, so that replay and live runs compute the same numbers.
"""
from __future__ import annotations

import enum
from dataclasses import MISSING, dataclass, field, fields

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


def fast_init(cls: type) -> type:
    """Give a ``frozen=True, slots=True`` dataclass an ``__init__`` that fills its slots directly.

    The generated frozen ``__init__`` goes through ``object.__setattr__`` by name for every field; this
    one calls each slot's own descriptor, which halves the cost of making a sample (about 1 µs for an
    :class:`ImuSample`, several per epoch). Same signature, defaults and immutability (assignment after
    construction still raises ``FrozenInstanceError``).
    """
    names = [f.name for f in fields(cls)]
    params = []
    env: dict[str, object] = {}
    for f in fields(cls):
        if f.default is not MISSING:
            env[f"_d_{f.name}"] = f.default
            params.append(f"{f.name}=_d_{f.name}")
        elif f.default_factory is not MISSING:       # not used by these types; keep the generated init
            return cls
        else:
            params.append(f.name)
        env[f"_s_{f.name}"] = cls.__dict__[f.name].__set__
    body = "".join(f"    _s_{n}(self, {n})\n" for n in names) or "    pass\n"
    exec(f"def __init__(self, {', '.join(params)}):\n{body}", env)
    init = env["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__doc__ = cls.__init__.__doc__
    cls.__init__ = init
    return cls


class SampleFlags(enum.IntFlag):
    """``flags`` byte of IMU_RAW / IMU_FULL (protocol.md)."""

    MAG_NEW = 0x01
    QUAT_VALID = 0x02
    I2C_ERROR = 0x04
    STALE = 0x08
    OVERRUN = 0x10
    EXT_CLOCK = 0x20
    SATURATED = 0x40


@fast_init
@dataclass(frozen=True, slots=True)
class RawCounts:
    """The register values of one sample exactly as the board sent them (lossless recording)."""

    acc: tuple[int, int, int]
    mag: tuple[int, int, int]
    gyr: tuple[int, int, int]
    temp: int
    calib_stat: int
    sys: int
    flags: int
    quat: tuple[int, int, int, int] | None = None


@fast_init
@dataclass(frozen=True, slots=True)
class ImuSample:
    """One decoded BNO055 reading, SI units, **sensor axes**.

    ``t_us`` is the board time at the start of the I²C burst, unwrapped to 64 bits; ``t_host_s`` the
    host monotonic time the clock mapper assigns to it (None when no mapping is available, e.g. replay
    of a capture without receive times). ``quat`` is the chip's own NDOF quaternion (sensor → chip earth
    frame, as the BNO055 defines it) when QUAT_VALID is set.
    """

    imu: int
    seq: int
    t_us: int
    acc_mps2: Vec3
    gyr_rads: Vec3
    mag_ut: Vec3
    temp_c: float
    calib_stat: int
    sys_status: int
    sys_err: int
    flags: int
    raw: RawCounts
    unit_sel: int = 0
    quat: Quat | None = None
    t_host_s: float | None = None
    boot_id: int | None = None

    @property
    def valid(self) -> bool:
        """False when the board marked the read as failed (I2C_ERROR): such a sample is not used."""
        return not (self.flags & SampleFlags.I2C_ERROR)

    @property
    def stale(self) -> bool:
        return bool(self.flags & SampleFlags.STALE)

    @property
    def mag_new(self) -> bool:
        return bool(self.flags & SampleFlags.MAG_NEW)

    @property
    def calib(self) -> tuple[int, int, int, int]:
        """CALIB_STAT split into (sys, gyr, acc, mag), each 0..3."""
        c = self.calib_stat
        return (c >> 6) & 3, (c >> 4) & 3, (c >> 2) & 3, c & 3


@fast_init
@dataclass(frozen=True, slots=True)
class ImuConfigStatus:
    """Per-IMU block of a STATUS frame (14 bytes on the wire)."""

    opr_mode: int
    unit_sel: int
    acc_config: int
    gyr_config0: int
    mag_config: int
    st_result: int
    sys_status: int
    sys_err: int
    i2c_err_count: int
    frames_dropped: int
    rate_hz: int


@fast_init
@dataclass(frozen=True, slots=True)
class BoardStatus:
    """A STATUS frame from the board (src 0xFF), sent at 1 Hz and on change."""

    seq: int
    t_us: int
    fw_version: int
    boot_id: int
    imus: tuple[ImuConfigStatus, ...]
    t_host_s: float | None = None

    @property
    def n_imu(self) -> int:
        return len(self.imus)


@fast_init
@dataclass(frozen=True, slots=True)
class BoardLog:
    """A LOG frame: firmware diagnostic text."""

    seq: int
    t_us: int
    text: str
    t_host_s: float | None = None


BoardEvent = ImuSample | BoardStatus | BoardLog


class Health(enum.IntEnum):
    """Health state of one IMU inside the virtual IMU (fusion.py)."""

    HEALTHY = 0
    SUSPECT = 1      # evidence accumulating, still used (weight may be reduced)
    EXCLUDED = 2     # not used
    READMITTING = 3  # healthy again, weight ramping back in


class FaultReason(enum.IntFlag):
    """Why an IMU (or its magnetometer) is suspect or excluded. Reported over MAVLink as bits."""

    NONE = 0
    TIMEOUT = 1 << 0
    STUCK = 1 << 1
    SATURATION = 1 << 2
    I2C_ERRORS = 1 << 3
    LINK_ERRORS = 1 << 4
    CHIP_ERROR = 1 << 5        # SYS_ERR / self-test / SYS_STATUS error
    CALIBRATION = 1 << 6       # CALIB_STAT dropped
    NOISE = 1 << 7             # noise blow-up
    DISAGREE_GYR = 1 << 8      # inconsistent with the other IMUs (gyro)
    DISAGREE_ACC = 1 << 9      # inconsistent with the other IMUs (accel)
    REFERENCE = 1 << 10        # failed a reference check (|a|≈g, |ω|≈0 at rest, attitude innovation)
    MAG_DISTURBED = 1 << 11    # magnetometer alone excluded
    UNRESOLVED = 1 << 12       # two IMUs disagree and the culprit is not known


@fast_init
@dataclass(frozen=True, slots=True)
class ImuHealth:
    """Fusion state of one physical IMU, as the MAVLink layer reports it."""

    imu: int
    state: Health
    weight: float             # 0..1, share in the virtual IMU (acc/gyr)
    mag_weight: float
    reasons: FaultReason
    mag_excluded: bool = False


@fast_init
@dataclass(frozen=True, slots=True)
class BodyImuSample:
    """One IMU's sample rotated into the body frame FRD and moved to the reference point."""

    imu: int
    t_us: int
    acc_mps2: Vec3
    gyr_rads: Vec3
    mag_ut: Vec3 | None


@fast_init
@dataclass(frozen=True, slots=True)
class VirtualImuSample:
    """The fused (virtual) IMU at one epoch: body FRD, reference point, eq. (9)–(10) weighting.

    ``acc_var`` / ``gyr_var`` are the per-axis variances of the fused value (1/Γ).
    ``degraded`` is True when the fusion could not attribute a disagreement and holds one IMU, or uses an
    excluded IMU alone as a fallback (its ``health`` weight > 0: no IMU in use had a usable reading).
    """

    t_us: int
    acc_mps2: Vec3
    gyr_rads: Vec3
    mag_ut: Vec3 | None
    acc_var: Vec3
    gyr_var: Vec3
    health: tuple[ImuHealth, ...]
    degraded: bool = False
    n_used: int = 0
    temp_c: float = float("nan")
    t_host_s: float | None = None


@fast_init
@dataclass(frozen=True, slots=True)
class AttitudeEstimate:
    """Output of one attitude estimator (ahrs.py) after an update.

    ``q`` maps the estimator's input frame (sensor or body) to NED. ``att_var`` is the variance of the
    attitude error (roll, pitch, yaw) in rad²; NaN where unknown.
    """

    t_us: int
    q: Quat
    gyr_bias_rads: Vec3
    rest: bool
    att_var: Vec3 = (float("nan"), float("nan"), float("nan"))
    mag_used: bool = False


@fast_init
@dataclass(frozen=True, slots=True)
class NavState:
    """Navigation solution (nav.py): attitude body→NED, velocity/position NED, covariances.

    ``pos_var`` / ``vel_var`` are diagonal variances (m², (m/s)²); ``reset_counter`` increments on every
    estimator reset (ZUPT jumps do not count; a filter re-initialisation does).
    """

    t_us: int
    q_nb: Quat
    rate_body_rads: Vec3
    vel_ned_mps: Vec3
    pos_ned_m: Vec3
    att_var: Vec3
    vel_var: Vec3
    pos_var: Vec3
    rest: bool
    reset_counter: int = 0
    zupt_count: int = 0


@fast_init
@dataclass(frozen=True, slots=True)
class Epoch:
    """Everything the pure core produced for one fused epoch; the MAVLink layer encodes from this."""

    t_us: int
    virtual: VirtualImuSample
    nav: NavState
    per_imu: tuple[BodyImuSample, ...] = ()
    per_imu_att: tuple[AttitudeEstimate | None, ...] = ()
    t_host_s: float | None = None
    events: tuple[str, ...] = field(default=())
