"""MAVLink endpoints by URL and a router between them (the I/O shell of ``mavlink.py``).

URLs (``open_endpoint``)::

    serial:/dev/serial0:921600     pyserial, reopened after an error (USB unplug)
    udpout:HOST:PORT               send to HOST:PORT, accept replies from anyone who answers
    udpin:ADDR:PORT  (udp:…)       bind; send to every peer heard in the last ``peer_timeout_s``
    tcp:HOST:PORT                  client, reconnects every ``retry_s``
    tcpin:ADDR:PORT                server; every accepted client becomes its own endpoint
    …?sign=KEYFILE                 MAVLink 2 signing on this endpoint (key file: 32 raw bytes, 64 hex
                                   digits, or a passphrase hashed with SHA-256 as MAVProxy does)

:class:`Router` (after mavlink-router): sends the component's packets to every endpoint, parses each
endpoint's bytes with its own :class:`MavStreamParser` (bad packets counted, logged as periodic totals),
forwards every good packet to all *other* endpoints — never back where it came from — and returns the
messages for the local component. An endpoint that errors is closed and retried; the others go on.
Sinks (the tlog writer) see every packet, in and out.
"""
from __future__ import annotations

import errno
import hashlib
import logging
import os
import select
import socket
import struct
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

logger = logging.getLogger(__name__)

M = mavlink2
_V1, _V2 = 0xFE, 0xFD
SIGNING_EPOCH_S = 1420070400          # 2015-01-01T00:00:00Z, MAVLink 2 signing timestamps (10 µs units)
URL_GRAMMAR = ("serial:DEVICE:BAUD | udpout:HOST:PORT | udpin:ADDR:PORT | udp:ADDR:PORT | "
               "tcp:HOST:PORT | tcpin:ADDR:PORT, optionally ?sign=KEYFILE")


# --------------------------------------------------------------------------------------------- signing

def load_signing_key(path: str | os.PathLike[str]) -> bytes:
    """A 32-byte MAVLink 2 secret key from a file: 32 raw bytes, 64 hex digits, or a passphrase
    (key = SHA-256 of the stripped passphrase, MAVProxy's ``signing setup`` convention)."""
    data = Path(path).read_bytes()
    if len(data) == 32:
        return data
    text = data.strip()
    try:
        if len(text) == 64:
            return bytes.fromhex(text.decode("ascii"))
    except ValueError:
        pass
    if not text:
        raise ValueError(f"signing key file {path} is empty")
    return hashlib.sha256(text).digest()


@dataclass
class Signing:
    """Signing state of one link: sign outgoing MAVLink 2 packets; accept only signed ones unless
    ``accept_unsigned`` (RADIO_STATUS is always accepted, as the spec allows)."""

    key: bytes
    link_id: int = 0
    accept_unsigned: bool = False
    timestamp: int = 0

    def __post_init__(self) -> None:
        if len(self.key) != 32:
            raise ValueError("MAVLink 2 signing key must be 32 bytes")

    def next_timestamp(self) -> int:
        now = int((time.time() - SIGNING_EPOCH_S) * 100_000)
        self.timestamp = max(self.timestamp + 1, now)
        return self.timestamp

    def sign(self, buf: bytes) -> bytes | None:
        """``buf`` (one MAVLink 2 packet, signed or not) signed with our key; None for MAVLink 1."""
        return sign_packet(buf, self.key, self.link_id, self.next_timestamp())

    def configure(self, mav: Any) -> None:
        mav.signing.secret_key = self.key
        mav.signing.link_id = self.link_id
        mav.signing.sign_outgoing = False
        accept = self.accept_unsigned
        mav.signing.allow_unsigned_callback = \
            lambda _m, msgid: accept or msgid == M.MAVLINK_MSG_ID_RADIO_STATUS


