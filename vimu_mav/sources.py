"""Board sources by URL: serial (pyserial), CAN (python-can), the in-process simulator, capture files.

    open_source(url, **options) -> Source

Grammar (``ACCEPTED``)::

    /dev/ttyACM0                     serial device path (baud 921600)
    serial:/dev/ttyACM0?baud=921600  serial device with options in the URL
    loop://  socket://HOST:PORT  rfc2217://HOST:PORT  spy://...  alt://...  hwgrep://...
                                     any pyserial URL, passed to serial.serial_for_url unchanged
    can://INTERFACE/CHANNEL?bitrate=1000000&unit_sel=0
                                     python-can bus: can://virtual/vimu, can://socketcan/can0
                                     (CAN does not carry UNIT_SEL: give the board's, default 0)
    sim://SCENARIO?seed=N&duration=S&imus=2&rate=100&full=0&t0_us=0&realtime=1&fault=SPEC
                                     &unit_sel=0&drift_ppm=D&odr=HZ
                                     the simulated board (vimu_mav.sim), fault repeatable; odr: the
                                     chips' acc/gyr rate in AMG mode (default 100 Hz: rate=400 alone
                                     reads each sample four times, three of them STALE)
    file:PATH  or  PATH.bin          raw wire bytes captured from a board (replayed without receive times)

A :class:`Source` owns the lifecycle (context manager, idempotent :meth:`Source.close`) and returns
decoded events from :meth:`Source.read`. Samples carry ``t_host_s`` mapped from board time by the
drift-tracking :class:`~vimu_mav.clock.ClockEstimator` fed with the host receive times (host monotonic
seconds; simulator seconds for a non-real-time ``sim://``; None for a capture file).
``source.counters`` are the decoder's link counters, ``source.stats`` the transport's (reopens, gaps).
Backends live in a small registry (:func:`register_backend`), resolved and imported lazily, like
python-can's interfaces; third-party libraries are imported only when their backend is opened.
"""
from __future__ import annotations

import dataclasses
import errno
import importlib
import json
import logging
import math
import operator
import os
import select
import signal
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, ClassVar, Iterator
from urllib.parse import parse_qsl

from .clock import ClockEstimator, ClockParams
from .protocol import LinkCounters, StreamDecoder
from .samples import BoardEvent, BoardLog, BoardStatus, ImuSample

log = logging.getLogger(__name__)

ACCEPTED = __doc__.split("Grammar (``ACCEPTED``)::")[1].split("A :class:`Source`")[0].strip("\n").rstrip()
DEFAULT_BAUD = 921600
PYSERIAL_SCHEMES = ("loop", "socket", "rfc2217", "spy", "alt", "hwgrep", "cp2110")
FILE_CHUNK = 1 << 16


class SourceError(OSError):
    """A source could not be opened."""


def _bad(msg: str) -> ValueError:
    return ValueError(f"{msg}\naccepted sources:\n{ACCEPTED}")


