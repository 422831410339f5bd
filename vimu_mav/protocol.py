"""The TM4C board link, protocol version 1 (``docs/protocol.md``): framing, layouts, encoder, decoder.

    wire frame = COBS(body ‖ crc16(body)) ‖ 0x00

The decoder is a streaming state machine: :meth:`StreamDecoder.feed` takes byte chunks of any size, splits
on 0x00, COBS-decodes, checks CRC-16/CCITT-FALSE, parses, and counts every kind of damage. A damaged frame
costs only itself: decoding resumes at the next delimiter. No I/O happens here.
"""
from __future__ import annotations

import binascii
import logging
import math
import struct
from dataclasses import dataclass, field, fields

from .samples import (BoardEvent, BoardLog, BoardStatus, ImuConfigStatus, ImuSample, RawCounts,
                      SampleFlags)

log = logging.getLogger(__name__)

PROTOCOL_VERSION = 1

MSG_IMU_RAW = 0x01
MSG_IMU_FULL = 0x02
MSG_STATUS = 0x10
MSG_CMD = 0x20
MSG_ACK = 0x21
MSG_LOG = 0x7F
SRC_BOARD = 0xFF
MAX_IMUS = 8

HEADER = struct.Struct("<BBHI")
IMU_RAW = struct.Struct("<BBHI3h3h3hbBBB")          # 30 bytes
IMU_FULL = struct.Struct("<BBHI3h3h3hbBBB4h")       # 38 bytes
STATUS_HEAD = struct.Struct("<BBHIHHB")             # 13 bytes
STATUS_IMU = struct.Struct("<BBBBBBBBHHH")          # 14 bytes per IMU
assert IMU_RAW.size == 30 and IMU_FULL.size == 38 and STATUS_HEAD.size == 13 and STATUS_IMU.size == 14

#: Largest body we ever accept (STATUS with 8 IMUs is 125 bytes; LOG text is bounded by this too).
MAX_BODY = 256
#: Largest COBS-encoded frame (body + CRC + overhead) before a missing delimiter is declared.
MAX_WIRE = MAX_BODY + 2 + MAX_BODY // 254 + 2

# Scaling (BNO055 datasheet §3.6.4 and protocol.md). unit_sel bit 0: accel in mg; bit 1: gyro in rad/s.
ACC_LSB_PER_MPS2 = 100.0
ACC_LSB_PER_MG = 1.0
MAG_LSB_PER_UT = 16.0
GYR_LSB_PER_DPS = 16.0
GYR_LSB_PER_RADS = 900.0
QUAT_LSB = float(1 << 14)
G0 = 9.80665
UNIT_ACC_MG = 0x01
UNIT_GYR_RADS = 0x02


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0); check value 0x29B1."""
    return binascii.crc_hqx(data, 0xFFFF)


def cobs_encode(data: bytes) -> bytes:
    """Consistent-overhead byte stuffing (Cheshire & Baker 1999): the result holds no 0x00.

    Blocks of up to 254 non-zero bytes, each led by its length + 1; a block of 254 (code 0xFF) carries
    no implied zero.
    """
    out = bytearray()
    n = len(data)
    i = 0
    while True:
        j = data.find(0, i, i + 254)
        if j >= 0:                       # block closed by a zero (an empty block follows a final zero)
            out.append(j - i + 1)
            out += data[i:j]
            i = j + 1
            continue
        end = min(i + 254, n)
        out.append(end - i + 1)          # 0xFF for a full block
        out += data[i:end]
        i = end
        if i >= n:
            return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Inverse of :func:`cobs_encode`; raises :class:`ValueError` on a malformed input."""
    out = bytearray()
    n = len(data)
    i = 0
    while i < n:
        code = data[i]
        if code == 0:
            raise ValueError("zero byte inside a COBS frame")
        end = i + code
        if end > n:
            raise ValueError("COBS block runs past the end of the frame")
        block = data[i + 1:end]
        if 0 in block:
            raise ValueError("zero byte inside a COBS block")
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def _unstuff(wire: bytes | bytearray) -> bytearray:
    """:func:`cobs_decode` of a segment already split on 0x00 (so it holds none): the decoder's hot path.

    Every block code but the first becomes the zero it stands for, in place; a frame with a 254-byte
    block (code 0xFF, no implied zero: bodies of 254 bytes and more) takes the general path.
    """
    n = len(wire)
    i = wire[0]
    if i == 0xFF:
        return bytearray(cobs_decode(bytes(wire)))
    out = bytearray(wire)
    while i < n:
        c = out[i]
        if c == 0xFF:
            return bytearray(cobs_decode(bytes(wire)))
        out[i] = 0
        i += c
    if i != n:
        raise ValueError("COBS block runs past the end of the frame")
    del out[0]
    return out