def sign_packet(buf: bytes, key: bytes, link_id: int, timestamp: int) -> bytes | None:
    """Sign an already packed MAVLink 2 packet: set the SIGNED flag, recompute the CRC (it covers the
    header), append link id, 48-bit timestamp and the first 6 bytes of SHA-256(key ‖ packet ‖ link ‖ ts)."""
    if not buf or buf[0] != _V2:
        return None
    plen = buf[1]
    msgid = buf[7] | (buf[8] << 8) | (buf[9] << 16)
    info = M.mavlink_map.get(msgid)
    if info is None:
        return None
    core = bytearray(buf[:10 + plen])
    core[2] |= M.MAVLINK_IFLAG_SIGNED
    crc = M.x25crc(core[1:])
    crc.accumulate(struct.pack("B", info.crc_extra))
    core += struct.pack("<H", crc.crc)
    core += struct.pack("<BQ", link_id, timestamp)[:7]
    h = hashlib.sha256()
    h.update(key)
    h.update(core)
    core += h.digest()[:6]
    return bytes(core)


# --------------------------------------------------------------------------------------------- parser

@dataclass
class ParserCounters:
    packets: int = 0
    bad_crc: int = 0          # CRC, length or signature failures (packet skipped, resync after its start)
    bad_bytes: int = 0        # bytes discarded looking for a start byte
    unknown: int = 0          # packets of message ids the dialect does not know (forwarded, not decoded)

    @property
    def bad(self) -> int:
        """Damaged packets (garbage bytes are counted separately)."""
        return self.bad_crc


class MavStreamParser:
    """Streaming MAVLink 1/2 parser that resynchronises one byte after a damaged packet's start byte
    (so a corrupted length field costs at most that packet, not the ones behind it).

    ``feed(data)`` returns decoded messages (``get_msgbuf()`` is the exact wire packet); unknown message
    ids come back as ``MAVLink_unknown`` (forwardable, not decodable).
    """

    def __init__(self, signing: Signing | None = None) -> None:
        self._mav = M.MAVLink(None)
        if signing is not None:
            signing.configure(self._mav)
        self._buf = bytearray()
        self.counters = ParserCounters()

    def feed(self, data: bytes) -> list[Any]:
        buf = self._buf
        buf += data
        out: list[Any] = []
        c = self.counters
        i = 0
        n = len(buf)
        while i < n:
            b = buf[i]
            if b != _V1 and b != _V2:
                j = i + 1
                while j < n and buf[j] != _V1 and buf[j] != _V2:
                    j += 1
                c.bad_bytes += j - i
                i = j
                continue
            if b == _V2:
                if n - i < 3:
                    break
                plen = 12 + buf[i + 1] + (13 if buf[i + 2] & 0x01 else 0)
            else:
                if n - i < 2:
                    break
                plen = 8 + buf[i + 1]
            if n - i < plen:
                break
            pkt = bytearray(buf[i:i + plen])
            try:
                if b == _V2 and buf[i + 2] & ~0x01:
                    raise M.MAVError("bad incompat flags")
                msg = self._mav.decode(pkt)
            except Exception:
                c.bad_crc += 1
                i += 1
                continue
            if isinstance(msg, M.MAVLink_unknown):
                # an id the dialect does not know has no CRC-extra, so nothing vouches for it: accept it
                # only when a start byte follows (or wait for the next byte), else resync inside it
                if i + plen == n:
                    break
                if buf[i + plen] != _V1 and buf[i + plen] != _V2:
                    c.bad_crc += 1
                    i += 1
                    continue
                c.unknown += 1
            else:
                c.packets += 1
            out.append(msg)
            i += plen
        del buf[:i]
        return out


# --------------------------------------------------------------------------------------------- endpoints

@dataclass
class EndpointStats:
    tx_packets: int = 0
    tx_bytes: int = 0
    tx_dropped: int = 0
    rx_bytes: int = 0
    errors: int = 0
    reopens: int = 0


