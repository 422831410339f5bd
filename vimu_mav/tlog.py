"""tlog recording and reading (``docs/tlog.md``).

Format: the QGroundControl / MAVProxy telemetry log, ``[u64 big-endian µs timestamp][one MAVLink packet]``
repeated. :class:`TlogWriter` appends packets, flushes at a fixed interval (a crash leaves a readable file
up to the last flush; an optional fsync interval bounds what a power loss can take), and rotates by size or
by timestamp span. It also records every board frame the service used, losslessly, as the frame *bodies*
of the board protocol (``vimu_mav.protocol``) packed into standard TUNNEL messages with the experimental
payload type :data:`TUNNEL_PAYLOAD_BOARD` (no dialect needed).

:class:`TlogReader` yields ``(timestamp_us, message)`` and survives truncation and corruption (it resyncs on
the next valid packet). :func:`board_bodies` / :func:`board_wire` extract the recorded bodies for
``protocol.StreamDecoder``. :func:`read_autopilot_tlog` reads third-party autopilot tlogs as IMU samples
(RAW_IMU / SCALED_IMU / SCALED_IMU2 / SCALED_IMU3 / HIGHRES_IMU, body FRD, SI) and reference ATTITUDE.
"""
from __future__ import annotations

import logging
import math
import mmap
import os
import struct
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from . import protocol  # noqa: E402
from .samples import BoardEvent, BoardLog, BoardStatus, BodyImuSample, ImuSample, Vec3  # noqa: E402

logger = logging.getLogger(__name__)

M = mavlink2
TS = struct.Struct(">Q")
#: TUNNEL.payload_type of recorded board bodies: ≥ 32768 is the MAVLink "local experiment" range.
TUNNEL_PAYLOAD_BOARD = 0xB055
#: TUNNEL.payload_type of the resume state a session started from (resume.py), at the head of its tlog
TUNNEL_PAYLOAD_RESUME = 0xB056
TUNNEL_PAYLOAD_MAX = 128
#: Largest body a record can carry (1 length byte + body ≤ 128). LOG bodies beyond it are truncated.
MAX_RECORD_BODY = TUNNEL_PAYLOAD_MAX - 1
G0 = 9.80665
_V1, _V2 = 0xFE, 0xFD


def _now_us() -> int:
    return time.time_ns() // 1000


def encode_event_body(ev: BoardEvent) -> bytes:
    """The exact protocol body of a decoded board event (lossless: every body field is in the event)."""
    if isinstance(ev, ImuSample):
        return protocol.encode_imu(ev.imu, ev.seq, ev.t_us & 0xFFFFFFFF, ev.raw)
    if isinstance(ev, BoardStatus):
        return protocol.encode_status(ev.seq, ev.t_us & 0xFFFFFFFF, ev.fw_version, ev.boot_id, ev.imus)
    if isinstance(ev, BoardLog):
        return protocol.encode_log(ev.seq, ev.t_us & 0xFFFFFFFF, ev.text)
    raise TypeError(f"not a board event: {type(ev).__name__}")


def pack_records(bodies: Iterable[bytes]) -> bytes:
    """TUNNEL payload: ``[len u8][body]`` records (bodies longer than MAX_RECORD_BODY are truncated)."""
    out = bytearray()
    for b in bodies:
        b = b[:MAX_RECORD_BODY]
        out.append(len(b))
        out += b
    return bytes(out)


def unpack_records(payload: bytes) -> list[bytes]:
    """Inverse of :func:`pack_records`; a record running past the end is dropped."""
    out = []
    i = 0
    n = len(payload)
    while i < n:
        k = payload[i]
        if k == 0 or i + 1 + k > n:
            break
        out.append(bytes(payload[i + 1:i + 1 + k]))
        i += 1 + k
    return out


# --------------------------------------------------------------------------------------------- writer