def frame(body: bytes) -> bytes:
    """Wrap one body for the wire: COBS(body ‖ crc16 little-endian) ‖ 0x00."""
    return cobs_encode(body + struct.pack("<H", crc16(body))) + b"\x00"


# --------------------------------------------------------------------------------------------- encoder

def encode_imu(src: int, seq: int, t_us: int, raw: RawCounts) -> bytes:
    """Body of an IMU_RAW (``raw.quat`` None) or IMU_FULL frame from register counts."""
    head = (src & 0xFF, seq & 0xFFFF, t_us & 0xFFFFFFFF)
    common = (*raw.acc, *raw.mag, *raw.gyr, raw.temp, raw.calib_stat & 0xFF, raw.sys & 0xFF,
              raw.flags & 0xFF)
    if raw.quat is None:
        return IMU_RAW.pack(MSG_IMU_RAW, *head, *common)
    return IMU_FULL.pack(MSG_IMU_FULL, *head, *common, *raw.quat)


def encode_status(seq: int, t_us: int, fw_version: int, boot_id: int,
                  imus: list[ImuConfigStatus] | tuple[ImuConfigStatus, ...]) -> bytes:
    """Body of a STATUS frame (src 0xFF)."""
    body = STATUS_HEAD.pack(MSG_STATUS, SRC_BOARD, seq & 0xFFFF, t_us & 0xFFFFFFFF,
                            fw_version & 0xFFFF, boot_id & 0xFFFF, len(imus))
    for s in imus:
        body += STATUS_IMU.pack(s.opr_mode, s.unit_sel, s.acc_config, s.gyr_config0, s.mag_config,
                                s.st_result, s.sys_status, s.sys_err, s.i2c_err_count & 0xFFFF,
                                s.frames_dropped & 0xFFFF, s.rate_hz & 0xFFFF)
    return body


def encode_log(seq: int, t_us: int, text: str) -> bytes:
    """Body of a LOG frame (src 0xFF); the text is truncated to fit :data:`MAX_BODY`."""
    data = text.encode("utf-8")[:MAX_BODY - HEADER.size]
    return HEADER.pack(MSG_LOG, SRC_BOARD, seq & 0xFFFF, t_us & 0xFFFFFFFF) + data


# --------------------------------------------------------------------------------------------- scaling

def acc_scale(unit_sel: int) -> float:
    """m/s² per LSB for the accelerometer under ``unit_sel``."""
    return G0 / 1000.0 if unit_sel & UNIT_ACC_MG else 1.0 / ACC_LSB_PER_MPS2


def gyr_scale(unit_sel: int) -> float:
    """rad/s per LSB for the gyroscope under ``unit_sel``."""
    return 1.0 / GYR_LSB_PER_RADS if unit_sel & UNIT_GYR_RADS else math.radians(1.0) / GYR_LSB_PER_DPS


MAG_SCALE = 1.0 / MAG_LSB_PER_UT  # µT per LSB (fixed)
#: (acc m/s² per LSB, gyr rad/s per LSB) for every UNIT_SEL value (only bits 0 and 1 matter)
_SCALES = tuple((acc_scale(u), gyr_scale(u)) for u in range(256))


# --------------------------------------------------------------------------------------------- decoder