@dataclass
class SourceStats:
    """Transport statistics of one source (the decoder's are in ``Source.counters``)."""

    opens: int = 0               # successful opens, the first included
    reopens: int = 0             # opens after a loss
    disconnects: int = 0         # losses of the port / bus
    disconnected_s: float = 0.0  # total time without a port, closed gaps
    open_failures: int = 0       # failed reopen attempts
    chunks: int = 0              # reads that returned data
    eof: bool = False            # a finite source (file, sim) is exhausted

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class Source:
    """Base class: lifecycle, clock mapping, iteration. Backends implement :meth:`_read` and :meth:`_close`.

    ``_read(timeout)`` returns decoded events whose ``t_host_s`` is the host receive time (or None);
    :meth:`read` maps board time to host time on them.
    """

    scheme: ClassVar[str] = ""
    #: options a backend accepts besides the common ones
    OPTIONS: ClassVar[tuple[str, ...]] = ()
    COMMON_OPTIONS: ClassVar[tuple[str, ...]] = ("clock", "clock_params")

    def __init__(self, url: str, clock: bool = True, clock_params: ClockParams | None = None) -> None:
        self.url = url
        self.stats = SourceStats()
        self.clock = ClockEstimator(clock_params) if clock else None
        self.eof = False
        #: host monotonic receive time of the latest data (None before any, or for a capture)
        self.last_rx_s: float | None = None
        self._closed = False
        self._boot_id: int | None = None

    # -- public API --------------------------------------------------------------------------------
    @property
    def counters(self) -> LinkCounters:
        return self._decoder.counters  # type: ignore[attr-defined]

    @property
    def closed(self) -> bool:
        return self._closed

    def fileno(self) -> int | None:
        """A descriptor that select() reports readable when :meth:`read` has data (or an error) to return
        at once; None when the backend has none (simulator, capture, CAN, pyserial URLs) or is
        disconnected. With a descriptor, ``read(0)`` never blocks: a caller may wait in its own select."""
        return None

    def read(self, timeout: float | None = None) -> list[BoardEvent]:
        """Events decoded within ``timeout`` s (None: until some arrive or the end); [] on timeout/end."""
        if self._closed:
            raise ValueError("read from a closed source")
        if self.eof:
            return []
        events = self._read(timeout)
        return self._map_time(events) if events else events

    def close(self) -> None:
        """Release the port / bus; safe to call more than once."""
        if not self._closed:
            self._closed = True
            self._close()

    def __enter__(self) -> "Source":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __iter__(self) -> Iterator[BoardEvent]:
        """Every event until the end of a finite source (forever for a live one)."""
        while not self.eof and not self._closed:
            yield from self.read(0.5)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.url!r}{' closed' if self._closed else ''}>"

    # -- backend hooks ------------------------------------------------------------------------------
    def _read(self, timeout: float | None) -> list[BoardEvent]:
        raise NotImplementedError

    def _close(self) -> None:
        pass

    # -- internals -----------------------------------------------------------------------------------
    def _map_time(self, events: list[BoardEvent]) -> list[BoardEvent]:
        clock = self.clock
        if clock is None:
            return events
        out: list[BoardEvent] = []
        for ev in events:
            if isinstance(ev, BoardStatus):
                if self._boot_id is not None and ev.boot_id != self._boot_id:
                    clock.rebase()            # the board restarted: its time base is new
                self._boot_id = ev.boot_id
            if ev.t_host_s is None:
                out.append(ev)
                continue
            if isinstance(ev, ImuSample):
                t = clock.map(ev.t_us, ev.t_host_s)
            else:
                # STATUS / LOG are stamped when sent, samples at the start of the I²C burst: a different
                # delay population. Only samples feed the estimator; the others are mapped with it.
                t = clock.host_s(ev.t_us)
            out.append(with_host_time(ev, t))
        return out


_HOST_TIME_BUILDERS: dict[type, Callable[[Any, float | None], Any]] = {}


def with_host_time(ev: BoardEvent, t_host_s: float | None) -> BoardEvent:
    """``dataclasses.replace(ev, t_host_s=t_host_s)``, built positionally by a per-class constructor call
    (2 µs instead of 4.5 µs per sample: ``replace`` goes through ``fields()`` and keywords every time)."""
    build = _HOST_TIME_BUILDERS.get(type(ev))
    if build is None:
        build = _HOST_TIME_BUILDERS[type(ev)] = _host_time_builder(type(ev))
    return build(ev, t_host_s)


def _host_time_builder(cls: type) -> Callable[[Any, float | None], Any]:
    fields = dataclasses.fields(cls)
    if not all(f.init for f in fields):            # a field the constructor does not take: the general way
        return lambda ev, t: dataclasses.replace(ev, t_host_s=t)
    names = tuple(f.name for f in fields)
    i = names.index("t_host_s")
    get = operator.attrgetter(*names)

    def build(ev: Any, t: float | None) -> Any:
        v = get(ev)
        return cls(*v[:i], t, *v[i + 1:])
    return build


class _Deadline:
    __slots__ = ("end",)

    def __init__(self, timeout: float | None) -> None:
        self.end = math.inf if timeout is None else time.monotonic() + max(0.0, timeout)

    def left(self) -> float:
        return max(0.0, self.end - time.monotonic())

    @property
    def passed(self) -> bool:
        return time.monotonic() >= self.end