class Endpoint:
    """One link. ``fileno()`` for select (None while closed); ``recv()`` non-blocking bytes (b"" none);
    ``send()`` best effort (False: dropped); ``maintain(now)`` reopens after errors. Close is idempotent."""

    kind = "?"

    def __init__(self, url: str, signing: Signing | None = None, retry_s: float = 1.0) -> None:
        self.url = url
        self.name = url
        self.signing = signing
        self.retry_s = retry_s
        self.stats = EndpointStats()
        self.parser = MavStreamParser(signing)
        self._retry_at = 0.0
        self._down = False
        self.closed = False

    # hooks
    def fileno(self) -> int | None:
        raise NotImplementedError

    def recv(self) -> bytes:
        raise NotImplementedError

    def _send(self, data: bytes) -> bool:
        raise NotImplementedError

    def _reopen(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def flush_out(self) -> None:
        """Push buffered output (stream endpoints); called by the router on every poll."""

    @property
    def is_open(self) -> bool:
        return self.fileno() is not None

    def _up(self) -> None:
        if self._down:
            logger.info("endpoint %s: working again", self.name)
            self._down = False

    def send(self, data: bytes) -> bool:
        if self.signing is not None:
            signed = self.signing.sign(data)
            if signed is None:        # MAVLink 1 cannot be signed
                self.stats.tx_dropped += 1
                return False
            data = signed
        ok = self._send(data)
        if ok:
            self.stats.tx_packets += 1
            self.stats.tx_bytes += len(data)
            if self._down:
                self._up()
        else:
            self.stats.tx_dropped += 1
        return ok

    def failed(self, exc: BaseException) -> None:
        """Record an error; the endpoint closes its transport and retries after ``retry_s``.

        The first failure is a warning; repeated failures while it stays down are DEBUG (no log flood
        while a GCS is away), and the recovery is logged once."""
        self.stats.errors += 1
        if not self._down:
            logger.warning("endpoint %s: %s (retrying every %.1f s)", self.name, exc, self.retry_s)
            self._down = True
        else:
            logger.debug("endpoint %s: %s", self.name, exc)
        try:
            self._close()
        except OSError:
            pass
        self._retry_at = time.monotonic() + self.retry_s

    def maintain(self, now: float) -> None:
        if self.closed or self.is_open or now < self._retry_at:
            return
        try:
            self._reopen()
            self.stats.reopens += 1
        except OSError as e:
            self._retry_at = now + self.retry_s
            logger.debug("endpoint %s: reopen failed: %s", self.name, e)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self._close()
            except OSError:
                pass

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name}>"


class _SockEndpoint(Endpoint):
    sock: socket.socket | None = None

    def fileno(self) -> int | None:
        return self.sock.fileno() if self.sock is not None else None

    def _close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