class TlogWriter:
    """Append-only tlog sink with periodic flush, optional fsync, and rotation.

    ``path``: the first file; rotated files insert ``.1``, ``.2`` … before the suffix (``run.tlog`` →
    ``run.1.tlog``). ``rotate_bytes`` / ``rotate_s``: start a new file when the current one reaches that
    size or spans that much timestamp time (the prefix timestamps, so a replay rotates identically).
    ``flush_interval_s``: buffered data reaches the OS at least this often (wall-clock, I/O only);
    ``fsync_interval_s``: and the disk this often (None: never fsync except at close).
    ``sysid`` / ``compid`` / ``seq_start``: header of the TUNNEL packets carrying board bodies (never sent
    on a link; a separate component id keeps their sequence apart from the component's).
    ``clock_us``: timestamp source when :meth:`write` gets none (default: Unix time in µs).
    """

    def __init__(self, path: str | os.PathLike[str], *, rotate_bytes: int | None = None,
                 rotate_s: float | None = None, flush_interval_s: float = 0.5,
                 fsync_interval_s: float | None = 5.0, sysid: int = 1, compid: int = M.MAV_COMP_ID_USER1,
                 seq_start: int = 0, clock_us: Callable[[], int] = _now_us) -> None:
        self.base = Path(path)
        self.rotate_bytes = rotate_bytes
        self.rotate_us = int(rotate_s * 1e6) if rotate_s else None
        self.flush_interval_s = flush_interval_s
        self.fsync_interval_s = fsync_interval_s
        self.clock_us = clock_us
        self._mav = M.MAVLink(None, sysid, compid)
        self._mav.seq = seq_start & 0xFF
        self._records: list[bytes] = []
        self._records_len = 0
        self._records_t: int | None = None
        self.paths: list[Path] = []
        self.packets = 0
        self.bodies = 0
        self._f: BinaryIO | None = None
        self._size = 0
        self._t_first: int | None = None
        self._last_flush = time.monotonic()
        self._last_fsync = self._last_flush
        self._open(self.base)

    def _path_for(self, k: int) -> Path:
        return self.base if k == 0 else self.base.with_name(f"{self.base.stem}.{k}{self.base.suffix}")

    def _open(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(path, "wb")
        self.paths.append(path)
        self._size = 0
        self._t_first = None
        logger.info("tlog %s", path)

    def _rotate(self) -> None:
        self._close_file()
        self._open(self._path_for(len(self.paths)))

    def _close_file(self) -> None:
        if self._f is not None:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()
            self._f = None

    @property
    def path(self) -> Path:
        """The file being written."""
        return self.paths[-1]

    # -- writing ------------------------------------------------------------------------------------------
    def write(self, packet: bytes | bytearray | Any, t_us: int | None = None) -> None:
        """Append one MAVLink packet (bytes, or a packed message) with timestamp ``t_us`` (µs)."""
        self._flush_records()
        self._write(packet, t_us)

    def _write(self, packet: Any, t_us: int | None) -> None:
        if self._f is None:
            raise ValueError("tlog writer is closed")
        buf = packet if isinstance(packet, (bytes, bytearray, memoryview)) else packet.get_msgbuf()
        t = self.clock_us() if t_us is None else int(t_us)
        if self._size and ((self.rotate_bytes and self._size + 8 + len(buf) > self.rotate_bytes)
                           or (self.rotate_us and self._t_first is not None and t - self._t_first >= self.rotate_us)):
            self._rotate()
        assert self._f is not None
        self._f.write(TS.pack(t & 0xFFFFFFFFFFFFFFFF))
        self._f.write(buf)
        self._size += 8 + len(buf)
        if self._t_first is None:
            self._t_first = t
        self.packets += 1
        self._maybe_flush()

    def write_board_body(self, body: bytes, t_us: int | None = None) -> None:
        """Record one board-protocol body; bodies with the same ``t_us`` share TUNNEL packets."""
        t = self.clock_us() if t_us is None else int(t_us)
        rec = min(len(body), MAX_RECORD_BODY) + 1
        if self._records and (t != self._records_t or self._records_len + rec > TUNNEL_PAYLOAD_MAX):
            self._flush_records()
        self._records.append(body)
        self._records_len += rec
        self._records_t = t
        self.bodies += 1

    def write_board_event(self, ev: BoardEvent, t_us: int | None = None) -> None:
        """Record a decoded board event as its exact body (:func:`encode_event_body`)."""
        self.write_board_body(encode_event_body(ev), t_us)

    def _flush_records(self) -> None:
        if not self._records:
            return
        msg = tunnel_message(TUNNEL_PAYLOAD_BOARD, pack_records(self._records))
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) & 0xFF
        t = self._records_t
        self._records = []
        self._records_len = 0
        self._records_t = None
        self._write(buf, t)

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval_s:
            self.flush(fsync=self.fsync_interval_s is not None and now - self._last_fsync >= self.fsync_interval_s)

    def flush(self, fsync: bool = False) -> None:
        """Push pending board records and buffered bytes to the OS (and to disk with ``fsync``)."""
        self._flush_records()
        if self._f is None:
            return
        self._f.flush()
        now = time.monotonic()
        self._last_flush = now
        if fsync:
            os.fsync(self._f.fileno())
            self._last_fsync = now

    def close(self) -> None:
        """Flush, fsync and close; idempotent."""
        if self._f is None:
            return
        self._flush_records()
        self._close_file()

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------- reader