class _Reconnector:
    """Reopen with capped exponential backoff; counts the gap; logs once per state change."""

    def __init__(self, name: str, stats: SourceStats, backoff_s: float, backoff_max_s: float) -> None:
        self.name = name
        self.stats = stats
        self.backoff0 = backoff_s
        self.backoff_max = backoff_max_s
        self.backoff = backoff_s
        self.lost_at: float | None = None
        self.never_opened = False
        self.next_try = 0.0

    @property
    def down(self) -> bool:
        return self.lost_at is not None

    def lost(self, err: BaseException, initial: bool = False) -> None:
        """The port went away (or, ``initial``, could not be opened the first time)."""
        now = time.monotonic()
        if not initial:
            self.stats.disconnects += 1
        self.never_opened = initial
        self.lost_at = now
        self.backoff = self.backoff0
        self.next_try = now + self.backoff
        log.warning("%s %s (%s); retrying with backoff up to %.1f s", self.name,
                    "not available" if initial else "lost", err, self.backoff_max)

    def failed(self, err: BaseException) -> None:
        self.stats.open_failures += 1
        self.backoff = min(self.backoff * 2.0, self.backoff_max)
        self.next_try = time.monotonic() + self.backoff
        log.debug("%s: open failed (%s); next try in %.2f s", self.name, err, self.backoff)

    def restored(self) -> None:
        now = time.monotonic()
        gap = now - (self.lost_at or now)
        self.stats.opens += 1
        if self.never_opened:
            log.warning("%s opened after %.2f s", self.name, gap)
        else:
            self.stats.disconnected_s += gap
            self.stats.reopens += 1
            log.warning("%s reopened after %.2f s", self.name, gap)
        self.lost_at = None
        self.never_opened = False

    def wait(self, dl: _Deadline) -> bool:
        """Sleep until the next attempt is due (True) or the deadline passes first (False)."""
        delay = self.next_try - time.monotonic()
        if delay > dl.left():
            time.sleep(dl.left())
            return False
        if delay > 0:
            time.sleep(delay)
        return True


# --------------------------------------------------------------------------------------- byte sources

class ByteSource(Source):
    """A source of wire bytes decoded by :class:`~vimu_mav.protocol.StreamDecoder`."""

    def __init__(self, url: str, **common: Any) -> None:
        super().__init__(url, **common)
        self._decoder = StreamDecoder()

    def _read(self, timeout: float | None) -> list[BoardEvent]:
        dl = _Deadline(timeout)
        feed = self._decoder.feed
        while True:
            chunks = self._read_chunks(dl)
            events: list[BoardEvent] = []
            for data, t_rx in chunks:
                events += feed(data, t_rx)
            if chunks:
                self.stats.chunks += len(chunks)
                self.last_rx_s = chunks[-1][1]
            if events or self.eof or dl.passed:
                return events

    def _read_chunks(self, dl: _Deadline) -> list[tuple[bytes, float | None]]:
        """Byte chunks with their receive times, waiting at most until ``dl``; [] when none came."""
        raise NotImplementedError


