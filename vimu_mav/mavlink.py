"""The MAVLink component: encoder, rate scheduler on sample time, commands, parameters, QGC handshake.

:class:`MavComponent` is I/O-free. It turns :class:`~vimu_mav.samples.Epoch` values into packed MAVLink 2
messages (``on_epoch``), answers what it receives (``on_message``) and reports board status
(``on_board_status``). Every timestamp it writes comes from the samples (``t_us``, board time unwrapped to
64 bits); it never reads a clock, and its sequence numbers start at a fixed value, so a replay of the same
epochs yields the same bytes. The Router (``endpoints.py``) and the tlog writer (``tlog.py``) are the I/O
shell around it. ``docs/mavlink.md`` lists the messages, rates, identities and the command table.

Returned messages are already packed: ``m.get_msgbuf()`` is the wire packet (bytes-like).
"""
from __future__ import annotations

import logging
import math
import os
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from .params import ParamRegistry, ParamSpec  # noqa: E402
from .samples import BoardStatus, Epoch, FaultReason, Health, ImuHealth  # noqa: E402

logger = logging.getLogger(__name__)

M = mavlink2
NAN = float("nan")
G_PER_UT = 0.01                      # 1 gauss = 100 µT
RESULT = M  # MAV_RESULT_* live in the dialect module

# HIGHRES_IMU.fields_updated bits (HIGHRES_IMU_UPDATED_FLAGS)
HRI_ACC = 0x0007
HRI_GYR = 0x0038
HRI_MAG = 0x01C0
HRI_TEMP = 0x1000

SENSOR_BITS = (  # (gyro, accel, mag) per IMU index; SYS_STATUS has bits for two IMUs only
    (M.MAV_SYS_STATUS_SENSOR_3D_GYRO, M.MAV_SYS_STATUS_SENSOR_3D_ACCEL, M.MAV_SYS_STATUS_SENSOR_3D_MAG),
    (M.MAV_SYS_STATUS_SENSOR_3D_GYRO2, M.MAV_SYS_STATUS_SENSOR_3D_ACCEL2, M.MAV_SYS_STATUS_SENSOR_3D_MAG2),
)
AHRS_BIT = M.MAV_SYS_STATUS_AHRS

_ACC_ONLY = FaultReason.DISAGREE_ACC
_GYR_ONLY = FaultReason.DISAGREE_GYR


# --------------------------------------------------------------------------------------------- config

@dataclass(frozen=True, slots=True)
class Identity:
    """Who we are on the MAVLink network.

    Standalone (no autopilot): a vehicle (component 1, a vehicle MAV_TYPE, MAV_AUTOPILOT_GENERIC), so
    QGroundControl connects and draws the attitude. Companion (behind an autopilot): the autopilot's
    system id (``learn_sysid``: adopted from the first autopilot HEARTBEAT seen, else ``sysid`` as
    configured), our own component id, MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID.
    """

    sysid: int = 1
    compid: int = 1
    mav_type: int = M.MAV_TYPE_QUADROTOR
    autopilot: int = M.MAV_AUTOPILOT_GENERIC
    learn_sysid: bool = False
    uid: int = 0

    @property
    def standalone(self) -> bool:
        return self.autopilot != M.MAV_AUTOPILOT_INVALID

    @classmethod
    def vehicle(cls, sysid: int = 1, mav_type: int = M.MAV_TYPE_QUADROTOR, uid: int = 0) -> "Identity":
        return cls(sysid, M.MAV_COMP_ID_AUTOPILOT1, mav_type, M.MAV_AUTOPILOT_GENERIC, False, uid)

    @classmethod
    def companion(cls, sysid: int | None = None, compid: int = M.MAV_COMP_ID_IMU, uid: int = 0) -> "Identity":
        """``sysid`` None: learn it from the autopilot's heartbeat (1 until then)."""
        if not (M.MAV_COMP_ID_IMU <= compid <= M.MAV_COMP_ID_IMU_3
                or M.MAV_COMP_ID_ONBOARD_COMPUTER <= compid <= M.MAV_COMP_ID_ONBOARD_COMPUTER4):
            raise ValueError(f"companion compid {compid}: use MAV_COMP_ID_IMU(_2,_3) 200-202 or "
                             "ONBOARD_COMPUTER(2-4) 191-194")
        return cls(1 if sysid is None else sysid, compid, M.MAV_TYPE_ONBOARD_CONTROLLER,
                   M.MAV_AUTOPILOT_INVALID, sysid is None, uid)

    def __post_init__(self) -> None:
        if not (1 <= self.sysid <= 255 and 1 <= self.compid <= 255):
            raise ValueError("sysid and compid must be 1..255")


@dataclass(frozen=True, slots=True)
class Rates:
    """Configured stream rates in Hz on sample time (0 = off). Epoch rate caps every stream."""

    heartbeat_hz: float = 1.0
    sys_status_hz: float = 1.0
    attitude_hz: float = 50.0
    attitude_quaternion_hz: float = 50.0
    highres_imu_hz: float = 50.0           # virtual IMU, id 0
    highres_imu_per_imu_hz: float = 0.0    # each physical IMU in body FRD, id 1..N ("where configured")
    odometry_hz: float = 30.0
    named_value_hz: float = 1.0            # per-IMU fusion weights
    timesync_hz: float = 1.0               # our TIMESYNC requests (companion, once an autopilot is seen)


#: stream name → (Rates field, message id for SET_MESSAGE_INTERVAL, parameter name)
STREAMS: dict[str, tuple[str, int | None, str]] = {
    "HEARTBEAT": ("heartbeat_hz", M.MAVLINK_MSG_ID_HEARTBEAT, "MAV_R_HBEAT"),
    "SYS_STATUS": ("sys_status_hz", M.MAVLINK_MSG_ID_SYS_STATUS, "MAV_R_SYSSTAT"),
    "ATTITUDE": ("attitude_hz", M.MAVLINK_MSG_ID_ATTITUDE, "MAV_R_ATT"),
    "ATTITUDE_QUATERNION": ("attitude_quaternion_hz", M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, "MAV_R_ATTQ"),
    "HIGHRES_IMU": ("highres_imu_hz", M.MAVLINK_MSG_ID_HIGHRES_IMU, "MAV_R_HRIMU"),
    "HIGHRES_IMU_N": ("highres_imu_per_imu_hz", None, "MAV_R_HRIMU_N"),
    "ODOMETRY": ("odometry_hz", M.MAVLINK_MSG_ID_ODOMETRY, "MAV_R_ODOM"),
    "NAMED_VALUE_FLOAT": ("named_value_hz", M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT, "MAV_R_NVF"),
    "TIMESYNC": ("timesync_hz", M.MAVLINK_MSG_ID_TIMESYNC, "MAV_R_TSYNC"),
}
#: streams whose rate may not leave this range (a vehicle without HEARTBEAT drops off every GCS)
RATE_RANGE: dict[str, tuple[float, float]] = {"HEARTBEAT": (0.2, 10.0)}
MSGID_TO_STREAM = {mid: name for name, (_, mid, _) in STREAMS.items() if mid is not None}