@dataclass
class ImuCounters:
    """Per-IMU link statistics (``src`` 0..7)."""

    frames: int = 0
    lost: int = 0            # frames missing according to seq gaps (sum of d - 1)
    gaps: int = 0            # number of gap events (d > 1)
    duplicates: int = 0      # d == 0
    reorders: int = 0        # d > 32768 without a board reset
    i2c_errors: int = 0      # samples flagged I2C_ERROR
    stale: int = 0           # samples flagged STALE
    overruns: int = 0        # samples flagged OVERRUN
    saturated: int = 0       # samples flagged SATURATED
    full: int = 0            # IMU_FULL frames (with quaternion)
    incomplete: int = 0      # CAN only: samples dropped because GYR, ACC or TIME never arrived

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class LinkCounters:
    """Statistics of one board link. Every byte that arrives is accounted for."""

    bytes: int = 0
    frames_ok: int = 0
    crc_errors: int = 0
    cobs_errors: int = 0
    bad_length: int = 0      # length does not fit the type (includes frames too short for a header)
    bad_type: int = 0        # unknown msg_type, or a src out of range
    oversize: int = 0        # no delimiter within MAX_WIRE bytes: garbage discarded
    empty: int = 0           # consecutive delimiters (harmless, counted for completeness)
    board_resets: int = 0    # boot_id changed
    status_frames: int = 0
    log_frames: int = 0
    ack_frames: int = 0
    imu: dict[int, ImuCounters] = field(default_factory=dict)

    @property
    def errors(self) -> int:
        return self.crc_errors + self.cobs_errors + self.bad_length + self.bad_type + self.oversize

    def as_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "imu"}
        d["errors"] = self.errors
        d["imu"] = {str(k): v.as_dict() for k, v in sorted(self.imu.items())}
        return d


class TimeUnwrapper:
    """Board ``t_us`` (u32, wraps every 2³² µs ≈ 71.6 min) to a monotonic 64-bit count.

    A jump back by more than 2³¹ is a wrap (add 2³²); a straggler from before a wrap (a jump forward by
    more than 2³¹) is mapped into the previous epoch. After a board reset (:meth:`rebase`) the new time
    base continues 1 µs after the last time seen, so that the 64-bit time stays monotonic for the core.
    """

    __slots__ = ("_last_raw", "_base", "_last", "_rebase")

    def __init__(self) -> None:
        self._last_raw: int | None = None
        self._base = 0
        self._last = 0
        self._rebase = False

    def unwrap(self, raw: int) -> int:
        last_raw = self._last_raw
        if last_raw is None:
            if self._rebase:
                self._base = self._last + 1 - raw
                self._rebase = False
            self._last_raw = raw
            self._last = max(self._last, self._base + raw)
            return self._base + raw
        d = raw - last_raw
        if d < -(1 << 31):
            self._base += 1 << 32
            self._last_raw = raw
        elif d > (1 << 31):
            return self._base - (1 << 32) + raw   # straggler from before the wrap
        elif d >= 0:
            self._last_raw = raw
        t = self._base + raw
        if t > self._last:
            self._last = t
        return t

    def rebase(self) -> None:
        """Board reset: the next raw value continues 1 µs after the last unwrapped time."""
        if self._last_raw is not None:
            self._last_raw = None
            self._rebase = True

    @property
    def last(self) -> int:
        return self._last