class SerialSource(ByteSource):
    """A serial port or pyserial URL; a vanished port is reopened with capped exponential backoff."""

    scheme = "serial"
    OPTIONS = ("baudrate", "reconnect", "backoff_s", "backoff_max_s", "wait")
    QUERY = {"baud": "baudrate", "baudrate": "baudrate"}
    POLL_S = 0.05
    READ_MAX = 1 << 16

    def __init__(self, url: str, baudrate: int | None = None, reconnect: bool = True,
                 backoff_s: float = 0.05, backoff_max_s: float = 2.0, wait: bool = False,
                 **common: Any) -> None:
        super().__init__(url, **common)
        port, query = _split_serial(url)
        if "baudrate" in query:
            baudrate = int(query["baudrate"])
        self.port_name = port
        self.baudrate = int(baudrate or DEFAULT_BAUD)
        self.reconnect = reconnect
        self._port: Any = None
        self._fd: int | None = None
        self._rc = _Reconnector(f"serial port {port}", self.stats, backoff_s, backoff_max_s)
        try:
            self._open()
        except (OSError, ValueError) as e:       # serial.SerialException is an OSError
            if not (wait and reconnect):
                raise SourceError(f"cannot open serial port {port!r}: {e}") from e
            self._rc.lost(e, initial=True)

    def _open(self) -> None:
        import serial                              # lazily: only the serial backend needs pyserial
        p = serial.serial_for_url(self.port_name, baudrate=self.baudrate, timeout=self.POLL_S,
                                  do_not_open=True)
        p.open()
        self._port = p
        # a POSIX port (a tty) is read through its descriptor, which pyserial opens O_NONBLOCK; pyserial
        # URLs (loop://, socket:// …) have none and are read through pyserial
        fd = getattr(p, "fd", None)
        self._fd = fd if isinstance(fd, int) and fd >= 0 else None
        if not self._rc.down:
            self.stats.opens += 1

    def fileno(self) -> int | None:
        return self._fd if self._port is not None else None

    def _read_chunks(self, dl: _Deadline) -> list[tuple[bytes, float | None]]:
        while True:
            if self._port is None:
                if not self.reconnect or not self._rc.wait(dl):
                    return []
                try:
                    self._open()
                except (OSError, ValueError) as e:
                    self._rc.failed(e)
                    continue
                self._rc.restored()
            try:
                if self._fd is not None:
                    data = self._read_fd(self._fd, dl)
                    if data:
                        return [(data, time.monotonic())]
                    return []
                port = self._port
                data = port.read(1)
                if data:
                    t_rx = time.monotonic()
                    n = port.in_waiting
                    if n:
                        data += port.read(n)
                    return [(data, t_rx)]
            except (OSError, ValueError) as e:    # SerialException: unplugged; ValueError: fd gone
                self._lose(e)
                if not self.reconnect:
                    self.eof = True
                    return []
                continue
            if dl.passed:
                return []

    def _read_fd(self, fd: int, dl: _Deadline) -> bytes:
        """Everything the tty has buffered, waiting in select until ``dl`` when it has nothing; b"" on
        timeout. One read returns at most ``READ_MAX`` bytes (the kernel's n_tty buffer is 4 KiB). pyserial
        sets VMIN = VTIME = 0, so an empty tty reads 0 bytes: a descriptor that select reports readable
        and that still reads 0 bytes is a device that went away (USB unplugged), as pyserial decides too."""
        readable = False
        while True:
            try:
                data = os.read(fd, self.READ_MAX)
            except (BlockingIOError, InterruptedError):
                data = b""
            if data:
                return data
            if readable:
                raise OSError(errno.ENODEV, "device reports readiness to read but returned no data "
                                            "(device disconnected?)")
            left = dl.left()
            r, _, _ = select.select([fd], [], [], min(left, self.POLL_S))
            if r:
                readable = True
            elif dl.passed:
                return b""

    def _lose(self, err: BaseException) -> None:
        try:
            self._port.close()
        except Exception:                          # the device is gone; closing is best effort
            pass
        self._port = None
        self._fd = None
        self._decoder.interrupt()
        self._rc.lost(err)

    def _close(self) -> None:
        if self._port is not None:
            self._port.close()
            self._port = None
            self._fd = None


def _split_serial(url: str) -> tuple[str, dict[str, str]]:
    """(port for serial_for_url, our options) from a serial source URL."""
    if not url.startswith("serial:"):
        return url, {}
    rest = url[len("serial:"):]
    if rest.startswith("//"):
        rest = rest[2:]
    path, _, q = rest.partition("?")
    opts: dict[str, str] = {}
    for k, v in parse_qsl(q, keep_blank_values=True):
        if k not in SerialSource.QUERY:
            raise _bad(f"unknown serial option {k!r} in {url!r} (accepted: baud)")
        opts[SerialSource.QUERY[k]] = v
    if not path:
        raise _bad(f"no device in {url!r}")
    return path, opts


class FileSource(ByteSource):
    """A capture of raw wire bytes, replayed as fast as it is read, without receive times."""

    scheme = "file"
    OPTIONS = ("chunk",)

    def __init__(self, url: str, chunk: int = FILE_CHUNK, **common: Any) -> None:
        super().__init__(url, **common)
        path = url[len("file:"):] if url.startswith("file:") else url
        if path.startswith("//"):
            path = path[2:]
        self.path = path
        self.chunk = int(chunk)
        try:
            self._f = open(path, "rb")
        except OSError as e:
            raise SourceError(f"cannot open capture {path!r}: {e}") from e
        self.stats.opens = 1

    def _read_chunks(self, dl: _Deadline) -> list[tuple[bytes, float | None]]:
        data = self._f.read(self.chunk)
        if not data:
            self.eof = self.stats.eof = True
            return []
        return [(data, None)]

    def _close(self) -> None:
        self._f.close()