ODOM_OFF, ODOM_PX4, ODOM_ARDUPILOT = 0, 1, 2


@dataclass(frozen=True, slots=True)
class OdometryConfig:
    """What ODOMETRY carries (docs/mavlink.md).

    ``mode``: ODOM_PX4 — frame LOCAL_NED / child BODY_FRD, attitude with variances, position and velocity
    NaN unless ``dead_reckoning``; ODOM_ARDUPILOT — frame LOCAL_FRD / child BODY_FRD (the only pair
    ArduPilot's visual-odometry input takes), position/velocity only with ``dead_reckoning``;
    ODOM_OFF — not sent. ``quality`` reflects the attitude standard deviation (100 at 0°, 1 at
    ``quality_zero_deg``), -1 when no IMU is used, capped at 50 when the fusion is degraded.
    """

    mode: int = ODOM_PX4
    dead_reckoning: bool = False
    estimator_type: int = M.MAV_ESTIMATOR_TYPE_NAIVE
    quality_zero_deg: float = 10.0


#: a STATUSTEXT longer than 50 bytes is sent as up to this many MAVLink 2 chunks
MAX_TEXT_CHUNKS = 4


@dataclass(frozen=True, slots=True)
class TextLimit:
    """STATUSTEXT token bucket on sample time: ``burst`` at once, ``per_s`` sustained, ``queue`` pending."""

    burst: int = 5
    per_s: float = 1.0
    queue: int = 20


def mavlink_param_specs(rates: Rates = Rates(), odometry: OdometryConfig = OdometryConfig()) -> list[ParamSpec]:
    """The MAVLink layer's own parameters (stream rates, ODOMETRY mode); concatenate into the registry."""
    specs = [ParamSpec(pname, getattr(rates, rfield), *RATE_RANGE.get(name, (0.0, 400.0)), "float",
                       f"{name} rate", "Hz")
             for name, (rfield, _, pname) in STREAMS.items()]
    specs.append(ParamSpec("MAV_ODOM_MODE", odometry.mode, 0, 2, "int", "ODOMETRY: 0 off, 1 PX4, 2 ArduPilot"))
    specs.append(ParamSpec("MAV_ODOM_DR", float(odometry.dead_reckoning), 0, 1, "bool",
                           "ODOMETRY carries dead-reckoned position/velocity"))
    return specs


# --------------------------------------------------------------------------------------------- helpers

#: :meth:`RateScheduler.next_us` of a stream that is due at its next call, whatever the time
DUE_NOW = -(1 << 62)


class RateScheduler:
    """Per-stream due times on sample time ``t_us`` (not the wall clock).

    A stream with interval I fires at the first epoch with ``t ≥ next`` and then sets ``next += I``, so
    the long-run rate is exact while each message lands on an epoch; after a gap longer than I the
    schedule restarts from the current time instead of bursting.
    """

    def __init__(self) -> None:
        self._interval: dict[str, int] = {}
        self._next: dict[str, int | None] = {}
        #: stream set → earliest due time (:meth:`earliest_us`), cleared whenever a due time moves
        self._earliest: dict[tuple[str, ...], int | None] = {}

    def set_interval(self, name: str, interval_us: int) -> None:
        """``interval_us`` ≤ 0 disables the stream."""
        self._interval[name] = int(interval_us)
        self._next[name] = None
        self._earliest.clear()

    def set_rate(self, name: str, hz: float) -> None:
        self.set_interval(name, int(round(1e6 / hz)) if hz > 0 else 0)

    def interval_us(self, name: str) -> int:
        return self._interval.get(name, 0)

    def due(self, name: str, t_us: int) -> bool:
        iv = self._interval.get(name, 0)
        if iv <= 0:
            return False
        nxt = self._next.get(name)
        if nxt is not None and t_us < nxt:
            return False
        self._next[name] = self._after(nxt, iv, t_us)
        self._earliest.clear()
        return True

    @staticmethod
    def _after(nxt: int | None, iv: int, t_us: int) -> int:
        """The due time after a stream due at ``nxt`` (None: never fired) fired at ``t_us``."""
        if nxt is None:
            return t_us + iv
        nxt += iv
        return nxt if nxt > t_us else t_us + iv

    def fire(self, names: tuple[str, ...], t_us: int) -> list[str]:
        """The streams of ``names`` due at ``t_us``, in their order, each moved on as by :meth:`due`.

        While none is due this is one comparison with their cached earliest due time, which the same
        pass brings up to date when some fire."""
        first = self.earliest_us(names)
        if first is None or t_us < first:
            return []
        fired = []
        first = None
        for name in names:
            iv = self._interval.get(name, 0)
            if iv <= 0:
                continue
            nxt = self._next.get(name)
            if nxt is None or t_us >= nxt:
                nxt = self._after(nxt, iv, t_us)
                self._next[name] = nxt
                fired.append(name)
            if first is None or nxt < first:
                first = nxt
        self._earliest.clear()
        self._earliest[names] = first
        return fired

    def next_us(self, name: str) -> int | None:
        """Sample time from which ``name`` is due: None when it is off, :data:`DUE_NOW` when it fires at
        the next call whatever its time (never fired since its interval was set)."""
        if self._interval.get(name, 0) <= 0:
            return None
        nxt = self._next.get(name)
        return DUE_NOW if nxt is None else nxt

    def earliest_us(self, names: tuple[str, ...]) -> int | None:
        """The earliest :meth:`next_us` of ``names`` (None: all off). Cached until a due time moves, so
        asking it every epoch costs a dictionary look-up."""
        try:
            return self._earliest[names]
        except KeyError:
            pass
        ts = [t for t in map(self.next_us, names) if t is not None]
        e = min(ts) if ts else None
        self._earliest[names] = e
        return e


def quat_to_euler(q: Sequence[float]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) rad, ZYX (aerospace) convention, of q_nb = (w, x, y, z) body→NED."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.asin(max(-1.0, min(1.0, s)))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def quat_to_dcm(q: Sequence[float]) -> list[list[float]]:
    """Rotation matrix R_nb (v_ned = R v_body) of q_nb = (w, x, y, z)."""
    w, x, y, z = q
    return [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]