class SequenceTracker:
    """Per-``src`` sequence bookkeeping (protocol.md host-side rules), shared by the serial and CAN decoders.

    d = (seq − last) mod 65536: 1 normal, d > 1 lost d − 1 frames, 0 duplicate, d > 32768 a late
    (reordered) frame, dropped. Three such backward frames in a row mean the counter restarted (a
    board reset whose STATUS has not arrived yet): the sequence is resynchronised.
    """

    __slots__ = ("_last", "_backwards")

    def __init__(self) -> None:
        self._last: dict[int, int] = {}
        self._backwards: dict[int, int] = {}

    def check(self, src: int, seq: int, ic: ImuCounters | None) -> bool:
        """Account ``seq`` of ``src`` in ``ic`` (if given); False means drop the frame."""
        last = self._last.get(src)
        if last is None:
            self._last[src] = seq
            return True
        d = (seq - last) & 0xFFFF
        if d == 1:                                   # the common case first
            self._last[src] = seq
            if self._backwards.get(src):
                self._backwards[src] = 0
            return True
        if d == 0:
            if ic is not None:
                ic.duplicates += 1
            return False
        if d > 32768:
            back = self._backwards.get(src, 0) + 1
            self._backwards[src] = back
            if back < 3:
                if ic is not None:
                    ic.reorders += 1
                return False
            log.info("src %d: sequence restarted at %d (was %d)", src, seq, last)
            self._backwards[src] = 0
            self._last[src] = seq
            return True
        self._backwards[src] = 0
        if ic is not None:
            ic.gaps += 1
            ic.lost += d - 1
        self._last[src] = seq
        return True

    def force(self, src: int, seq: int) -> None:
        """Accept ``seq`` as the latest of ``src`` unconditionally."""
        self._last[src] = seq
        self._backwards[src] = 0

    def clear(self) -> None:
        """Forget every sequence (board reset)."""
        self._last.clear()
        self._backwards.clear()


# int copies of the flag bits: ``int & IntFlag`` costs microseconds on the hot path
_F_QUAT_VALID = int(SampleFlags.QUAT_VALID)
_F_I2C_ERROR = int(SampleFlags.I2C_ERROR)
_F_STALE = int(SampleFlags.STALE)
_F_OVERRUN = int(SampleFlags.OVERRUN)
_F_SATURATED = int(SampleFlags.SATURATED)
_F_COUNTED = _F_I2C_ERROR | _F_STALE | _F_OVERRUN | _F_SATURATED


def count_flags(ic: ImuCounters, flags: int) -> None:
    """Per-IMU flag counters of one accepted sample."""
    ic.frames += 1
    if flags & _F_COUNTED:
        if flags & _F_I2C_ERROR:
            ic.i2c_errors += 1
        if flags & _F_STALE:
            ic.stale += 1
        if flags & _F_OVERRUN:
            ic.overruns += 1
        if flags & _F_SATURATED:
            ic.saturated += 1


def sample_from_raw(imu: int, seq: int, t_us: int, raw: RawCounts, unit_sel: int,
                    t_host_s: float | None, boot_id: int | None, flags: int | None = None,
                    temp_c: float | None = None, mag_ut: tuple[float, float, float] | None = None
                    ) -> ImuSample:
    """Scale register counts to an :class:`ImuSample` (SI, sensor axes) under ``unit_sel``.

    ``flags`` / ``temp_c`` / ``mag_ut`` override the values derived from ``raw`` (the CAN decoder uses
    them for fields CAN does not carry); the serial decoder leaves them None.
    """
    sa, sg = _SCALES[unit_sel & 0xFF]
    a, g, m = raw.acc, raw.gyr, raw.mag
    if flags is None:
        flags = raw.flags
    q_raw = raw.quat
    quat = None
    if q_raw is not None and flags & _F_QUAT_VALID:
        quat = (q_raw[0] / QUAT_LSB, q_raw[1] / QUAT_LSB, q_raw[2] / QUAT_LSB, q_raw[3] / QUAT_LSB)
    if mag_ut is None:
        mag_ut = (m[0] * MAG_SCALE, m[1] * MAG_SCALE, m[2] * MAG_SCALE)
    sys = raw.sys
    return ImuSample(
        imu=imu, seq=seq, t_us=t_us,
        acc_mps2=(a[0] * sa, a[1] * sa, a[2] * sa),
        gyr_rads=(g[0] * sg, g[1] * sg, g[2] * sg),
        mag_ut=mag_ut,
        temp_c=float(raw.temp) if temp_c is None else temp_c,
        calib_stat=raw.calib_stat, sys_status=sys & 0x0F, sys_err=sys >> 4,
        flags=flags, raw=raw, unit_sel=unit_sel, quat=quat, t_host_s=t_host_s, boot_id=boot_id)