@dataclass
class ReaderCounters:
    packets: int = 0
    bad: int = 0              # resync events (CRC, bad length, garbage between records)
    skipped_bytes: int = 0    # bytes jumped over while resyncing
    unknown: int = 0          # well-formed packets of a message id the dialect does not know
    truncated_tail: int = 0   # bytes of an incomplete last record


def _packet_len(data: bytes | memoryview, i: int) -> int:
    """Length of the MAVLink packet starting at ``data[i]`` (0 if not a start byte)."""
    magic = data[i]
    if magic == _V2:
        if i + 3 > len(data):
            return -1
        return 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
    if magic == _V1:
        if i + 2 > len(data):
            return -1
        return 8 + data[i + 1]
    return 0


class TlogReader:
    """Iterate ``(timestamp_us, message)`` over one tlog or several (rotated parts, in order).

    Each record is parsed at its expected place; a record that fails (no start byte, CRC, length) is
    counted in :attr:`counters` and the reader scans forward byte by byte for the next place where a
    plausible timestamp (within ``max_jump_s`` of the last good one) precedes a packet that decodes. An
    incomplete record at the end (a crash while writing) ends the iteration quietly.
    """

    def __init__(self, paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]], *,
                 max_jump_s: float = 86400.0) -> None:
        if isinstance(paths, (str, os.PathLike)):
            paths = [paths]
        self.paths = [Path(p) for p in paths]
        self.max_jump_us = int(max_jump_s * 1e6)
        self.counters = ReaderCounters()

    def __iter__(self) -> Iterator[tuple[int, Any]]:
        for p in self.paths:
            with open(p, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                if size == 0:
                    continue
                with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
                    yield from self._read(data)

    def _decode(self, mav: Any, data: Any, i: int) -> tuple[Any, int]:
        """(message or None, packet length) for a packet at data[i]; -1 length: header cut by the end."""
        n = _packet_len(data, i)
        if n <= 0 or i + n > len(data):
            return None, n
        try:
            return mav.decode(bytearray(data[i:i + n])), n
        except Exception:    # pymavlink raises MAVError and struct errors on damage
            return None, n

    def _read(self, data: Any) -> Iterator[tuple[int, Any]]:
        mav = M.MAVLink(None)
        c = self.counters
        n = len(data)
        i = 0
        last_ts: int | None = None
        while i + 8 < n:
            ts = TS.unpack_from(data, i)[0]
            msg, plen = self._decode(mav, data, i + 8)
            # at the expected place a CRC-checked packet is accepted whatever its timestamp (a clock
            # stepped by NTP is still a good record); an unknown id has no CRC to check, so it needs a
            # plausible timestamp too
            if msg is not None and (not isinstance(msg, M.MAVLink_unknown) or self._unknown_ok(data, i + 8 + plen, ts, last_ts)):
                i += 8 + plen
                last_ts = ts
                if isinstance(msg, M.MAVLink_unknown):
                    c.unknown += 1
                    continue
                c.packets += 1
                yield ts, msg
                continue
            if plen < 0 or (plen > 0 and i + 8 + plen > n):
                c.truncated_tail += n - i
                return
            c.bad += 1
            j = self._resync(mav, data, i + 1, last_ts)
            c.skipped_bytes += j - i
            i = j
        if i < n:
            c.truncated_tail += n - i

    def _resync(self, mav: Any, data: Any, j: int, last_ts: int | None) -> int:
        """The next offset ≥ j where a known, CRC-valid packet follows a plausible timestamp — or, after a
        clock step, an implausible one followed by a second good record."""
        n = len(data)
        while j + 8 < n:
            if data[j + 8] in (_V1, _V2):
                m2, l2 = self._decode(mav, data, j + 8)
                if m2 is not None and not isinstance(m2, M.MAVLink_unknown):
                    if self._plausible(TS.unpack_from(data, j)[0], last_ts):
                        return j
                    k = j + 8 + l2
                    if k == n:
                        return j
                    if k + 8 < n:
                        m3, _ = self._decode(mav, data, k + 8)
                        if m3 is not None and not isinstance(m3, M.MAVLink_unknown):
                            return j
            j += 1
        return n

    def _unknown_ok(self, data: Any, end: int, ts: int, last: int | None) -> bool:
        """An id outside the dialect has no CRC to check: plausible timestamp and a record boundary after."""
        return self._plausible(ts, last) and (end == len(data) or (end + 8 < len(data) and data[end + 8] in (_V1, _V2)))

    def _plausible(self, ts: int, last: int | None) -> bool:
        if last is None:
            return True
        return last - self.max_jump_us <= ts <= last + self.max_jump_us


def tunnel_message(payload_type: int, payload: bytes) -> Any:
    """A TUNNEL message (unpacked) carrying ``payload`` (at most 128 bytes), zero-padded."""
    if len(payload) > TUNNEL_PAYLOAD_MAX:
        raise ValueError(f"{len(payload)} bytes do not fit a TUNNEL payload ({TUNNEL_PAYLOAD_MAX})")
    return M.MAVLink_tunnel_message(0, 0, payload_type, len(payload),
                                    list(payload) + [0] * (TUNNEL_PAYLOAD_MAX - len(payload)))


def tunnel_payload(msg: Any) -> bytes:
    """The payload bytes of a TUNNEL message."""
    return bytes(msg.payload[:msg.payload_length])


def read_tlog(paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]]) -> Iterator[tuple[int, Any]]:
    """Shorthand for ``iter(TlogReader(paths))``."""
    return iter(TlogReader(paths))