class SimSource(ByteSource):
    """The in-process simulated board (:mod:`vimu_mav.sim`), paced in real time or as fast as possible.

    Receive times: host monotonic seconds when ``realtime``; otherwise the simulator's true time in
    seconds, so that a non-real-time run is deterministic (the clock mapping included).
    """

    scheme = "sim"
    QUERY = {"seed": int, "duration": float, "imus": int, "rate": float, "full": bool, "t0_us": int,
             "realtime": bool, "fault": str, "unit_sel": int, "drift_ppm": float, "odr": float}
    OPTIONS = tuple(QUERY)
    BATCH = 64                   # chunks per read when not paced

    def __init__(self, url: str, **kw: Any) -> None:
        common = {k: kw.pop(k) for k in Source.COMMON_OPTIONS if k in kw}
        super().__init__(url, **common)
        scenario, q = _parse_sim(url)
        for k, v in kw.items():                # options override the URL
            if k == "fault":
                q[k] = [v] if isinstance(v, str) else list(v)
            else:
                q[k] = v
        from . import sim                          # lazily: the simulator pulls numpy and the models
        cfg = sim.SimConfig(scenario=scenario, duration_s=float(q.get("duration", 10.0)),
                            seed=int(q.get("seed", 0)), n_imu=int(q.get("imus", 2)),
                            rate_hz=float(q.get("rate", 100.0)), full=bool(q.get("full", False)),
                            t0_us=int(q.get("t0_us", 0)), faults=tuple(q.get("fault", [])),
                            unit_sel=int(q.get("unit_sel", 0)),
                            drift_ppm=None if q.get("drift_ppm") is None else float(q["drift_ppm"]),
                            odr_hz=None if q.get("odr") is None else float(q["odr"]))
        self.config = cfg
        self.realtime = bool(q.get("realtime", True))
        self._wire = iter(sim.BoardSim(cfg).wire())
        self._next: tuple[float, bytes] | None = None
        self._t_base: float | None = None          # host monotonic time of sim time 0
        self.stats.opens = 1

    def _pull(self) -> tuple[float, bytes] | None:
        if self._next is None:
            self._next = next(self._wire, None)
            if self._next is None:
                self.eof = self.stats.eof = True
        return self._next

    def _read_chunks(self, dl: _Deadline) -> list[tuple[bytes, float | None]]:
        out: list[tuple[bytes, float | None]] = []
        if not self.realtime:
            while len(out) < self.BATCH:
                nxt = self._pull()
                if nxt is None:
                    break
                self._next = None
                out.append((nxt[1], nxt[0]))
            return out
        while True:
            nxt = self._pull()
            if nxt is None:
                return out
            t_sim, data = nxt
            now = time.monotonic()
            if self._t_base is None:
                self._t_base = now - t_sim
            due = self._t_base + t_sim
            if due <= now:
                self._next = None
                out.append((data, now))
                continue
            if out:
                return out
            wait = due - now
            if wait > dl.left():
                time.sleep(dl.left())
                return out
            time.sleep(wait)


def _parse_sim(url: str) -> tuple[str, dict[str, Any]]:
    rest = url[len("sim://"):]
    scenario, _, query = rest.partition("?")
    scenario = scenario.strip("/") or "static"
    q: dict[str, Any] = {}
    for k, v in parse_qsl(query, keep_blank_values=True):
        conv = SimSource.QUERY.get(k)
        if conv is None:
            raise _bad(f"unknown sim option {k!r} in {url!r} (accepted: {', '.join(SimSource.QUERY)})")
        try:
            if conv is bool:
                if v.lower() not in ("0", "1", "true", "false", "yes", "no"):
                    raise ValueError(v)
                val: Any = v.lower() in ("1", "true", "yes")
            else:
                val = conv(v)
        except ValueError:
            raise _bad(f"bad value {v!r} for sim option {k!r} in {url!r}") from None
        if k == "fault":
            q.setdefault("fault", []).append(val)
        else:
            q[k] = val
    return scenario, q


# ---------------------------------------------------------------------------------------------- CAN

