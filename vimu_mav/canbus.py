"""The CAN mapping of the board link (``docs/protocol.md`` § CAN mapping): encoder and sample rebuilder.

Classic CAN, 11-bit ``id = 0x100 | imu << 4 | msg``, 8-byte little-endian payloads::

    0x0 GYR   i16 gx gy gz, u16 seq          0x3 QUAT  i16 qx qy qz, i8 temp, u8 seq & 0xFF
    0x1 ACC   i16 ax ay az, u16 seq          0x4 MAG   i16 mx my mz, u16 seq   (only with MAG_NEW)
    0x2 TIME  u16 seq, u32 t_us, u8 calib_stat, u8 flags
    0xF STATUS u8 sys_status, u8 sys_err, u8 st_result, u8 opr_mode, u16 i2c_err_count, u16 boot_id

What CAN does not carry, and what :class:`CanDecoder` fills in instead (documented per field):

* ``temp_c`` / ``raw.temp``: from the last QUAT frame of that IMU (IMU_FULL only); NaN / 0 before one.
* ``mag_ut`` / ``raw.mag``: held from the last MAG frame; NaN / (0, 0, 0) before the first one. The
  sample's ``flags`` keep MAG_NEW only when the MAG frame of that very ``seq`` arrived.
* ``quat``: qw is recomputed as √(1 − x² − y² − z²) (the firmware keeps qw ≥ 0); QUAT_VALID is cleared
  in ``flags`` when the QUAT frame of that ``seq`` is missing. ``raw.flags`` stays as the board sent it.
* ``sys_status`` / ``sys_err`` / ``raw.sys``: held from the last STATUS frame of that IMU; 0 before one.
* ``unit_sel``: not on the bus; given to the decoder (default 0, the BNO055 power-on units).
* :class:`BoardStatus` events: ``seq`` is a local counter, ``t_us`` the latest sample time, ``fw_version``
  0; per IMU ``acc_config``, ``gyr_config0``, ``mag_config``, ``frames_dropped``, ``rate_hz`` are 0.

Pure computation: no I/O, no clock. The bus itself is opened in :mod:`vimu_mav.sources`.
"""
from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass, field

from . import protocol as P
from .samples import BoardEvent, BoardStatus, ImuConfigStatus, ImuSample, RawCounts, SampleFlags

log = logging.getLogger(__name__)

CAN_BASE = 0x100
CAN_GYR = 0x0
CAN_ACC = 0x1
CAN_TIME = 0x2
CAN_QUAT = 0x3
CAN_MAG = 0x4
CAN_STATUS = 0xF
CAN_ID_MIN = CAN_BASE
CAN_ID_MAX = CAN_BASE | ((P.MAX_IMUS - 1) << 4) | 0xF      # 0x17F

V3_SEQ = struct.Struct("<3hH")       # GYR, ACC, MAG
TIME = struct.Struct("<HIBB")
QUAT = struct.Struct("<3hbB")
STATUS = struct.Struct("<BBBBHH")
assert V3_SEQ.size == TIME.size == QUAT.size == STATUS.size == 8

_MAG_NEW = int(SampleFlags.MAG_NEW)
_QUAT_VALID = int(SampleFlags.QUAT_VALID)
_NAN3 = (math.nan, math.nan, math.nan)
#: samples under assembly kept per IMU before the oldest is given up as incomplete
MAX_PENDING = 8


def can_id(imu: int, msg: int) -> int:
    """11-bit identifier of message ``msg`` of IMU ``imu``."""
    return CAN_BASE | (imu << 4) | msg


def _neg16(v: int) -> int:
    return 32767 if v == -32768 else -v