def board_bodies(source: TlogReader | str | os.PathLike[str] | Iterable[str | os.PathLike[str]]
                 ) -> Iterator[tuple[int, bytes]]:
    """``(timestamp_us, body)`` of every recorded board body, in recording order."""
    reader = source if isinstance(source, TlogReader) else TlogReader(source)
    for ts, msg in reader:
        if msg.get_type() == "TUNNEL" and msg.payload_type == TUNNEL_PAYLOAD_BOARD:
            payload = bytes(msg.payload[:msg.payload_length])
            for body in unpack_records(payload):
                yield ts, body


def board_wire(source: TlogReader | str | os.PathLike[str] | Iterable[str | os.PathLike[str]]
               ) -> Iterator[tuple[float, bytes]]:
    """``(t_host_s, wire bytes)`` chunks for :meth:`protocol.StreamDecoder.feed`: the recorded bodies
    re-framed (COBS + CRC), one chunk per recording timestamp."""
    cur_t: int | None = None
    chunk = bytearray()
    for ts, body in board_bodies(source):
        if cur_t is not None and ts != cur_t and chunk:
            yield cur_t * 1e-6, bytes(chunk)
            chunk = bytearray()
        cur_t = ts
        chunk += protocol.frame(body)
    if chunk and cur_t is not None:
        yield cur_t * 1e-6, bytes(chunk)


# --------------------------------------------------------------------------------------------- autopilot tlogs

@dataclass(frozen=True, slots=True)
class ReferenceAttitude:
    """The autopilot's own ATTITUDE (for comparisons): body FRD → NED Euler angles, ZYX."""

    t_us: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rate_body_rads: Vec3


@dataclass
class AutopilotTlogStats:
    autopilot: tuple[int, int] | None = None
    autopilot_type: int | None = None
    samples: dict[int, int] = field(default_factory=dict)
    sources: dict[int, str] = field(default_factory=dict)
    zero_skipped: int = 0
    out_of_order: int = 0     # samples not after the previous one of the same IMU (dropped)
    reboots: int = 0
    attitudes: int = 0


class _BootClock:
    """Autopilot boot time (µs) to a monotonic time across reboots and clock steps: a jump back by more
    than ``reboot_us`` rebases the clock to continue 1 µs after the latest time seen (SITL logs step back
    by 1 s at times; a real reboot starts again near 0)."""

    def __init__(self, reboot_us: int = 500_000) -> None:
        self.offset = 0
        self.max_t: int | None = None
        self.reboot_us = reboot_us
        self.reboots = 0

    def __call__(self, raw_us: int) -> int:
        t = raw_us + self.offset
        if self.max_t is not None and t < self.max_t - self.reboot_us:
            self.offset = self.max_t + 1 - raw_us
            self.reboots += 1
            t = raw_us + self.offset
        if self.max_t is None or t > self.max_t:
            self.max_t = t
        return t


_IMU_INDEX = {"SCALED_IMU": 0, "SCALED_IMU2": 1, "SCALED_IMU3": 2}