def ut_index(i: int, j: int, n: int = 6) -> int:
    """Index of element (i, j), i ≤ j, in the row-major upper triangle of an n×n matrix (MAVLink layout)."""
    if i > j:
        i, j = j, i
    return i * n - i * (i - 1) // 2 + (j - i)


def upper_triangle(cov: Sequence[Sequence[float]]) -> list[float]:
    """The 21 upper-triangle entries of a 6×6 matrix, row-major (ODOMETRY pose/velocity_covariance)."""
    return [float(cov[i][j]) for i in range(6) for j in range(i, 6)]


def _ut3(a: Sequence[Sequence[float]] | None) -> tuple[float, ...]:
    """The 6 upper-triangle entries of a 3×3 block, row-major; NaN for an unknown block (None)."""
    if a is None:
        return (NAN,) * 6
    return (float(a[0][0]), float(a[0][1]), float(a[0][2]), float(a[1][1]), float(a[1][2]), float(a[2][2]))


def _block_cov_ut(a: Sequence[Sequence[float]] | None, b: Sequence[Sequence[float]] | None) -> list[float]:
    """Upper triangle (MAVLink layout, :func:`upper_triangle`) of the 6×6 block-diagonal covariance of two 3×3
    blocks, without building the matrix (the ODOMETRY hot path); an unknown block (None) and its cross
    terms are NaN."""
    a00, a01, a02, a11, a12, a22 = _ut3(a)
    b00, b01, b02, b11, b12, b22 = _ut3(b)
    z = NAN if a is None or b is None else 0.0
    return [a00, a01, a02, z, z, z,          # row 0
             a11, a12, z, z, z,              # row 1
                  a22, z, z, z,              # row 2
                       b00, b01, b02,        # row 3
                            b11, b12,        # row 4
                                 b22]        # row 5


def _diag(v: Sequence[float]) -> list[list[float]]:
    return [[float(v[0]), 0.0, 0.0], [0.0, float(v[1]), 0.0], [0.0, 0.0, float(v[2])]]


def _rotate_cov_to_body(r_nb: list[list[float]], var_ned: Sequence[float]) -> list[list[float]]:
    """Rᵀ diag(var) R: NED diagonal covariance expressed in body FRD."""
    return [[sum(r_nb[k][i] * var_ned[k] * r_nb[k][j] for k in range(3)) for j in range(3)] for i in range(3)]


def _finite(v: Iterable[float]) -> bool:
    return all(map(math.isfinite, v))


def reasons_text(r: FaultReason) -> str:
    """``FaultReason`` bits as ``"STUCK,NOISE"`` (empty for NONE)."""
    return ",".join(f.name for f in FaultReason if f and f in r and f.name)


# --------------------------------------------------------------------------------------------- timesync