def body_to_can(body: bytes) -> list[tuple[int, bytes]]:
    """CAN frames ``(arb_id, 8-byte payload)`` for one protocol body, in bus-priority (id) order.

    IMU_RAW / IMU_FULL give GYR, ACC, TIME, then QUAT (IMU_FULL only, sign chosen so qw ≥ 0) and MAG
    (only with MAG_NEW). STATUS gives one STATUS frame per IMU. LOG, ACK and CMD are not mapped (empty
    list). A body whose length does not fit its type raises :class:`ValueError`.
    """
    if not body:
        raise ValueError("empty body")
    mtype = body[0]
    if mtype == P.MSG_IMU_RAW or mtype == P.MSG_IMU_FULL:
        layout = P.IMU_RAW if mtype == P.MSG_IMU_RAW else P.IMU_FULL
        if len(body) != layout.size:
            raise ValueError(f"IMU body of type {mtype:#x} must be {layout.size} bytes, got {len(body)}")
        v = layout.unpack(body)
        imu, seq, t_us = v[1], v[2], v[3]
        if imu >= P.MAX_IMUS:
            raise ValueError(f"src {imu} is not an IMU index 0..{P.MAX_IMUS - 1}")
        flags = v[16]
        out = [(can_id(imu, CAN_GYR), V3_SEQ.pack(v[10], v[11], v[12], seq)),
               (can_id(imu, CAN_ACC), V3_SEQ.pack(v[4], v[5], v[6], seq)),
               (can_id(imu, CAN_TIME), TIME.pack(seq, t_us, v[14], flags))]
        if mtype == P.MSG_IMU_FULL:
            qw, qx, qy, qz = v[17:21]
            if qw < 0:
                qx, qy, qz = _neg16(qx), _neg16(qy), _neg16(qz)
            out.append((can_id(imu, CAN_QUAT), QUAT.pack(qx, qy, qz, v[13], seq & 0xFF)))
        if flags & _MAG_NEW:
            out.append((can_id(imu, CAN_MAG), V3_SEQ.pack(v[7], v[8], v[9], seq)))
        return out
    if mtype == P.MSG_STATUS:
        if len(body) < P.STATUS_HEAD.size or len(body) != P.STATUS_HEAD.size + body[12] * P.STATUS_IMU.size:
            raise ValueError(f"STATUS body of {len(body)} bytes does not fit its n_imu")
        _, _, _, _, _, boot_id, n_imu = P.STATUS_HEAD.unpack_from(body)
        out = []
        for k in range(min(n_imu, P.MAX_IMUS)):
            s = ImuConfigStatus(*P.STATUS_IMU.unpack_from(body, P.STATUS_HEAD.size + k * P.STATUS_IMU.size))
            out.append((can_id(k, CAN_STATUS),
                        STATUS.pack(s.sys_status & 0xFF, s.sys_err & 0xFF, s.st_result & 0xFF,
                                    s.opr_mode & 0xFF, s.i2c_err_count & 0xFFFF, boot_id & 0xFFFF)))
        return out
    if mtype in (P.MSG_LOG, P.MSG_ACK, P.MSG_CMD):
        return []
    raise ValueError(f"unknown msg_type {mtype:#x}")


def quat_w(qx: int, qy: int, qz: int) -> int:
    """qw in LSB (2¹⁴ = 1.0) from the vector part, qw ≥ 0."""
    s = (qx * qx + qy * qy + qz * qz) / (P.QUAT_LSB * P.QUAT_LSB)
    return int(round(math.sqrt(max(0.0, 1.0 - s)) * P.QUAT_LSB))


@dataclass
class _Pending:
    """Parts of one ``seq`` under assembly."""

    seq: int
    gyr: tuple[int, int, int] | None = None
    acc: tuple[int, int, int] | None = None
    time: tuple[int, int, int] | None = None          # t_us (u32), calib_stat, flags
    mag: tuple[int, int, int] | None = None
    quat: tuple[int, int, int, int] | None = None     # w, x, y, z counts, w recomputed
    t_host_s: float | None = None

    @property
    def ready(self) -> bool:
        return self.gyr is not None and self.acc is not None and self.time is not None

    @property
    def whole(self) -> bool:
        """Ready, and the optional parts that TIME's flags announce are in as well."""
        if not self.ready:
            return False
        flags = self.time[2]
        return not ((flags & _MAG_NEW and self.mag is None) or (flags & _QUAT_VALID and self.quat is None))


@dataclass
class _ImuState:
    pend: dict[int, _Pending] = field(default_factory=dict)       # insertion (arrival) order
    mag_held: tuple[int, int, int] | None = None
    temp_held: int | None = None
    sys_held: int = 0
    done: int | None = None                                       # seq of the latest sample given up on
    quat_slot: tuple[int, tuple[int, int, int, int]] | None = None  # early QUAT: (seq & 0xFF, counts)