class StreamDecoder:
    """Streaming decoder of the board link with per-link and per-IMU counters.

    ``feed(chunk, t_host_s)`` returns the events completed by that chunk, in wire order. ``t_host_s`` is
    the receive time of the chunk (host monotonic seconds); it is attached to the events unchanged, so a
    clock mapper in the I/O shell can turn board time into host time. Events and counters do not depend
    on how the byte stream is cut into chunks.
    """

    def __init__(self) -> None:
        self.counters = LinkCounters()
        self._buf = bytearray()
        self._seq = SequenceTracker()
        self._unwrap = TimeUnwrapper()
        self._unit_sel: dict[int, int] = {}
        self.boot_id: int | None = None
        self.last_status: BoardStatus | None = None
        self._discarding = False

    # -- public API --------------------------------------------------------------------------------
    def feed(self, data: bytes, t_host_s: float | None = None) -> list[BoardEvent]:
        """Consume ``data`` (any length) and return the events it completed."""
        self.counters.bytes += len(data)
        out: list[BoardEvent] = []
        if self._discarding:
            # inside an oversize run (already counted): skip to its delimiter
            z = data.find(0)
            if z < 0:
                return out
            self._discarding = False
            data = data[z + 1:]
        buf = self._buf
        if data.find(0) < 0:                    # no delimiter: only buffer (byte-at-a-time path)
            buf += data
        else:
            if buf:
                buf += data
                parts = buf.split(b"\x00")
            else:
                parts = data.split(b"\x00")
            buf = self._buf = bytearray(parts.pop())
            c = self.counters
            frame = self._frame
            for wire in parts:
                n = len(wire)
                if n == 0:
                    c.empty += 1
                elif n > MAX_WIRE:
                    c.oversize += 1             # longer than any valid frame: garbage
                else:
                    ev = frame(wire, t_host_s)
                    if ev is not None:
                        out.append(ev)
        if len(buf) > MAX_WIRE:
            # no delimiter for longer than any valid frame: drop it, resync on the next 0x00
            self.counters.oversize += 1
            buf.clear()
            self._discarding = True
        return out

    def interrupt(self) -> None:
        """The byte stream broke (port closed and reopened): end the partial frame here.

        The bytes buffered so far are decoded as if a delimiter had arrived, so a truncated frame is
        counted like any other damaged frame and cannot merge with the bytes of the new stream.
        """
        if self._discarding:
            self._discarding = False
        elif self._buf:
            self.counters.bytes -= 1            # the delimiter is not a received byte
            self.feed(b"\x00")

    def unit_sel(self, imu: int) -> int:
        """Scaling announced for ``imu`` by the latest STATUS (power-on default 0 until then)."""
        return self._unit_sel.get(imu, 0)

    def imu_counters(self, imu: int) -> ImuCounters:
        c = self.counters.imu.get(imu)
        if c is None:
            c = self.counters.imu[imu] = ImuCounters()
        return c

    # -- internals -----------------------------------------------------------------------------------
    def _frame(self, wire: bytes | bytearray, t_host_s: float | None) -> BoardEvent | None:
        c = self.counters
        try:
            dec = _unstuff(wire)
        except ValueError:
            c.cobs_errors += 1
            return None
        n = len(dec) - 2                        # body length
        if n < HEADER.size:
            c.bad_length += 1
            return None
        if crc16(dec[:n]) != (dec[n] | (dec[n + 1] << 8)):
            c.crc_errors += 1
            return None
        mtype = dec[0]
        if mtype == MSG_IMU_RAW or mtype == MSG_IMU_FULL:
            if n != (IMU_RAW.size if mtype == MSG_IMU_RAW else IMU_FULL.size):
                c.bad_length += 1
                return None
            if dec[1] >= MAX_IMUS:
                c.bad_type += 1
                return None
            c.frames_ok += 1
            return self._imu(dec, mtype, t_host_s)
        body = bytes(dec[:n])
        if mtype == MSG_STATUS:
            if n < STATUS_HEAD.size or (n - STATUS_HEAD.size) != body[12] * STATUS_IMU.size \
                    or body[12] > MAX_IMUS:
                c.bad_length += 1
                return None
            c.frames_ok += 1
            return self._status(body, t_host_s)
        if mtype == MSG_LOG:
            c.frames_ok += 1
            c.log_frames += 1
            _, _, seq, t = HEADER.unpack_from(body)
            if not self._seq.check(SRC_BOARD, seq, None):
                return None
            text = body[HEADER.size:].decode("utf-8", errors="replace")
            log.debug("board log: %s", text)
            return BoardLog(seq, self._unwrap.unwrap(t), text, t_host_s)
        if mtype == MSG_ACK:
            c.frames_ok += 1
            c.ack_frames += 1
            return None
        c.bad_type += 1
        return None

    def _imu(self, dec: bytearray, mtype: int, t_host_s: float | None) -> ImuSample | None:
        """``dec``: the decoded body followed by its CRC (checked)."""
        if mtype == MSG_IMU_RAW:
            v = IMU_RAW.unpack_from(dec)
            q_raw = None
        else:
            v = IMU_FULL.unpack_from(dec)
            q_raw = v[17:21]
        src, seq = v[1], v[2]
        c = self.counters.imu.get(src)
        if c is None:
            c = self.imu_counters(src)
        if not self._seq.check(src, seq, c):
            return None
        flags = v[16]
        count_flags(c, flags)
        if q_raw is not None:
            c.full += 1
        unit_sel = self._unit_sel.get(src, 0)
        raw = RawCounts(v[4:7], v[7:10], v[10:13], v[13], v[14], v[15], flags, q_raw)
        # sample_from_raw, inlined for the serial hot path (positional, no overrides)
        sa, sg = _SCALES[unit_sel & 0xFF]
        quat = None
        if q_raw is not None and flags & _F_QUAT_VALID:
            quat = (q_raw[0] / QUAT_LSB, q_raw[1] / QUAT_LSB, q_raw[2] / QUAT_LSB, q_raw[3] / QUAT_LSB)
        sys = v[15]
        return ImuSample(src, seq, self._unwrap.unwrap(v[3]),
                         (v[4] * sa, v[5] * sa, v[6] * sa),                       # acc_mps2
                         (v[10] * sg, v[11] * sg, v[12] * sg),                    # gyr_rads
                         (v[7] * MAG_SCALE, v[8] * MAG_SCALE, v[9] * MAG_SCALE),  # mag_ut
                         float(v[13]), v[14], sys & 0x0F, sys >> 4, flags, raw, unit_sel, quat, t_host_s,
                         self.boot_id)

    def _status(self, body: bytes, t_host_s: float | None) -> BoardStatus | None:
        c = self.counters
        _, _, seq, t_raw, fw, boot_id, n_imu = STATUS_HEAD.unpack_from(body)
        if self.boot_id is not None and boot_id != self.boot_id:
            c.board_resets += 1
            log.warning("board reset: boot_id %d -> %d", self.boot_id, boot_id)
            self._seq.clear()
            self._unwrap.rebase()
        elif not self._seq.check(SRC_BOARD, seq, None):
            return None
        self._seq.force(SRC_BOARD, seq)
        self.boot_id = boot_id
        c.status_frames += 1
        imus = tuple(ImuConfigStatus(*STATUS_IMU.unpack_from(body, STATUS_HEAD.size + k * STATUS_IMU.size))
                     for k in range(n_imu))
        for k, s in enumerate(imus):
            self._unit_sel[k] = s.unit_sel
        st = BoardStatus(seq, self._unwrap.unwrap(t_raw), fw, boot_id, imus, t_host_s)
        self.last_status = st
        return st


def decode_all(data: bytes) -> tuple[list[BoardEvent], LinkCounters]:
    """Decode a whole byte string (a capture) at once; convenience for tests and tools."""
    d = StreamDecoder()
    ev = d.feed(data)
    return ev, d.counters