class UdpOutEndpoint(_SockEndpoint):
    """Send to HOST:PORT from an ephemeral port; replies are received from whoever sends to that port."""

    kind = "udpout"

    def __init__(self, url: str, host: str, port: int, **kw: Any) -> None:
        super().__init__(url, **kw)
        self.addr = (host, port)
        self._reopen()

    def _reopen(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setblocking(False)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        s.bind(("0.0.0.0" if self.addr[0] not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
        self.sock = s

    @property
    def local_port(self) -> int:
        assert self.sock is not None
        return self.sock.getsockname()[1]

    def recv(self) -> bytes:
        if self.sock is None:
            return b""
        try:
            data, _ = self.sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            return b""
        except ConnectionRefusedError:   # ICMP from an earlier send: nobody listening yet
            return b""
        self.stats.rx_bytes += len(data)
        return data

    def _send(self, data: bytes) -> bool:
        if self.sock is None:
            return False
        try:
            self.sock.sendto(data, self.addr)
            return True
        except (BlockingIOError, ConnectionRefusedError):
            return False


class UdpInEndpoint(_SockEndpoint):
    """Bind ADDR:PORT; send to every peer heard within ``peer_timeout_s`` (none until someone speaks)."""

    kind = "udpin"

    def __init__(self, url: str, addr: str, port: int, peer_timeout_s: float = 30.0, **kw: Any) -> None:
        super().__init__(url, **kw)
        self.bind_addr = (addr, port)
        self.peer_timeout_s = peer_timeout_s
        self.peers: dict[tuple[str, int], float] = {}
        self._reopen()

    def _reopen(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.setblocking(False)
        s.bind(self.bind_addr)
        self.sock = s

    @property
    def local_port(self) -> int:
        assert self.sock is not None
        return self.sock.getsockname()[1]

    def recv(self) -> bytes:
        if self.sock is None:
            return b""
        try:
            data, addr = self.sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            return b""
        if addr not in self.peers:
            logger.info("endpoint %s: peer %s:%d", self.name, *addr)
        self.peers[addr] = time.monotonic()
        self.stats.rx_bytes += len(data)
        return data

    def _send(self, data: bytes) -> bool:
        if self.sock is None or not self.peers:
            return False
        now = time.monotonic()
        sent = False
        for addr, seen in list(self.peers.items()):
            if now - seen > self.peer_timeout_s:
                del self.peers[addr]
                continue
            try:
                self.sock.sendto(data, addr)
                sent = True
            except (BlockingIOError, ConnectionRefusedError):
                pass
        return sent


class _OutBuffer:
    """Bounded output queue of a byte stream: whole packets are queued or dropped, never cut, so the
    stream stays parseable when the link is slower than our output (``max_bytes`` ≈ 0.7 s at 921600)."""

    def __init__(self, max_bytes: int = 65536) -> None:
        self.buf = bytearray()
        self.max_bytes = max_bytes

    def add(self, data: bytes) -> bool:
        if len(self.buf) + len(data) > self.max_bytes:
            return False
        self.buf += data
        return True

    def drain(self, write: Callable[[bytes], int | None]) -> None:
        while self.buf:
            n = write(bytes(self.buf))
            if not n:
                return
            del self.buf[:n]


class _StreamEndpoint(_SockEndpoint):
    """TCP byte stream, non-blocking both ways; output through an :class:`_OutBuffer`."""

    def __init__(self, url: str, **kw: Any) -> None:
        super().__init__(url, **kw)
        self.out = _OutBuffer()

    def recv(self) -> bytes:
        if self.sock is None:
            return b""
        try:
            data = self.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return b""
        if not data:
            raise ConnectionResetError("peer closed the connection")
        self.stats.rx_bytes += len(data)
        return data

    def _write(self, data: bytes) -> int:
        assert self.sock is not None
        try:
            return self.sock.send(data)
        except (BlockingIOError, InterruptedError):
            return 0

    def _send(self, data: bytes) -> bool:
        if self.sock is None:
            return False
        if not self.out.add(data):
            return False
        self.out.drain(self._write)
        return True

    def flush_out(self) -> None:
        if self.sock is not None and self.out.buf:
            try:
                self.out.drain(self._write)
            except OSError as e:
                self.failed(e)

    def _close(self) -> None:
        super()._close()
        self.out.buf.clear()


class TcpClientEndpoint(_StreamEndpoint):
    """TCP client; connects without blocking the loop (a pending connect is checked on every poll) and
    reconnects every ``retry_s`` after a failure or a close by the server."""

    kind = "tcp"

    def __init__(self, url: str, host: str, port: int, **kw: Any) -> None:
        super().__init__(url, **kw)
        self.addr = (host, port)
        self._pending: socket.socket | None = None
        self._pending_deadline = 0.0
        self.connect_timeout_s = 5.0
        self._reopen()
        self._check_pending()

    def _reopen(self) -> None:
        if self._pending is not None:
            return
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        err = s.connect_ex(self.addr)
        if err not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK, errno.EALREADY):
            s.close()
            self.failed(OSError(err, os.strerror(err)))
            return
        self._pending = s
        self._pending_deadline = time.monotonic() + self.connect_timeout_s

    def _check_pending(self) -> None:
        s = self._pending
        if s is None:
            return
        _, w, _ = select.select([], [s], [], 0)
        if not w:
            if time.monotonic() > self._pending_deadline:
                self._pending = None
                s.close()
                self.failed(TimeoutError("connect timed out"))
            return
        self._pending = None
        err = s.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if err:
            s.close()
            self.failed(OSError(err, os.strerror(err)))
            return
        self.sock = s
        self.parser = MavStreamParser(self.signing)
        logger.info("endpoint %s: connected", self.name)

    def maintain(self, now: float) -> None:
        if self._pending is not None:
            self._check_pending()
            return
        super().maintain(now)

    def close(self) -> None:
        if self._pending is not None:
            self._pending.close()
            self._pending = None
        super().close()


class TcpPeerEndpoint(_StreamEndpoint):
    """One client accepted by a :class:`TcpServerEndpoint` (not reopened: it is removed when it ends)."""

    kind = "tcppeer"

    def __init__(self, url: str, sock: socket.socket, **kw: Any) -> None:
        super().__init__(url, **kw)
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock = sock

    def failed(self, exc: BaseException) -> None:
        logger.info("endpoint %s: %s", self.name, exc)
        self.close()


class TcpServerEndpoint(_SockEndpoint):
    """Listening socket; :meth:`accept` returns the new clients, each a separate endpoint."""

    kind = "tcpin"

    def __init__(self, url: str, addr: str, port: int, **kw: Any) -> None:
        super().__init__(url, **kw)
        self.bind_addr = (addr, port)
        self._reopen()

    def _reopen(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(self.bind_addr)
        s.listen(8)
        s.setblocking(False)
        self.sock = s

    @property
    def local_port(self) -> int:
        assert self.sock is not None
        return self.sock.getsockname()[1]

    def recv(self) -> bytes:
        return b""

    def accept(self) -> list[TcpPeerEndpoint]:
        out = []
        while self.sock is not None:
            try:
                s, addr = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                break
            out.append(TcpPeerEndpoint(f"{self.url}#{addr[0]}:{addr[1]}", s, signing=_copy_signing(self.signing)))
            logger.info("endpoint %s: client %s:%d", self.name, *addr)
        return out

    def _send(self, data: bytes) -> bool:
        return False


class SerialEndpoint(Endpoint):
    """A serial port via pyserial, non-blocking; reopened every ``retry_s`` after an error."""

    kind = "serial"

    def __init__(self, url: str, device: str, baud: int, **kw: Any) -> None:
        super().__init__(url, **kw)
        self.device = device
        self.baud = baud
        self.port: Any = None
        self.out = _OutBuffer(max(4096, baud // 10))     # about 1 s of the line
        try:
            self._reopen()
        except OSError as e:
            self.failed(e)

    def _reopen(self) -> None:
        import serial  # pyserial; imported here so that UDP-only use does not need it
        try:
            self.port = serial.Serial(self.device, self.baud, timeout=0, write_timeout=0)
        except serial.SerialException as e:
            raise OSError(str(e)) from e
        self.parser = MavStreamParser(self.signing)

    def fileno(self) -> int | None:
        return self.port.fileno() if self.port is not None else None

    def recv(self) -> bytes:
        if self.port is None:
            return b""
        import serial
        try:
            data = self.port.read(self.port.in_waiting or 1)
        except serial.SerialException as e:
            raise OSError(str(e)) from e
        self.stats.rx_bytes += len(data)
        return data

    def _write(self, data: bytes) -> int:
        import serial
        try:
            return self.port.write(data) or 0      # write_timeout=0: non-blocking, returns bytes written
        except serial.SerialTimeoutException:
            return 0
        except serial.SerialException as e:
            raise OSError(str(e)) from e

    def _send(self, data: bytes) -> bool:
        if self.port is None or not self.out.add(data):
            return False
        self.out.drain(self._write)
        return True

    def flush_out(self) -> None:
        if self.port is not None and self.out.buf:
            try:
                self.out.drain(self._write)
            except OSError as e:
                self.failed(e)

    def _close(self) -> None:
        self.out.buf.clear()
        if self.port is not None:
            self.port.close()
            self.port = None


def _copy_signing(s: Signing | None) -> Signing | None:
    return None if s is None else Signing(s.key, s.link_id, s.accept_unsigned)


def _host_port(rest: str, url: str) -> tuple[str, int]:
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or not (0 <= int(port) <= 65535):
        raise ValueError(f"bad endpoint URL {url!r}: expected {URL_GRAMMAR}")
    return host or "0.0.0.0", int(port)


def open_endpoint(url: str, *, signing: Signing | None = None, **kw: Any) -> Endpoint:
    """An endpoint from a URL (module docstring). ``?sign=KEYFILE`` or ``signing`` enables signing."""
    base, _, query = url.partition("?")
    if query:
        q = parse_qs(query, strict_parsing=True)
        unknown = set(q) - {"sign", "link_id", "unsigned"}
        if unknown:
            raise ValueError(f"bad endpoint URL {url!r}: unknown option(s) {sorted(unknown)}; {URL_GRAMMAR}")
        if "sign" in q:
            signing = Signing(load_signing_key(q["sign"][0]), int(q.get("link_id", ["0"])[0]),
                              q.get("unsigned", ["0"])[0] in ("1", "true", "yes"))
    scheme, sep, rest = base.partition(":")
    if not sep:
        raise ValueError(f"bad endpoint URL {url!r}: expected {URL_GRAMMAR}")
    scheme = scheme.lower()
    if scheme == "serial":
        dev, sep2, baud = rest.rpartition(":")
        if not sep2 or not baud.isdigit():
            dev, baud = rest, "115200"
        return SerialEndpoint(url, dev, int(baud), signing=signing, **kw)
    if scheme == "udpout":
        return UdpOutEndpoint(url, *_host_port(rest, url), signing=signing, **kw)
    if scheme in ("udpin", "udp"):
        return UdpInEndpoint(url, *_host_port(rest, url), signing=signing, **kw)
    if scheme == "tcp":
        return TcpClientEndpoint(url, *_host_port(rest, url), signing=signing, **kw)
    if scheme == "tcpin":
        return TcpServerEndpoint(url, *_host_port(rest, url), signing=signing, **kw)
    raise ValueError(f"bad endpoint URL {url!r}: unknown scheme {scheme!r}; expected {URL_GRAMMAR}")


# --------------------------------------------------------------------------------------------- router

Sink = Callable[[bytes, "Endpoint | None"], None]


@dataclass
class RouterStats:
    sent: int = 0
    received: int = 0
    forwarded: int = 0
    bad_reported: dict[str, int] = field(default_factory=dict)


class Router:
    """Fan-out/fan-in of MAVLink packets between endpoints and the local component (module docstring).

    ``forward``: relay packets between endpoints (a GCS on UDP reaches the autopilot on serial);
    ``report_interval_s``: how often bad-packet totals are logged (only when they changed).
    """

    def __init__(self, endpoints: Iterable[Endpoint] = (), *, forward: bool = True,
                 report_interval_s: float = 10.0) -> None:
        self.endpoints: list[Endpoint] = []
        self.sinks: list[Sink] = []
        self.forward = forward
        self.report_interval_s = report_interval_s
        self.stats = RouterStats()
        self._last_report = time.monotonic()
        for e in endpoints:
            self.add(e)

    def add(self, endpoint: Endpoint) -> Endpoint:
        self.endpoints.append(endpoint)
        return endpoint

    def open(self, url: str, **kw: Any) -> Endpoint:
        return self.add(open_endpoint(url, **kw))

    def add_sink(self, sink: Sink) -> None:
        """``sink(packet, source_endpoint_or_None)`` sees every packet sent and every packet received."""
        self.sinks.append(sink)

    def _sink(self, data: bytes, src: Endpoint | None) -> None:
        for s in self.sinks:
            try:
                s(data, src)
            except Exception:  # a failing sink (disk full) must not stop the links
                logger.exception("router sink failed")

    def _send_one(self, ep: Endpoint, data: bytes) -> None:
        if ep.closed or not ep.is_open:
            return
        try:
            ep.send(data)
        except OSError as e:
            ep.failed(e)

    def send(self, packets: Any, exclude: Endpoint | None = None) -> int:
        """Send packets (bytes, a packed message, or an iterable of either) to every endpoint but
        ``exclude``, and to the sinks. Returns the number of packets."""
        if isinstance(packets, (bytes, bytearray, memoryview)) or hasattr(packets, "get_msgbuf"):
            packets = [packets]
        n = 0
        for p in packets:
            data = bytes(p) if isinstance(p, (bytes, bytearray, memoryview)) else bytes(p.get_msgbuf())
            for ep in self.endpoints:
                if ep is not exclude:
                    self._send_one(ep, data)
            self._sink(data, None)
            n += 1
        self.stats.sent += n
        return n

    def reply(self, packets: Any, to: Endpoint | None) -> int:
        """Send replies to a request: to all endpoints (MAVLink replies are broadcast, and a GCS behind
        another endpoint may be waiting for them). Kept separate so a router policy can narrow it."""
        return self.send(packets)

    def poll(self, timeout_s: float = 0.0, wake_fds: Iterable[int] = ()) -> list[tuple[Any, Endpoint]]:
        """Wait up to ``timeout_s`` for input, read every ready endpoint, forward, and return the
        ``(message, source endpoint)`` pairs received (unknown message ids are forwarded, not returned).
        ``wake_fds``: other descriptors (the board's) that end the wait too when readable; they are not read."""
        now = time.monotonic()
        for ep in list(self.endpoints):
            if ep.closed:
                self.endpoints.remove(ep)
                continue
            ep.maintain(now)
            ep.flush_out()
        fds: dict[int, Endpoint] = {}
        for ep in self.endpoints:
            fd = ep.fileno()
            if fd is not None:
                fds[fd] = ep
        wake = [fd for fd in wake_fds if fd not in fds]
        if not fds and not wake:
            if timeout_s > 0:
                time.sleep(timeout_s)
            return []
        try:
            ready, _, _ = select.select([*fds, *wake], [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            ready = list(fds)   # a descriptor died between listing and select: let recv find out
        out: list[tuple[Any, Endpoint]] = []
        for fd in ready:
            ep = fds.get(fd)
            if ep is None:
                continue        # a wake descriptor: its owner reads it
            if isinstance(ep, TcpServerEndpoint):
                for peer in ep.accept():
                    self.add(peer)
                continue
            for _ in range(64):     # drain, bounded so one flooding link cannot starve the loop
                try:
                    data = ep.recv()
                except OSError as e:
                    ep.failed(e)
                    break
                if not data:
                    break
                for msg in ep.parser.feed(data):
                    buf = bytes(msg.get_msgbuf())
                    self._sink(buf, ep)
                    if self.forward:
                        for other in self.endpoints:
                            if other is not ep:
                                self._send_one(other, buf)
                                self.stats.forwarded += 1
                    if not isinstance(msg, M.MAVLink_unknown):
                        out.append((msg, ep))
                        self.stats.received += 1
                if not isinstance(ep, (UdpOutEndpoint, UdpInEndpoint)):
                    break       # a stream read returns up to 64 KiB; datagrams are drained one by one
        self._report(now)
        return out

    def _report(self, now: float) -> None:
        if now - self._last_report < self.report_interval_s:
            return
        self._last_report = now
        for ep in self.endpoints:
            c = ep.parser.counters
            total = c.bad_crc + c.bad_bytes
            if total != self.stats.bad_reported.get(ep.name, 0):
                logger.warning("endpoint %s: %d bad packets, %d garbage bytes so far (%d good)",
                               ep.name, c.bad_crc, c.bad_bytes, c.packets)
                self.stats.bad_reported[ep.name] = total

    def close(self) -> None:
        for ep in self.endpoints:
            ep.close()
        self.endpoints.clear()

    def __enter__(self) -> "Router":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["open_endpoint", "Router", "Endpoint", "UdpOutEndpoint", "UdpInEndpoint", "TcpClientEndpoint",
           "TcpServerEndpoint", "TcpPeerEndpoint", "SerialEndpoint", "MavStreamParser", "Signing",
           "load_signing_key", "sign_packet", "URL_GRAMMAR"]