class CanDecoder:
    """Rebuilds :class:`ImuSample` from CAN frames, with the serial decoder's counters and rules.

    A sample is complete when GYR, ACC and TIME of one ``seq`` are in (protocol.md). It is emitted as soon
    as the QUAT / MAG frames its flags announce are in too, or when a frame of another ``seq`` of that
    IMU shows that they are not coming. Incomplete samples are dropped and counted
    (``ImuCounters.incomplete``) once a newer ``seq`` completes. Sequence gaps, duplicates, reorders,
    flag counters, scaling and the 64-bit time are shared with :class:`protocol.StreamDecoder`.

    Counters: ``bytes`` counts payload bytes, ``frames_ok`` accepted CAN frames, ``bad_length`` frames of
    our ids whose payload is not 8 bytes, ``bad_type`` our id range with an unknown message nibble,
    ``status_frames`` emitted :class:`BoardStatus` events. Identifiers outside 0x100–0x17F belong to
    other nodes on the bus: they are ignored and counted in :attr:`foreign`.
    """

    def __init__(self, unit_sel: int | dict[int, int] = 0) -> None:
        self.counters = P.LinkCounters()
        self.foreign = 0
        self.boot_id: int | None = None
        self.last_status: BoardStatus | None = None
        self._unit_sel = unit_sel
        self._seq = P.SequenceTracker()
        self._unwrap = P.TimeUnwrapper()
        self._imus: dict[int, _ImuState] = {}
        self._status_round: dict[int, tuple[int, ...]] = {}
        self._status_held: dict[int, ImuConfigStatus] = {}
        self._status_seq = 0

    def unit_sel(self, imu: int) -> int:
        u = self._unit_sel
        return u.get(imu, 0) if isinstance(u, dict) else u

    def feed(self, arb_id: int, data: bytes, t_host_s: float | None = None) -> list[BoardEvent]:
        """Consume one CAN frame; return the events it completed, in order."""
        c = self.counters
        if arb_id < CAN_ID_MIN or arb_id > CAN_ID_MAX:
            self.foreign += 1
            return []
        c.bytes += len(data)
        imu = (arb_id >> 4) & 0x7
        msg = arb_id & 0xF
        if msg > CAN_MAG and msg != CAN_STATUS:
            c.bad_type += 1
            return []
        if len(data) != 8:
            c.bad_length += 1
            return []
        c.frames_ok += 1
        out: list[BoardEvent] = []
        if msg == CAN_STATUS:
            self._status(imu, bytes(data), t_host_s, out)
            return out
        st = self._imus.get(imu)
        if st is None:
            st = self._imus[imu] = _ImuState()
        if msg == CAN_QUAT:
            qx, qy, qz, temp, lo = QUAT.unpack(data)
            q = (quat_w(qx, qy, qz), qx, qy, qz)
            st.temp_held = temp
            for p in reversed(st.pend.values()):          # the newest pending seq with this low byte
                if p.seq & 0xFF == lo:
                    p.quat = q
                    p.t_host_s = t_host_s
                    if p.whole:
                        self._emit_upto(imu, st, p.seq, out)
                    return out
            st.quat_slot = (lo, q)
            return out
        if msg == CAN_TIME:
            seq, t_us, calib, flags = TIME.unpack(data)
            part = (t_us, calib, flags)
        else:
            x, y, z, seq = V3_SEQ.unpack(data)
            part = (x, y, z)
            if msg == CAN_MAG:
                st.mag_held = part
        p = st.pend.get(seq)
        if p is None and msg == CAN_MAG and st.done is not None and (st.done - seq) & 0xFFFF < 32768:
            return out                  # a late MAG of a sample already emitted: it only updates the hold
        if p is None:
            self._new_seq(imu, st, out)
            p = st.pend[seq] = _Pending(seq)
            q = st.quat_slot
            if q is not None and q[0] == seq & 0xFF:      # a QUAT that overtook its GYR
                p.quat = q[1]
                st.quat_slot = None
        if msg == CAN_GYR:
            p.gyr = part
        elif msg == CAN_ACC:
            p.acc = part
        elif msg == CAN_TIME:
            p.time = part
        else:
            p.mag = part
        p.t_host_s = t_host_s
        if p.whole:
            self._emit_upto(imu, st, seq, out)
        return out

    # -- internals -----------------------------------------------------------------------------------
    def _new_seq(self, imu: int, st: _ImuState, out: list[BoardEvent]) -> None:
        """A frame of a new ``seq``: earlier ready samples get no more parts; emit the newest one."""
        last_ready = None
        for p in st.pend.values():
            if p.ready:
                last_ready = p.seq
        if last_ready is not None:
            self._emit_upto(imu, st, last_ready, out)
        if len(st.pend) >= MAX_PENDING:
            oldest = next(iter(st.pend))
            del st.pend[oldest]
            self._ic(imu).incomplete += 1

    def _ic(self, imu: int) -> P.ImuCounters:
        ic = self.counters.imu.get(imu)
        if ic is None:
            ic = self.counters.imu[imu] = P.ImuCounters()
        return ic

    def _emit_upto(self, imu: int, st: _ImuState, seq: int, out: list[BoardEvent]) -> None:
        """Emit pending samples up to ``seq`` in arrival order; incomplete ones before it are dropped."""
        ic = self._ic(imu)
        while st.pend:
            s, p = next(iter(st.pend.items()))
            del st.pend[s]
            st.done = s
            if p.ready:
                ev = self._sample(imu, st, p, ic)
                if ev is not None:
                    out.append(ev)
            else:
                ic.incomplete += 1
            if s == seq:
                return

    def _sample(self, imu: int, st: _ImuState, p: _Pending, ic: P.ImuCounters) -> ImuSample | None:
        if not self._seq.check(imu, p.seq, ic):
            return None
        t_raw, calib, flags_raw = p.time
        flags = flags_raw
        if p.mag is None:
            flags &= ~_MAG_NEW
        if p.quat is None:
            flags &= ~_QUAT_VALID
        P.count_flags(ic, flags)
        if p.quat is not None:
            ic.full += 1
        mag = st.mag_held
        temp = st.temp_held
        raw = RawCounts(p.acc, mag if mag is not None else (0, 0, 0), p.gyr,
                        temp if temp is not None else 0, calib, st.sys_held, flags_raw, p.quat)
        return P.sample_from_raw(imu, p.seq, self._unwrap.unwrap(t_raw), raw, self.unit_sel(imu),
                                 p.t_host_s, self.boot_id, flags=flags,
                                 temp_c=math.nan if temp is None else None,
                                 mag_ut=_NAN3 if mag is None else None)

    def _status(self, imu: int, data: bytes, t_host_s: float | None, out: list[BoardEvent]) -> None:
        sys_status, sys_err, st_result, opr_mode, i2c_err, boot_id = STATUS.unpack(data)
        if self.boot_id is not None and boot_id != self.boot_id:
            self.counters.board_resets += 1
            log.warning("board reset (CAN): boot_id %d -> %d", self.boot_id, boot_id)
            self._seq.clear()
            self._unwrap.rebase()
            self._status_round.clear()
            for s in self._imus.values():
                s.done = None
        self.boot_id = boot_id
        st = self._imus.get(imu)
        if st is None:
            st = self._imus[imu] = _ImuState()
        st.sys_held = ((sys_err & 0x0F) << 4) | (sys_status & 0x0F)
        if imu in self._status_round:
            self._emit_status(t_host_s, out)
        self._status_round[imu] = (opr_mode, st_result, sys_status, sys_err, i2c_err)
        if len(self._status_round) >= len(self._imus):
            self._emit_status(t_host_s, out)

    def _emit_status(self, t_host_s: float | None, out: list[BoardEvent]) -> None:
        for k, (opr_mode, st_result, sys_status, sys_err, i2c_err) in self._status_round.items():
            self._status_held[k] = ImuConfigStatus(
                opr_mode=opr_mode, unit_sel=self.unit_sel(k), acc_config=0, gyr_config0=0, mag_config=0,
                st_result=st_result, sys_status=sys_status, sys_err=sys_err, i2c_err_count=i2c_err,
                frames_dropped=0, rate_hz=0)
        self._status_round.clear()
        n = max(self._status_held) + 1
        blank = ImuConfigStatus(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        imus = tuple(self._status_held.get(k, blank) for k in range(n))
        st = BoardStatus(self._status_seq, self._unwrap.last, 0, self.boot_id or 0, imus, t_host_s)
        self._status_seq = (self._status_seq + 1) & 0xFFFF
        self.counters.status_frames += 1
        self.last_status = st
        out.append(st)