def read_autopilot_tlog(source: TlogReader | str | os.PathLike[str] | Iterable[str | os.PathLike[str]], *,
                        autopilot: tuple[int, int] | None = None, skip_zero: bool = True,
                        stats: AutopilotTlogStats | None = None
                        ) -> Iterator[tuple[int, BodyImuSample | ReferenceAttitude]]:
    """``(timestamp_us, item)`` from a third-party autopilot tlog, item a :class:`BodyImuSample` (body FRD,
    SI: mG → m/s², mrad/s → rad/s, mgauss → µT; HIGHRES_IMU m/s², rad/s, gauss → µT) or a
    :class:`ReferenceAttitude`.

    IMU index: RAW_IMU.id / HIGHRES_IMU.id as sent (0-based), SCALED_IMU 0, SCALED_IMU2 1, SCALED_IMU3 2;
    the first message type seen for an index owns it (ArduPilot sends IMU1 as RAW_IMU, older logs also as
    SCALED_IMU). RAW_IMU of PX4 holds raw ADC counts and is skipped. Only the autopilot's messages count:
    ``autopilot`` (sysid, compid), else the first HEARTBEAT with a real MAV_AUTOPILOT that is not a GCS
    (component 1 until then). ``skip_zero`` drops all-zero samples (an unpopulated sensor slot). ``t_us``
    is autopilot boot time made monotonic across reboots and clock steps (strictly increasing per IMU:
    a sample not after the previous one of its IMU is dropped and counted).
    """
    reader = source if isinstance(source, TlogReader) else TlogReader(source)
    st = stats if stats is not None else AutopilotTlogStats()
    ap = autopilot
    st.autopilot = ap
    clock = _BootClock()
    last_t: dict[int, int] = {}
    for ts, msg in reader:
        mtype = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if mtype == "HEARTBEAT":
            if ap is None and msg.autopilot != M.MAV_AUTOPILOT_INVALID and msg.type != M.MAV_TYPE_GCS:
                ap = src
                st.autopilot = ap
                st.autopilot_type = msg.autopilot
            elif ap == src and st.autopilot_type is None:
                st.autopilot_type = msg.autopilot
            continue
        if ap is not None:
            if src != ap:
                continue
        elif src[1] != M.MAV_COMP_ID_AUTOPILOT1:
            continue
        if mtype == "ATTITUDE":
            st.attitudes += 1
            yield ts, ReferenceAttitude(clock(msg.time_boot_ms * 1000), msg.roll, msg.pitch, msg.yaw,
                                        (msg.rollspeed, msg.pitchspeed, msg.yawspeed))
            continue
        if mtype == "RAW_IMU":
            if st.autopilot_type == M.MAV_AUTOPILOT_PX4:
                continue
            imu, t_raw, scale = getattr(msg, "id", 0), msg.time_usec, "milli"
        elif mtype in _IMU_INDEX:
            imu, t_raw, scale = _IMU_INDEX[mtype], msg.time_boot_ms * 1000, "milli"
        elif mtype == "HIGHRES_IMU":
            imu, t_raw, scale = getattr(msg, "id", 0), msg.time_usec, "si"
        else:
            continue
        owner = st.sources.setdefault(imu, mtype)
        if owner != mtype:
            continue
        if scale == "milli":
            acc = (msg.xacc * G0 * 1e-3, msg.yacc * G0 * 1e-3, msg.zacc * G0 * 1e-3)
            gyr = (msg.xgyro * 1e-3, msg.ygyro * 1e-3, msg.zgyro * 1e-3)
            mag: Vec3 | None = (msg.xmag * 0.1, msg.ymag * 0.1, msg.zmag * 0.1)
        else:
            acc = (float(msg.xacc), float(msg.yacc), float(msg.zacc))
            gyr = (float(msg.xgyro), float(msg.ygyro), float(msg.zgyro))
            mag = (msg.xmag * 100.0, msg.ymag * 100.0, msg.zmag * 100.0) \
                if msg.fields_updated & 0x01C0 or msg.fields_updated == 0 else None
        if skip_zero and not any(acc) and not any(gyr):
            st.zero_skipped += 1
            continue
        if mag is not None and (not all(math.isfinite(x) for x in mag) or not any(mag)):
            mag = None
        t = clock(int(t_raw))
        st.reboots = clock.reboots
        if imu in last_t and t <= last_t[imu]:
            st.out_of_order += 1
            continue
        last_t[imu] = t
        st.samples[imu] = st.samples.get(imu, 0) + 1
        yield ts, BodyImuSample(imu, t, acc, gyr, mag)


__all__ = ["TlogWriter", "TlogReader", "ReaderCounters", "read_tlog", "board_bodies", "board_wire",
           "encode_event_body", "pack_records", "unpack_records", "read_autopilot_tlog", "ReferenceAttitude",
           "AutopilotTlogStats", "TUNNEL_PAYLOAD_BOARD", "TUNNEL_PAYLOAD_RESUME", "tunnel_message", "tunnel_payload"]