class CanSource(Source):
    """A python-can bus carrying the CAN mapping; ``can://INTERFACE/CHANNEL?bitrate=N``."""

    scheme = "can"
    OPTIONS = ("bitrate", "unit_sel", "reconnect", "backoff_s", "backoff_max_s")
    QUERY = ("bitrate", "unit_sel")

    def __init__(self, url: str, bitrate: int | None = None, unit_sel: int | dict[int, int] = 0,
                 reconnect: bool = True, backoff_s: float = 0.05, backoff_max_s: float = 2.0,
                 **common: Any) -> None:
        super().__init__(url, **common)
        from .canbus import CanDecoder
        rest = url[len("can://"):]
        where, _, query = rest.partition("?")
        iface, _, channel = where.partition("/")
        if not iface or not channel:
            raise _bad(f"CAN URL {url!r} needs an interface and a channel")
        for k, v in parse_qsl(query, keep_blank_values=True):
            if k not in self.QUERY:
                raise _bad(f"unknown CAN option {k!r} in {url!r} (accepted: {', '.join(self.QUERY)})")
            try:
                if k == "bitrate":
                    bitrate = int(v)
                else:
                    unit_sel = int(v, 0)
            except ValueError:
                raise _bad(f"bad value {v!r} for CAN option {k!r} in {url!r}") from None
        self.interface = iface
        self.channel = channel
        self.bitrate = bitrate
        self.reconnect = reconnect
        self._decoder = CanDecoder(unit_sel)
        self._rc = _Reconnector(f"CAN bus {iface}/{channel}", self.stats, backoff_s, backoff_max_s)
        self._bus: Any = None
        try:
            self._open()
        except Exception as e:                     # python-can raises CanError, OSError, ImportError...
            raise SourceError(f"cannot open CAN bus {iface}/{channel}: {e}") from e

    def _open(self) -> None:
        import can                                 # lazily: only the CAN backend needs python-can
        kw: dict[str, Any] = {"interface": self.interface, "channel": self.channel}
        if self.bitrate:
            kw["bitrate"] = self.bitrate
        self._bus = can.Bus(**kw)
        if not self._rc.down:
            self.stats.opens += 1

    def _read(self, timeout: float | None) -> list[BoardEvent]:
        import can
        dl = _Deadline(timeout)
        dec = self._decoder
        events: list[BoardEvent] = []
        while True:
            if self._bus is None:
                if not self.reconnect or not self._rc.wait(dl):
                    return events
                try:
                    self._open()
                except Exception as e:             # python-can raises CanError, OSError, ...
                    self._rc.failed(e)
                    continue
                self._rc.restored()
            try:
                msg = self._bus.recv(timeout=min(dl.left(), 0.1) if events == [] else 0.0)
            except (can.CanError, OSError) as e:
                try:
                    self._bus.shutdown()
                except Exception:                  # the bus is gone; shutting down is best effort
                    pass
                self._bus = None
                self._rc.lost(e)
                if not self.reconnect:
                    self.eof = True
                    return events
                continue
            if msg is None:
                if events or dl.passed:
                    return events
                continue
            self.stats.chunks += 1
            self.last_rx_s = t_rx = time.monotonic()
            if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                dec.foreign += 1
                continue
            events += dec.feed(msg.arbitration_id, bytes(msg.data), t_rx)

    def _close(self) -> None:
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None


# ------------------------------------------------------------------------------------------ registry

_REGISTRY: dict[str, str | type[Source]] = {
    "serial": f"{__name__}:SerialSource",
    "file": f"{__name__}:FileSource",
    "sim": f"{__name__}:SimSource",
    "can": f"{__name__}:CanSource",
}


def register_backend(scheme: str, target: str | type[Source]) -> None:
    """Add a backend: ``target`` is a Source subclass or ``"module:Class"`` (imported on first use)."""
    _REGISTRY[scheme] = target


def _backend(scheme: str) -> type[Source]:
    target = _REGISTRY[scheme]
    if isinstance(target, str):
        mod, _, name = target.partition(":")
        target = getattr(importlib.import_module(mod), name)
        _REGISTRY[scheme] = target
    return target


def scheme_of(url: str) -> str:
    """The backend a URL selects (see ``ACCEPTED``); ValueError for an unknown scheme."""
    if not url:
        raise _bad("empty source URL")
    head, sep, _ = url.partition(":")
    if sep and "/" not in head and len(head) > 1:
        scheme = head.lower()
        if scheme in PYSERIAL_SCHEMES:
            return "serial"
        if scheme in _REGISTRY:
            return scheme
        raise _bad(f"unknown source scheme {scheme!r} in {url!r}")
    if url.endswith(".bin") or os.path.isfile(url):
        return "file"
    return "serial"