class TimesyncEstimator:
    """Offset to the autopilot's clock from TIMESYNC round trips (NTP-style minimum-RTT filter).

    offset_ns = tc1 − (ts1 + t_rx)/2 of the round trip with the smallest RTT among the last ``window``;
    autopilot_time_ns = our_time_ns + offset_ns.
    """

    def __init__(self, window: int = 16, max_rtt_ns: int = 200_000_000) -> None:
        self._samples: deque[tuple[int, int]] = deque(maxlen=window)   # (rtt_ns, offset_ns)
        self._pending: deque[int] = deque(maxlen=8)
        self.max_rtt_ns = max_rtt_ns
        self.offset_ns: int | None = None
        self.rtt_ns: int | None = None

    def request(self, now_ns: int) -> int:
        self._pending.append(now_ns)
        return now_ns

    def reply(self, tc1: int, ts1: int, now_ns: int) -> bool:
        """Feed a TIMESYNC reply; False when it does not answer one of our requests or its RTT is bad."""
        if ts1 not in self._pending:
            return False
        self._pending.remove(ts1)
        rtt = now_ns - ts1
        if rtt < 0 or rtt > self.max_rtt_ns:
            return False
        self._samples.append((rtt, tc1 - (ts1 + now_ns) // 2))
        self.rtt_ns, self.offset_ns = min(self._samples)
        return True


# --------------------------------------------------------------------------------------------- component

@dataclass
class _Pending:
    severity: int
    text: str


@dataclass
class ComponentStats:
    epochs: int = 0
    sent: dict[str, int] = field(default_factory=dict)
    commands: dict[int, int] = field(default_factory=dict)
    texts_dropped: int = 0


class MavComponent:
    """The vimu-mav MAVLink component (see module docstring).

    ``identity``: :class:`Identity`; ``rates``: configured :class:`Rates`; ``params``: the service's
    :class:`~vimu_mav.params.ParamRegistry` (answered for PARAM_* requests; the MAVLink-layer entries of
    :func:`mavlink_param_specs` that it contains drive rates and ODOMETRY mode live; None: an in-memory
    registry of :func:`mavlink_param_specs` only, so a GCS still gets a parameter list); ``odometry``:
    :class:`OdometryConfig`; ``seq_start``: first MAVLink sequence number; ``version``: (major, minor,
    patch) for AUTOPILOT_VERSION.
    """

    def __init__(self, identity: Identity = Identity.vehicle(), rates: Rates = Rates(),
                 params: ParamRegistry | None = None, *, odometry: OdometryConfig = OdometryConfig(),
                 text_limit: TextLimit = TextLimit(), seq_start: int = 0,
                 version: tuple[int, int, int] | None = None) -> None:
        self.identity = identity
        self.rates = rates
        self.odometry = odometry
        if params is None:      # QGC waits for a parameter list: always have at least our own, in memory
            params = ParamRegistry(mavlink_param_specs(rates, odometry))
        self.params: ParamRegistry = params
        self.text_limit = text_limit
        self._mav = M.MAVLink(None, identity.sysid, identity.compid)
        self._mav.seq = seq_start & 0xFF
        self.sched = RateScheduler()
        for name, (rfield, _, _) in STREAMS.items():
            self.sched.set_rate(name, getattr(rates, rfield))
        self.stats = ComponentStats()
        self.timesync = TimesyncEstimator()
        self.autopilot: tuple[int, int] | None = None   # (sysid, compid) of the autopilot once seen
        self.autopilot_type: int | None = None
        self.last_epoch: Epoch | None = None
        self.last_status: BoardStatus | None = None
        self.link_errors = 0
        self.link_drop_permille = 0
        self._prev_health: dict[int, ImuHealth] | None = None
        self._prev_degraded = False
        self._prev_nused: int | None = None
        #: pending texts by MAVLink severity (0 EMERGENCY … 7 DEBUG), each FIFO: the most severe go first
        self._texts: list[deque[_Pending]] = [deque() for _ in range(8)]
        self._n_texts = 0
        self._text_id = 0                      # id of the last chunked STATUSTEXT (1..65535, then wraps)
        self._tokens = float(text_limit.burst)
        self._token_t_us: int | None = None
        self._boot_id: int | None = None
        self._stream_sets: dict[tuple[bool, bool, bool], tuple[str, ...]] = {}
        self._prev_health_tuple: tuple[ImuHealth, ...] | None = None
        #: stream → the messages it sends for an epoch, packed by :meth:`on_epoch` in STREAMS order
        self._builders: dict[str, Any] = {
            "HEARTBEAT": lambda e: [self._heartbeat()],
            "SYS_STATUS": lambda e: [self._sys_status(e)],
            "ATTITUDE": lambda e: [self._attitude(e)],
            "ATTITUDE_QUATERNION": lambda e: [self._attitude_quaternion(e)],
            "HIGHRES_IMU": lambda e: [self._highres_virtual(e)],
            "HIGHRES_IMU_N": self._highres_per_imu,
            "ODOMETRY": lambda e: [self._odometry(e)],
            "NAMED_VALUE_FLOAT": self._named_values,
            "TIMESYNC": lambda e: [M.MAVLink_timesync_message(0, self.timesync.request(e.t_us * 1000))],
        }
        if version is None:
            from . import __version__
            parts = [int(p) if p.isdigit() else 0 for p in __version__.split(".")[:3]]
            version = tuple((parts + [0, 0, 0])[:3])  # type: ignore[assignment]
        self.version = version
        # the registry drives the streams: a parameter set changes a rate at once
        for name, (_, _, pname) in STREAMS.items():
            if pname in params:
                self.sched.set_rate(name, params.get(pname))
        self._odom_from_params()
        params.subscribe(self._on_param)

    # -- identity ----------------------------------------------------------------------------------------
    @property
    def sysid(self) -> int:
        return self._mav.srcSystem

    @property
    def compid(self) -> int:
        return self._mav.srcComponent

    @property
    def seq(self) -> int:
        """Sequence number of the next packet."""
        return self._mav.seq

    # -- parameters ---------------------------------------------------------------------------------------
    def _on_param(self, name: str, value: float) -> None:
        for sname, (_, _, pname) in STREAMS.items():
            if pname == name:
                self.sched.set_rate(sname, value)
                return
        if name in ("MAV_ODOM_MODE", "MAV_ODOM_DR"):
            self._odom_from_params()

    def _odom_from_params(self) -> None:
        p = self.params
        if "MAV_ODOM_MODE" in p:
            self.odometry = replace(self.odometry, mode=int(p.get("MAV_ODOM_MODE")))
        if "MAV_ODOM_DR" in p:
            self.odometry = replace(self.odometry, dead_reckoning=bool(p.get("MAV_ODOM_DR")))

    # -- packing -------------------------------------------------------------------------------------------
    def _pack(self, msg: M.MAVLink_message) -> M.MAVLink_message:
        msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) & 0xFF
        t = msg.get_type()
        self.stats.sent[t] = self.stats.sent.get(t, 0) + 1
        return msg

    def pack(self, msg: M.MAVLink_message) -> M.MAVLink_message:
        """Pack a message built elsewhere with our identity and sequence (e.g. a STATUSTEXT of the shell)."""
        return self._pack(msg)

    # -- epochs --------------------------------------------------------------------------------------------
    def on_epoch(self, epoch: Epoch) -> list[M.MAVLink_message]:
        """Messages due at ``epoch.t_us``: health texts first, then the scheduled streams.

        Most epochs carry nothing (at 2 × 400 Hz about 80 of 400 a second carry a stream), so what they
        cost is kept to three checks, each exact: the health transitions run only when the health tuple
        object, the degraded flag or ``n_used`` differ from the last epoch's (the fusion shares one tuple
        between epochs while nothing moved); a full text bucket with nothing waiting only notes the time;
        the scheduler (:meth:`RateScheduler.fire`) compares ``t`` with the cached earliest due time of the
        streams this epoch can send."""
        self.stats.epochs += 1
        t = epoch.t_us
        self.last_epoch = epoch
        v = epoch.virtual
        if (v.health is not self._prev_health_tuple or v.degraded != self._prev_degraded
                or v.n_used != self._prev_nused):
            self._health_transitions(epoch)
        for ev in epoch.events:
            self._queue_text(M.MAV_SEVERITY_INFO, ev)
        out = self._flush_texts(t)
        build = self._builders
        for name in self.sched.fire(self._streams(bool(epoch.per_imu)), t):
            out += map(self._pack, build[name](epoch))
        return out

    def _streams(self, per_imu: bool) -> tuple[str, ...]:
        """The streams :meth:`on_epoch` asks the scheduler about, in its order (the gated ones only when
        their condition holds)."""
        key = (per_imu, self.odometry.mode != ODOM_OFF,
               self.autopilot is not None and not self.identity.standalone)
        names = self._stream_sets.get(key)
        if names is None:
            names = tuple(n for n in STREAMS
                          if (n != "HIGHRES_IMU_N" or key[0]) and (n != "ODOMETRY" or key[1])
                          and (n != "TIMESYNC" or key[2]))
            self._stream_sets[key] = names
        return names

    def next_due_us(self) -> int | None:
        """Sample time from which the next epoch carries an output: the earliest due stream (gated as for
        the last epoch) or a waiting STATUSTEXT once the bucket has a token; :data:`DUE_NOW`: the next
        epoch; None: nothing scheduled. An I/O shell may leave the epochs before it unprocessed until
        then — nothing would leave for them (the live loop's batching, service.py)."""
        e = self.last_epoch
        t = self.sched.earliest_us(self._streams(bool(e.per_imu) if e is not None else False))
        if self._n_texts or self.stats.texts_dropped:
            if self._tokens >= 1.0 or self._token_t_us is None:
                tt = DUE_NOW
            elif self.text_limit.per_s > 0:
                tt = self._token_t_us + math.ceil((1.0 - self._tokens) / self.text_limit.per_s * 1e6)
            else:
                tt = None
            if tt is not None:
                t = tt if t is None else min(t, tt)
        return t

    def on_tick(self, t_us: int, stale_after_us: int = 500_000) -> list[M.MAVLink_message]:
        """Keep HEARTBEAT and SYS_STATUS going when no epoch arrives (board silent); ``t_us`` on board time.

        After ``stale_after_us`` without an epoch every sensor is reported unhealthy and the state CRITICAL.
        """
        last = self.last_epoch
        if last is not None and t_us - last.t_us < stale_after_us:
            return []
        out = self._flush_texts(t_us)
        if self.sched.due("HEARTBEAT", t_us):
            out.append(self._pack(self._heartbeat(stale=True)))
        if self.sched.due("SYS_STATUS", t_us):
            out.append(self._pack(self._sys_status(last, stale=True)))
        return out

    # -- board status --------------------------------------------------------------------------------------
    def on_board_status(self, status: BoardStatus, link_errors: int | None = None,
                        drop_rate_permille: int | None = None) -> list[M.MAVLink_message]:
        """Record a board STATUS (I²C error counters go to SYS_STATUS errors_count1..4); texts on a reset
        or a failed self-test. ``link_errors`` / ``drop_rate_permille`` of the board link (decoder counters)
        fill SYS_STATUS errors_comm / drop_rate_comm (in 0.01 %)."""
        prev = self.last_status
        self.last_status = status
        if link_errors is not None:
            self.link_errors = link_errors
        if drop_rate_permille is not None:
            self.link_drop_permille = drop_rate_permille
        if self._boot_id is not None and status.boot_id != self._boot_id:
            self._queue_text(M.MAV_SEVERITY_WARNING, f"vIMU: board reset (boot {status.boot_id})")
        self._boot_id = status.boot_id
        for k, s in enumerate(status.imus):
            was = prev.imus[k].st_result if prev is not None and k < len(prev.imus) else 0x0F
            if (s.st_result & 0x0F) != 0x0F and (was & 0x0F) == 0x0F:
                self._queue_text(M.MAV_SEVERITY_ERROR, f"vIMU: IMU{k + 1} self-test failed 0x{s.st_result:02X}")
        return self._flush_texts(status.t_us)

    # -- STATUSTEXT ---------------------------------------------------------------------------------------
    def statustext(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT (sent, rate-limited, with the next epoch/tick/status)."""
        self._queue_text(severity, text)

    def _queue_text(self, severity: int, text: str) -> None:
        """Queue one text. A full queue drops its oldest text of the lowest severity (the new one when no
        pending text is less severe), so that an INFO burst never pushes out a CRITICAL."""
        severity = min(max(int(severity), 0), 7)
        logger.info("statustext[%d] %s", severity, text)
        if self._n_texts >= self.text_limit.queue:
            self.stats.texts_dropped += 1
            worst = max((k for k in range(8) if self._texts[k]), default=-1)
            if worst < severity:
                return
            self._texts[worst].popleft()
            self._n_texts -= 1
        self._texts[severity].append(_Pending(severity, text))
        self._n_texts += 1

    def _pop_text(self) -> _Pending:
        """The most severe pending text, the oldest of that severity. (ArduPilot's queue is FIFO; behind the
        rate limit FIFO held a fallback's CRITICAL 5.7 s behind INFO texts queued before it.)"""
        for q in self._texts:
            if q:
                self._n_texts -= 1
                return q.popleft()
        raise IndexError("no text pending")

    def _flush_texts(self, t_us: int) -> list[M.MAVLink_message]:
        lim = self.text_limit
        if not self._n_texts and not self.stats.texts_dropped and self._tokens == lim.burst:
            # nothing waiting and the bucket full: it stays full (min(burst, burst + refill) is burst
            # exactly), only its time moves
            self._token_t_us = t_us if self._token_t_us is None else max(t_us, self._token_t_us)
            return []
        if self._token_t_us is not None and t_us > self._token_t_us:
            self._tokens = min(float(lim.burst), self._tokens + (t_us - self._token_t_us) * 1e-6 * lim.per_s)
        self._token_t_us = t_us if self._token_t_us is None else max(t_us, self._token_t_us)
        out = []
        while self._n_texts and self._tokens >= 1.0:
            p = self._pop_text()
            out += [self._pack(m) for m in self._statustext_msgs(p.severity, p.text)]
            self._tokens -= 1.0
        if self.stats.texts_dropped and not self._n_texts and self._tokens >= 1.0:
            out += [self._pack(m) for m in self._statustext_msgs(
                M.MAV_SEVERITY_WARNING, f"vIMU: {self.stats.texts_dropped} status texts dropped")]
            self.stats.texts_dropped = 0
            self._tokens -= 1.0
        return out

    def _statustext_msgs(self, severity: int, text: str) -> list[M.MAVLink_statustext_message]:
        """One STATUSTEXT, or for a text over 50 bytes the MAVLink 2 chunks of one long text: the same
        non-zero ``id``, ``chunk_seq`` from 0, the last chunk shorter than 50 bytes (NUL-terminated; an
        empty one follows a text of exactly k × 50 bytes), as QGroundControl and MAVProxy reassemble them.
        At most ``MAX_TEXT_CHUNKS`` chunks (a longer text is cut there)."""
        raw = text.encode("utf-8", errors="replace")
        if len(raw) <= 50:
            return [M.MAVLink_statustext_message(severity, raw)]
        raw = raw[:50 * MAX_TEXT_CHUNKS - 1]
        self._text_id = self._text_id % 0xFFFF + 1
        parts = [raw[i:i + 50] for i in range(0, len(raw), 50)]
        if len(parts[-1]) == 50:
            parts.append(b"")
        return [M.MAVLink_statustext_message(severity, c, self._text_id, k) for k, c in enumerate(parts)]

    def _health_transitions(self, epoch: Epoch) -> None:
        v = epoch.virtual
        prev = self._prev_health
        cur = {h.imu: h for h in v.health}
        for k, h in cur.items():
            p = prev.get(k) if prev is not None else None
            name = f"IMU{k + 1}"
            if p is None:
                if h.state != Health.HEALTHY:
                    self._queue_text(_state_severity(h.state),
                                     f"vIMU: {name} {h.state.name} {reasons_text(h.reasons)}".rstrip())
            elif p.state != h.state:
                self._queue_text(_state_severity(h.state),
                                 f"vIMU: {name} {p.state.name}->{h.state.name} {reasons_text(h.reasons)}".rstrip())
            if h.mag_excluded != (p.mag_excluded if p is not None else False):
                self._queue_text(M.MAV_SEVERITY_WARNING if h.mag_excluded else M.MAV_SEVERITY_INFO,
                                 f"vIMU: {name} mag {'excluded' if h.mag_excluded else 'readmitted'}")
        if prev is not None:
            for k in prev.keys() - cur.keys():
                self._queue_text(M.MAV_SEVERITY_ERROR, f"vIMU: IMU{k + 1} lost")
        if v.degraded != self._prev_degraded:
            # degraded: an unresolved disagreement (one IMU held alone), or an excluded IMU in use alone as a
            # fallback (its weight > 0: no IMU in use had a reading within range)
            spare = [h.imu for h in v.health if h.state == Health.EXCLUDED and h.weight > 0.0]
            self._queue_text(M.MAV_SEVERITY_CRITICAL if v.degraded else M.MAV_SEVERITY_NOTICE,
                             ("vIMU: DEGRADED, IMU%d (excluded) as a fallback" % (spare[0] + 1) if spare
                              else "vIMU: DEGRADED, culprit unknown") if v.degraded else "vIMU: degraded cleared")
        if v.n_used == 0 and self._prev_nused != 0 and v.health:
            self._queue_text(M.MAV_SEVERITY_CRITICAL, "vIMU: no IMU in use")
        self._prev_health = cur
        self._prev_health_tuple = v.health
        self._prev_degraded = v.degraded
        self._prev_nused = v.n_used

    # -- encoders ------------------------------------------------------------------------------------------
    def _system_state(self, epoch: Epoch | None, stale: bool = False) -> int:
        if epoch is None:
            return M.MAV_STATE_BOOT          # no epoch yet: starting (the board may still be booting)
        v = epoch.virtual
        if stale or v.degraded or (v.health and v.n_used == 0):
            return M.MAV_STATE_CRITICAL
        return M.MAV_STATE_ACTIVE if not epoch.nav.rest else M.MAV_STATE_STANDBY

    def _heartbeat(self, stale: bool = False) -> M.MAVLink_heartbeat_message:
        idt = self.identity
        return M.MAVLink_heartbeat_message(idt.mav_type, idt.autopilot, 0, 0,
                                           self._system_state(self.last_epoch, stale), 3)

    def sensor_bits(self, epoch: Epoch | None, stale: bool = False) -> tuple[int, int, int]:
        """SYS_STATUS (present, enabled, healthy) bits: gyro/accel/mag per IMU (IMU 2 → the *2 bits), AHRS."""
        present = enabled = healthy = 0
        if epoch is None:
            return AHRS_BIT, AHRS_BIT, 0
        v = epoch.virtual
        for h in v.health:
            if h.imu >= len(SENSOR_BITS):
                continue
            g, a, m = SENSOR_BITS[h.imu]
            present |= g | a | m
            used = h.state != Health.EXCLUDED
            if used:
                enabled |= g | a
            if not h.mag_excluded and used:
                enabled |= m
            ok = h.state in (Health.HEALTHY, Health.READMITTING) and not stale
            other = h.reasons & ~(_ACC_ONLY | _GYR_ONLY)
            if ok or (h.state == Health.SUSPECT and not stale and not other):
                # a SUSPECT IMU blamed only for one sensor's disagreement keeps the other healthy
                if ok or not (h.reasons & _GYR_ONLY):
                    healthy |= g
                if ok or not (h.reasons & _ACC_ONLY):
                    healthy |= a
            if (ok and not h.mag_excluded and not (h.reasons & FaultReason.MAG_DISTURBED)):
                healthy |= m
        present |= AHRS_BIT
        enabled |= AHRS_BIT
        if (not stale and not v.degraded and (v.n_used > 0 or not v.health)
                and _finite(epoch.nav.q_nb)):
            healthy |= AHRS_BIT
        return present, enabled, healthy

    def _sys_status(self, epoch: Epoch | None, stale: bool = False) -> M.MAVLink_sys_status_message:
        present, enabled, healthy = self.sensor_bits(epoch, stale)
        errs = [0, 0, 0, 0]
        if self.last_status is not None:
            for k, s in enumerate(self.last_status.imus[:4]):
                errs[k] = s.i2c_err_count & 0xFFFF
        return M.MAVLink_sys_status_message(
            present, enabled, healthy, 0, 0xFFFF, -1, -1, min(self.link_drop_permille * 10, 10000),
            self.link_errors & 0xFFFF, *errs)

    @staticmethod
    def _ms(t_us: int) -> int:
        return (t_us // 1000) & 0xFFFFFFFF

    def _attitude(self, e: Epoch) -> M.MAVLink_attitude_message:
        r, p, y = quat_to_euler(e.nav.q_nb)
        w = e.nav.rate_body_rads
        return M.MAVLink_attitude_message(self._ms(e.t_us), r, p, y, w[0], w[1], w[2])

    def _attitude_quaternion(self, e: Epoch) -> M.MAVLink_attitude_quaternion_message:
        q = e.nav.q_nb
        w = e.nav.rate_body_rads
        return M.MAVLink_attitude_quaternion_message(self._ms(e.t_us), q[0], q[1], q[2], q[3],
                                                     w[0], w[1], w[2], [1.0, 0.0, 0.0, 0.0])

    @staticmethod
    def _highres(t_us: int, acc: Sequence[float], gyr: Sequence[float], mag_ut: Sequence[float] | None,
                 temp_c: float, imu_id: int) -> M.MAVLink_highres_imu_message:
        fields_updated = HRI_ACC | HRI_GYR
        mag = (0.0, 0.0, 0.0)
        if mag_ut is not None and _finite(mag_ut):
            mag = (mag_ut[0] * G_PER_UT, mag_ut[1] * G_PER_UT, mag_ut[2] * G_PER_UT)
            fields_updated |= HRI_MAG
        if math.isfinite(temp_c):
            fields_updated |= HRI_TEMP
        else:
            temp_c = 0.0
        return M.MAVLink_highres_imu_message(t_us, acc[0], acc[1], acc[2], gyr[0], gyr[1], gyr[2],
                                             mag[0], mag[1], mag[2], 0.0, 0.0, 0.0, temp_c,
                                             fields_updated, imu_id)

    def _highres_virtual(self, e: Epoch) -> M.MAVLink_highres_imu_message:
        v = e.virtual
        return self._highres(e.t_us, v.acc_mps2, v.gyr_rads, v.mag_ut, v.temp_c, 0)

    def _highres_per_imu(self, e: Epoch) -> list[M.MAVLink_highres_imu_message]:
        return [self._highres(b.t_us, b.acc_mps2, b.gyr_rads, b.mag_ut, NAN, b.imu + 1)
                for b in sorted(e.per_imu, key=lambda b: b.imu)]

    def odometry_quality(self, e: Epoch) -> int:
        """-1 no IMU used, 0 unknown, 1..100 from the worst attitude standard deviation (capped 50 degraded)."""
        v = e.virtual
        if (v.health and v.n_used == 0) or not _finite(e.nav.q_nb):
            return -1
        known = [x for x in e.nav.att_var if math.isfinite(x)]
        if not known:
            return 0
        std_deg = math.degrees(math.sqrt(max(0.0, max(known))))
        q = int(round(100.0 * (1.0 - std_deg / self.odometry.quality_zero_deg)))
        q = max(1, min(100, q))
        return min(q, 50) if v.degraded else q

    def _odometry(self, e: Epoch) -> M.MAVLink_odometry_message:
        n = e.nav
        cfg = self.odometry
        frame = M.MAV_FRAME_LOCAL_FRD if cfg.mode == ODOM_ARDUPILOT else M.MAV_FRAME_LOCAL_NED
        att_block = _diag(n.att_var)
        rate_block = _diag(e.virtual.gyr_var)
        if cfg.dead_reckoning:
            r_nb = quat_to_dcm(n.q_nb)
            x, y, z = n.pos_ned_m
            vb = [sum(r_nb[k][i] * n.vel_ned_mps[k] for k in range(3)) for i in range(3)]   # Rᵀ v_ned
            pose = _block_cov_ut(_diag(n.pos_var), att_block)
            vel = _block_cov_ut(_rotate_cov_to_body(r_nb, n.vel_var), rate_block)
        else:
            x = y = z = NAN
            vb = [NAN, NAN, NAN]
            pose = _block_cov_ut(None, att_block)
            vel = _block_cov_ut(None, rate_block)
        w = n.rate_body_rads
        return M.MAVLink_odometry_message(
            e.t_us, frame, M.MAV_FRAME_BODY_FRD, x, y, z, list(n.q_nb), vb[0], vb[1], vb[2], w[0], w[1], w[2],
            pose, vel, n.reset_counter & 0xFF, cfg.estimator_type,
            self.odometry_quality(e))

    def _named_values(self, e: Epoch) -> list[M.MAVLink_named_value_float_message]:
        ms = self._ms(e.t_us)
        out = []
        for h in sorted(e.virtual.health, key=lambda h: h.imu):
            k = h.imu + 1
            out.append(M.MAVLink_named_value_float_message(ms, f"IMU{k}_W".encode(), float(h.weight)))
            out.append(M.MAVLink_named_value_float_message(ms, f"IMU{k}_MW".encode(), float(h.mag_weight)))
            out.append(M.MAVLink_named_value_float_message(ms, f"IMU{k}_ST".encode(), float(int(h.state))))
            out.append(M.MAVLink_named_value_float_message(ms, f"IMU{k}_FLT".encode(), float(int(h.reasons))))
        out.append(M.MAVLink_named_value_float_message(ms, b"VIMU_NUSED", float(e.virtual.n_used)))
        return out

    def autopilot_version(self) -> M.MAVLink_autopilot_version_message:
        caps = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT)
        major, minor, patch = self.version
        sw = (major << 24) | (minor << 16) | (patch << 8) | M.FIRMWARE_VERSION_TYPE_DEV
        uid = self.identity.uid or ((self.sysid << 8) | self.compid)
        return M.MAVLink_autopilot_version_message(caps, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid,
                                                   [0] * 18)

    # -- incoming ------------------------------------------------------------------------------------------
    def on_message(self, msg: Any, from_endpoint: object = None, t_us: int | None = None) -> list[M.MAVLink_message]:
        """Replies to one received message. ``t_us``: receive time on our (board) time base, for TIMESYNC;
        default the last epoch's time. ``from_endpoint`` is informational (the Router routes replies)."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA" or mtype == "UNKNOWN":
            return []
        now_us = t_us if t_us is not None else (self.last_epoch.t_us if self.last_epoch else 0)
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == (self.sysid, self.compid):
            return []          # our own packets looped back by someone
        if mtype == "HEARTBEAT":
            self._heartbeat_in(msg, src)
            return []
        if mtype == "TIMESYNC":
            if msg.tc1 == 0:
                return [self._pack(M.MAVLink_timesync_message(now_us * 1000, msg.ts1))]
            if self.timesync.reply(msg.tc1, msg.ts1, now_us * 1000):
                logger.debug("timesync offset %d ns rtt %s", self.timesync.offset_ns, self.timesync.rtt_ns)
            return []
        r = self.params.handle(msg, self.sysid, self.compid)
        if r is not None:
            return [self._pack(m) for m in r]
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            return self._command(msg, src)
        if mtype.startswith("MISSION_"):
            return self._mission(msg, src)
        return []

    def _heartbeat_in(self, msg: Any, src: tuple[int, int]) -> None:
        if msg.type == M.MAV_TYPE_GCS or msg.autopilot == M.MAV_AUTOPILOT_INVALID:
            return
        if self.identity.standalone:
            return
        if self.autopilot is None:
            if self.identity.learn_sysid or src[0] == self.identity.sysid:
                self.autopilot = src
                self.autopilot_type = msg.autopilot
                logger.info("autopilot %d:%d (MAV_AUTOPILOT %d)", src[0], src[1], msg.autopilot)
                if self.identity.learn_sysid and src[0] != self._mav.srcSystem:
                    logger.info("adopting the autopilot's system id %d", src[0])
                    self._mav.srcSystem = src[0]

    def _for_us(self, ts: int, tc: int, exact_component: bool = False) -> bool:
        if ts not in (0, self.sysid):
            return False
        if exact_component:
            return tc == self.compid or (tc == 0 and self.identity.standalone)
        return tc in (0, self.compid)

    def _ack(self, cmd: int, result: int, src: tuple[int, int]) -> M.MAVLink_message:
        self.stats.commands[cmd] = self.stats.commands.get(cmd, 0) + 1
        return self._pack(M.MAVLink_command_ack_message(cmd, result, 0, 0, src[0], src[1]))

    def _command(self, msg: Any, src: tuple[int, int]) -> list[M.MAVLink_message]:
        if not self._for_us(msg.target_system, msg.target_component):
            return []
        broadcast = msg.target_component == 0
        cmd = msg.command
        p1 = msg.param1
        p2 = msg.param2
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = MSGID_TO_STREAM.get(int(p1))
            if name is None:
                return [self._ack(cmd, M.MAV_RESULT_DENIED, src)]
            lo, hi = RATE_RANGE.get(name, (0.0, math.inf))
            if p2 != 0 and (p2 < 0 and lo > 0 or p2 > 0 and not (lo <= 1e6 / p2 <= hi)):
                return [self._ack(cmd, M.MAV_RESULT_DENIED, src)]
            if p2 == 0:
                self.sched.set_rate(name, self._configured_rate(name))
            elif p2 < 0:
                self.sched.set_interval(name, 0)
            else:
                self.sched.set_interval(name, int(p2))
            logger.info("message interval %s -> %d us", name, self.sched.interval_us(name))
            return [self._ack(cmd, M.MAV_RESULT_ACCEPTED, src)]
        if cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            name = MSGID_TO_STREAM.get(int(p1))
            if name is None:
                return [self._pack(M.MAVLink_message_interval_message(int(p1), 0)),
                        self._ack(cmd, M.MAV_RESULT_ACCEPTED, src)]
            iv = self.sched.interval_us(name)
            return [self._pack(M.MAVLink_message_interval_message(int(p1), iv if iv > 0 else -1)),
                    self._ack(cmd, M.MAV_RESULT_ACCEPTED, src)]
        if cmd == M.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(int(p1), p2, src, broadcast)
        if cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return [self._ack(cmd, M.MAV_RESULT_ACCEPTED, src), self._pack(self.autopilot_version())]
        if cmd == M.MAV_CMD_PREFLIGHT_STORAGE:
            if int(p1) == 0 or int(p1) == 1:        # read / write: values are always persisted
                return [self._ack(cmd, M.MAV_RESULT_ACCEPTED, src)]
            if int(p1) == 2:
                self.params.reset_defaults()
                return [self._ack(cmd, M.MAV_RESULT_ACCEPTED, src)]
            return [self._ack(cmd, M.MAV_RESULT_UNSUPPORTED, src)]
        if broadcast:
            return []       # do not answer other components' broadcast commands
        return [self._ack(cmd, M.MAV_RESULT_UNSUPPORTED, src)]

    def _configured_rate(self, name: str) -> float:
        rfield, _, pname = STREAMS[name]
        if pname in self.params:
            return self.params.get(pname)
        return getattr(self.rates, rfield)

    def _request_message(self, msgid: int, p2: float, src: tuple[int, int], broadcast: bool) -> list[M.MAVLink_message]:
        cmd = M.MAV_CMD_REQUEST_MESSAGE
        e = self.last_epoch
        build: dict[int, Any] = {
            M.MAVLINK_MSG_ID_HEARTBEAT: lambda: self._heartbeat(),
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.autopilot_version,
            M.MAVLINK_MSG_ID_SYS_STATUS: lambda: self._sys_status(e),
        }
        if e is not None:
            build.update({
                M.MAVLINK_MSG_ID_ATTITUDE: lambda: self._attitude(e),
                M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: lambda: self._attitude_quaternion(e),
                M.MAVLINK_MSG_ID_HIGHRES_IMU: lambda: self._highres_virtual(e),
                M.MAVLINK_MSG_ID_ODOMETRY: lambda: self._odometry(e),
            })
        if msgid == M.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
            name = MSGID_TO_STREAM.get(int(p2))
            iv = self.sched.interval_us(name) if name else 0
            return [self._ack(cmd, M.MAV_RESULT_ACCEPTED, src),
                    self._pack(M.MAVLink_message_interval_message(int(p2), iv if iv > 0 else (-1 if name else 0)))]
        if msgid in build:
            return [self._ack(cmd, M.MAV_RESULT_ACCEPTED, src), self._pack(build[msgid]())]
        if msgid in (M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                     M.MAVLINK_MSG_ID_HIGHRES_IMU, M.MAVLINK_MSG_ID_ODOMETRY):
            return [self._ack(cmd, M.MAV_RESULT_TEMPORARILY_REJECTED, src)]    # no epoch yet
        if broadcast:
            return []
        return [self._ack(cmd, M.MAV_RESULT_UNSUPPORTED, src)]

    def _mission(self, msg: Any, src: tuple[int, int]) -> list[M.MAVLink_message]:
        """An empty mission store: lists are answered with MISSION_COUNT 0, uploads refused."""
        mtype = msg.get_type()
        if mtype == "MISSION_ACK" or not hasattr(msg, "target_system"):
            return []
        if not self._for_us(msg.target_system, msg.target_component, exact_component=True):
            return []
        mt = getattr(msg, "mission_type", 0)
        if mtype == "MISSION_REQUEST_LIST":
            return [self._pack(M.MAVLink_mission_count_message(src[0], src[1], 0, mt))]
        if mtype in ("MISSION_CLEAR_ALL",):
            return [self._pack(M.MAVLink_mission_ack_message(src[0], src[1], M.MAV_MISSION_ACCEPTED, mt))]
        if mtype in ("MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_WRITE_PARTIAL_LIST"):
            return [self._pack(M.MAVLink_mission_ack_message(src[0], src[1], M.MAV_MISSION_UNSUPPORTED, mt))]
        if mtype in ("MISSION_REQUEST", "MISSION_REQUEST_INT"):
            return [self._pack(M.MAVLink_mission_ack_message(src[0], src[1], M.MAV_MISSION_INVALID_SEQUENCE, mt))]
        return []

    # -- time ----------------------------------------------------------------------------------------------
    def autopilot_time_us(self, t_us: int) -> int | None:
        """``t_us`` (our board time) on the autopilot's clock, from TIMESYNC; None before the first sync."""
        off = self.timesync.offset_ns
        return None if off is None else (t_us * 1000 + off) // 1000


def _state_severity(state: Health) -> int:
    return {Health.HEALTHY: M.MAV_SEVERITY_INFO, Health.SUSPECT: M.MAV_SEVERITY_WARNING,
            Health.EXCLUDED: M.MAV_SEVERITY_ERROR, Health.READMITTING: M.MAV_SEVERITY_NOTICE}[state]


def packet_bytes(msgs: Iterable[M.MAVLink_message]) -> list[bytes]:
    """The wire packets of packed messages."""
    return [bytes(m.get_msgbuf()) for m in msgs]


__all__ = ["Identity", "Rates", "OdometryConfig", "TextLimit", "MavComponent", "RateScheduler",
           "TimesyncEstimator", "DUE_NOW", "mavlink_param_specs", "quat_to_euler", "upper_triangle", "ut_index",
           "packet_bytes", "STREAMS", "ODOM_OFF", "ODOM_PX4", "ODOM_ARDUPILOT"]