def open_source(url: str, **options: Any) -> Source:
    """Open the source ``url`` names (grammar in ``ACCEPTED``); unknown options raise ValueError."""
    scheme = scheme_of(url)
    cls = _backend(scheme)
    allowed = set(cls.OPTIONS) | set(Source.COMMON_OPTIONS)
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise _bad(f"unknown option(s) {unknown} for a {scheme} source (accepted: {sorted(allowed)})")
    return cls(url, **options)


# -------------------------------------------------------------------------------------- vimu-mav dump

def _num(x: float) -> float | None:
    return None if x != x else x                      # JSON has no NaN


def sample_json(s: ImuSample) -> dict[str, Any]:
    """The ``dump --json`` object of one sample."""
    return {"imu": s.imu, "seq": s.seq, "t_us": s.t_us,
            "acc_mps2": [_num(v) for v in s.acc_mps2], "gyr_rads": [_num(v) for v in s.gyr_rads],
            "mag_ut": [_num(v) for v in s.mag_ut], "flags": s.flags, "temp_c": _num(s.temp_c),
            "calib_stat": s.calib_stat, "t_host_s": s.t_host_s}


def sample_line(s: ImuSample) -> str:
    """The plain ``dump`` line of one sample (sensor axes, SI units)."""
    a, g, m = s.acc_mps2, s.gyr_rads, s.mag_ut
    th = "" if s.t_host_s is None else f" host {s.t_host_s:.6f}"
    return (f"imu {s.imu} seq {s.seq:5d} t_us {s.t_us:12d} acc_mps2 {a[0]:+8.3f} {a[1]:+8.3f} {a[2]:+8.3f}"
            f" gyr_rads {g[0]:+8.4f} {g[1]:+8.4f} {g[2]:+8.4f} mag_ut {m[0]:+7.2f} {m[1]:+7.2f} {m[2]:+7.2f}"
            f" temp_c {s.temp_c:4.0f} calib {s.calib_stat:02x} flags {s.flags:02x}{th}")


def summary(src: Source, samples: int) -> dict[str, Any]:
    """The last ``dump`` line: link counters, transport statistics."""
    d = src.counters.as_dict()
    d["samples"] = samples
    st = src.stats.as_dict()
    if src.clock is not None:
        st["clock_skew_ppm"] = round(src.clock.skew_ppm, 3)
        st["clock_resets"] = src.clock.resets
    d["sources"] = st
    return d


class _Stop:
    """SIGINT / SIGTERM set a flag that the dump loop checks between reads (output stays consistent)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        self.signum = signum

    def __enter__(self) -> "_Stop":
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def main_dump(args: Any) -> int:
    """``vimu-mav dump SOURCE [--count N] [--json] [--timeout S]``; 130 after SIGINT, 143 after SIGTERM."""
    out = sys.stdout
    n = 0
    try:
        src = open_source(args.source)
    except (ValueError, OSError) as e:
        print(f"vimu-mav dump: {e}", file=sys.stderr)
        return 2
    stop = _Stop()
    try:
        with src, stop:
            last = time.monotonic()
            while stop.signum is None and not (args.count and n >= args.count):
                events = src.read(0.1)
                now = time.monotonic()
                if events:
                    last = now
                for ev in events:
                    if isinstance(ev, ImuSample):
                        out.write((json.dumps(sample_json(ev)) if args.json else sample_line(ev)) + "\n")
                        n += 1
                        if args.count and n >= args.count:
                            break
                    elif not args.json and isinstance(ev, (BoardStatus, BoardLog)):
                        out.write(f"# {ev}\n")
                out.flush()
                if src.eof or (args.timeout and now - last >= args.timeout):
                    break
            summ = summary(src, n)
            out.write((json.dumps({"summary": summ}) if args.json else f"# summary {json.dumps(summ)}") + "\n")
            out.flush()
    except BrokenPipeError:
        # the reader went away (| head): stop quietly, and keep the interpreter's final flush quiet too
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, out.fileno())
        return 0
    return 0 if stop.signum is None else 128 + stop.signum
