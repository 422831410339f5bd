"""Sources through real transports: a pseudo-terminal with pyserial (incl. unplug/replug), python-can's
virtual bus, capture files, the in-process simulator, and the URL grammar."""
from __future__ import annotations

import errno
import os
import threading
import time
import tty
import uuid

import pytest

from vimu_mav import protocol as P
from vimu_mav.canbus import body_to_can
from vimu_mav.samples import BoardStatus, ImuConfigStatus, ImuSample, RawCounts
from vimu_mav.sources import (ACCEPTED, CanSource, FileSource, SerialSource, Source, SourceError,
                              open_source, scheme_of)

CFG = ImuConfigStatus(8, 0, 0x0D, 0x38, 0x6D, 0x0F, 5, 0, 0, 0, 100)
BOOT = 0x5A5A


def body(seq: int, imu: int = 0) -> bytes:
    r = RawCounts((seq % 500, -seq % 300, 981), (10, 20, 30), (imu, 2, 3), 25, 0xFF, 0x05, 0x01)
    return P.encode_imu(imu, seq & 0xFFFF, (1000 + seq * 10_000) & 0xFFFFFFFF, r)


def status(seq: int, t_us: int = 0, boot: int = BOOT) -> bytes:
    return P.encode_status(seq, t_us, 0x0102, boot, [CFG, CFG])


def read_samples(src: Source, n: int, limit_s: float = 10.0) -> list[ImuSample]:
    """Read until at least ``n`` samples arrived (the limit only stops a broken test; not asserted on)."""
    out: list[ImuSample] = []
    end = time.monotonic() + limit_s
    while len(out) < n and time.monotonic() < end and not src.eof:
        out += [e for e in src.read(0.2) if isinstance(e, ImuSample)]
    return out


# ------------------------------------------------------------------------------------------ serial/pty

class Board:
    """Writes frames on the master side of a pty, like the board's UART, in a thread.

    The master is non-blocking. ``lossless``: a frame that does not fit waits (flow control, so a slow
    test machine cannot drop frames); otherwise it is lost as on a UART whose host is gone. Unplugged,
    the board keeps sampling and counting ``seq``.
    """

    def __init__(self, lossless: bool = False, frames=None) -> None:
        self.lossless = lossless
        self.frames = frames           # an iterator of framed wire bytes (e.g. the simulator's)
        self.pending: bytes | None = None
        self.master = -1
        self.slave = -1
        self.seq = 0
        self.sent = 0
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.running = threading.Event()   # cleared: the board waits (powered, not yet sending)
        self.running.set()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def plug(self) -> str:
        m, s = os.openpty()
        tty.setraw(s)                  # raw before pyserial opens it: no echo, no CR/LF translation
        os.set_blocking(m, False)
        with self.lock:
            self.master, self.slave = m, s
        return os.ttyname(s)

    def unplug(self) -> None:
        with self.lock:
            os.close(self.master)
            os.close(self.slave)
            self.master = self.slave = -1

    def _run(self) -> None:
        while not self.stop.is_set():
            if not self.running.wait(0.05):
                continue
            advance = True
            with self.lock:
                if self.master >= 0:
                    if self.frames is not None:
                        data = self.pending or next(self.frames, b"")
                        self.pending = data if self.lossless else None
                    else:
                        data = P.frame(body(self.seq))
                        if self.seq % 100 == 0:
                            data = P.frame(status(self.seq // 100)) + data
                    try:
                        n = os.write(self.master, data)
                        if n < len(data):              # a partial write: finish it (never split a frame)
                            os.set_blocking(self.master, True)
                            os.write(self.master, data[n:])
                            os.set_blocking(self.master, False)
                        self.sent += 1
                        self.pending = None
                    except OSError as e:
                        if e.errno not in (errno.EAGAIN, errno.EIO):
                            raise
                        advance = not self.lossless    # lossless: retry the same seq after the sleep
                if advance:
                    self.seq += 1          # the board keeps sampling while unplugged
            time.sleep(0.001)

    def __enter__(self) -> "Board":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(5)
        if self.master >= 0:
            self.unplug()


def test_serial_through_a_real_pty():
    with Board(lossless=True) as board:
        path = board.plug()
        with open_source(path) as src:
            assert isinstance(src, SerialSource) and src.baudrate == 921600
            ss = read_samples(src, 200)
        assert len(ss) >= 200
        seqs = [s.seq for s in ss]
        assert seqs == list(range(seqs[0], seqs[0] + len(ss)))      # consecutive, nothing lost
        assert src.counters.errors <= 1                              # at most the frame cut at open
        hosts = [s.t_host_s for s in ss]
        assert all(h is not None for h in hosts) and all(b >= a for a, b in zip(hosts, hosts[1:]))
        assert src.stats.opens == 1 and src.stats.reopens == 0 and src.closed


def test_simulator_over_a_real_pty_decodes_like_the_capture():
    sim = pytest.importorskip("vimu_mav.sim")
    cfg = sim.SimConfig(scenario="static", duration_s=1.0, seed=8, n_imu=2, full=True)
    wire = [b for _, b in sim.BoardSim(cfg).wire()]
    ref = [e for e in P.decode_all(b"".join(wire))[0] if isinstance(e, ImuSample)]
    board = Board(lossless=True, frames=iter(wire))
    board.running.clear()
    with board:
        path = board.plug()
        with open_source(f"serial:{path}?baud=1000000") as src:
            board.running.set()            # pyserial flushes the input at open: start sending after it
            ss = read_samples(src, len(ref))
    key = lambda s: (s.imu, s.seq, s.t_us, s.raw, s.quat)           # noqa: E731
    assert [key(s) for s in ss] == [key(s) for s in ref]
    assert src.counters.errors == 0 and src.counters.status_frames >= 1


def test_serial_wait_for_a_device_that_appears_later(tmp_path):
    link = tmp_path / "late"
    with Board() as board:
        src = open_source(str(link), wait=True, backoff_s=0.01, backoff_max_s=0.05)
        try:
            assert src.read(0.1) == [] and src.stats.open_failures >= 1
            link.symlink_to(board.plug())
            ss = read_samples(src, 20)
        finally:
            src.close()
    assert len(ss) >= 20
    assert src.stats.opens == 1 and src.stats.reopens == 0 and src.stats.disconnects == 0


def test_serial_reopens_after_the_port_vanishes(tmp_path):
    link = tmp_path / "board"
    with Board() as board:
        link.symlink_to(board.plug())
        src = open_source(str(link), backoff_s=0.01, backoff_max_s=0.1)
        try:
            before = read_samples(src, 100)
            assert len(before) >= 100
            # USB unplugged: the device disappears; the next reads see the error and then no device
            board.unplug()
            link.unlink()
            gone = [e for _ in range(5) for e in src.read(0.05) if isinstance(e, ImuSample)]
            assert src.stats.disconnects == 1 and src.stats.reopens == 0
            assert src.stats.open_failures >= 1                      # it kept trying, without raising
            # plugged in again: a new pty at the same path
            link.symlink_to(board.plug())
            after = read_samples(src, 100)
        finally:
            src.close()
    assert len(after) >= 100
    st = src.stats
    assert st.reopens == 1 and st.disconnects == 1 and st.disconnected_s > 0.0
    got = before + gone + after
    seqs = [s.seq for s in got]
    assert all(b > a for a, b in zip(seqs, seqs[1:]))                # decoding resumed in order
    lost = src.counters.imu[0].lost
    assert lost == seqs[-1] - seqs[0] + 1 - len(got)                 # the gap is counted exactly
    assert lost > 0
    assert src.counters.board_resets == 0


def test_serial_tty_descriptor_for_a_callers_select():
    """A tty port gives its descriptor: select on it says when ``read(0)`` has data, and ``read(0)`` never
    waits; a pyserial URL has none (the loop falls back to reads with a timeout)."""
    import select
    with Board(lossless=True) as board:
        board.running.clear()
        path = board.plug()
        with open_source(path) as src:
            fd = src.fileno()
            assert isinstance(fd, int)
            assert src.read(0.0) == []                        # nothing buffered: returns at once
            board.running.set()
            got: list[ImuSample] = []
            end = time.monotonic() + 10
            while len(got) < 50 and time.monotonic() < end:
                r, _, _ = select.select([fd], [], [], 1.0)
                if r:
                    got += [e for e in src.read(0.0) if isinstance(e, ImuSample)]
            assert len(got) >= 50
            seqs = [x.seq for x in got]
            assert seqs == list(range(seqs[0], seqs[0] + len(got)))
        assert src.fileno() is None                           # closed
    with open_source("loop://") as s:
        assert s.fileno() is None


def test_with_host_time_is_dataclasses_replace():
    """The clock mapping's fast copy gives exactly what ``dataclasses.replace`` gives, for every event kind."""
    import dataclasses

    from vimu_mav.sources import with_host_time
    sim = pytest.importorskip("vimu_mav.sim")
    wire = b"".join(b for _, b in sim.BoardSim(sim.SimConfig(scenario="static", duration_s=1.5, seed=2,
                                                             full=True)).wire())
    events = P.decode_all(wire)[0] + [P.decode_all(P.frame(P.encode_log(1, 5, "hello")))[0][0]]
    assert {type(e) for e in events} >= {ImuSample, BoardStatus}
    for ev in events:
        got = with_host_time(ev, 123.25)
        want = dataclasses.replace(ev, t_host_s=123.25)
        assert type(got) is type(want) and repr(got) == repr(want)
        assert got.t_host_s == 123.25 and ev.t_host_s is None          # the original is left alone


def test_serial_url_options_and_pyserial_urls():
    with open_source("serial:loop://?baud=115200") as s:
        assert s.baudrate == 115200 and s._port.baudrate == 115200
        frames = b"".join(P.frame(body(i)) for i in range(20))
        s._port.write(frames)
        ss = read_samples(s, 20)
    assert [x.seq for x in ss] == list(range(20))
    with open_source("loop://", baudrate=57600) as s:
        assert s.baudrate == 57600
    with pytest.raises(ValueError, match="accepted sources"):
        open_source("serial:loop://?parity=E")
    with pytest.raises(ValueError, match="unknown option"):
        open_source("loop://", bitrate=5)


def test_missing_serial_device_raises_or_waits(tmp_path):
    missing = str(tmp_path / "ttyNONE")
    with pytest.raises(SourceError):
        open_source(missing)
    with open_source(missing, wait=True, backoff_s=0.01, backoff_max_s=0.02) as s:
        assert s.read(0.1) == [] and s.stats.open_failures >= 1 and s.stats.opens == 0


# ----------------------------------------------------------------------------------------------- CAN

def test_can_through_python_can_virtual_bus():
    can = pytest.importorskip("can")
    channel = f"vimu-test-{uuid.uuid4().hex}"
    with open_source(f"can://virtual/{channel}") as src, \
            can.Bus(interface="virtual", channel=channel) as board:
        assert isinstance(src, CanSource)
        bodies = [status(0)] + [body(i, imu) for i in range(50) for imu in (0, 1)]
        for b in bodies:
            for arb, data in body_to_can(b):
                board.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        board.send(can.Message(arbitration_id=0x18DAF110, data=b"\x01", is_extended_id=True))   # not ours
        ss = read_samples(src, 100)
    assert len(ss) == 100                                            # and no more
    assert [(s.imu, s.seq) for s in ss] == [(imu, i) for i in range(50) for imu in (0, 1)]
    serial = [e for e in P.decode_all(b"".join(P.frame(b) for b in bodies))[0] if isinstance(e, ImuSample)]
    assert [(s.acc_mps2, s.gyr_rads, s.t_us) for s in ss] == [(s.acc_mps2, s.gyr_rads, s.t_us) for s in serial]
    assert all(s.t_host_s is not None for s in ss)
    c = src.counters
    assert c.imu[0].frames == 50 and c.imu[1].frames == 50 and c.errors == 0 and c.imu[0].incomplete == 0
    assert src.closed


def test_can_url_grammar():
    with pytest.raises(ValueError, match="interface and a channel"):
        open_source("can://virtual")
    with pytest.raises(ValueError, match="accepted sources"):
        open_source("can://virtual/x?speed=1")


# ------------------------------------------------------------------------------------------- capture

def test_capture_file_replays_exactly(tmp_path):
    wire = P.frame(status(0)) + b"".join(P.frame(body(i, i % 2)) for i in range(300)) + b"\x13\x37\x00"
    path = tmp_path / "session.bin"
    path.write_bytes(wire)
    ref_events, ref_counters = P.decode_all(wire)
    for url in (str(path), f"file:{path}"):
        with open_source(url, chunk=1000) as src:
            assert isinstance(src, FileSource)
            events = list(src)
            assert src.eof and src.stats.eof
        assert events == ref_events                      # no receive times: t_host_s stays None
        assert src.counters == ref_counters and src.counters.cobs_errors + src.counters.crc_errors == 1
        assert src.read(0.0) == [] if not src.closed else True


def test_missing_capture_raises(tmp_path):
    with pytest.raises(SourceError):
        open_source(f"file:{tmp_path / 'nothing.bin'}")


# ----------------------------------------------------------------------------------------------- sim

def test_sim_source_is_deterministic_and_complete():
    pytest.importorskip("vimu_mav.sim")
    url = "sim://static?seed=4&duration=2&imus=2&rate=100&realtime=0"
    with open_source(url) as a:
        ea = list(a)
    with open_source(url) as b:
        eb = list(b)
    assert ea == eb
    ss = [e for e in ea if isinstance(e, ImuSample)]
    assert {s.imu for s in ss} == {0, 1} and len(ss) >= 380
    assert a.counters.errors == 0 and a.counters.imu[0].lost == 0
    for k in (0, 1):
        th = [s.t_host_s for s in ss if s.imu == k]
        assert all(y > x for x, y in zip(th, th[1:]))


def test_sim_source_board_reset_rebases_the_clock():
    pytest.importorskip("vimu_mav.sim")
    with open_source("sim://static?seed=2&duration=4&realtime=0&fault=link:reset:1.5:2") as src:
        ev = list(src)
    assert src.counters.board_resets == 1 and src.clock.rebases == 1
    ss = [e for e in ev if isinstance(e, ImuSample)]
    for k in (0, 1):
        mine = [s for s in ss if s.imu == k]
        assert all(b.t_us > a.t_us for a, b in zip(mine, mine[1:]))
        assert all(b.t_host_s >= a.t_host_s for a, b in zip(mine, mine[1:]))
    # after the reboot the mapped host time follows the simulator's true time again (0.3 s gap)
    sts = [e for e in ev if isinstance(e, BoardStatus)]
    assert len({s.boot_id for s in sts}) == 2


def test_sim_source_realtime_uses_host_receive_times():
    pytest.importorskip("vimu_mav.sim")
    t0 = time.monotonic()
    with open_source("sim://static?seed=1&duration=0.3&realtime=1") as src:
        ss = [e for e in src if isinstance(e, ImuSample)]
    t1 = time.monotonic()
    assert len(ss) >= 50
    assert all(t0 - 0.01 <= s.t_host_s <= t1 for s in ss)


def test_sim_url_grammar():
    with pytest.raises(ValueError, match="accepted sources"):
        open_source("sim://static?speed=3")
    with pytest.raises(ValueError, match="bad value"):
        open_source("sim://static?seed=abc")
    with pytest.raises(ValueError, match="bad value"):
        open_source("sim://static?realtime=maybe")
    with open_source("sim://static?rate=400&realtime=0") as src:      # the chips at their 100 Hz
        assert src.config.chip_odr_hz == 100.0
    with open_source("sim://static?rate=400&odr=400&realtime=0") as src:
        assert src.config.chip_odr_hz == 400.0 and src.config.rate_hz == 400.0
    with pytest.raises(ValueError, match="odr_hz"):
        open_source("sim://static?odr=5000&realtime=0")


# ------------------------------------------------------------------------------------------- grammar

@pytest.mark.parametrize("url, scheme", [
    ("/dev/ttyACM0", "serial"), ("serial:/dev/ttyUSB0?baud=1000000", "serial"), ("loop://", "serial"),
    ("socket://127.0.0.1:5760", "serial"), ("can://socketcan/can0", "can"), ("sim://flight?seed=3", "sim"),
    ("file:/tmp/x", "file"), ("capture.bin", "file"),
])
def test_scheme_of(url, scheme):
    assert scheme_of(url) == scheme


@pytest.mark.parametrize("url", ["http://example.com/x", "udp://:14550", "", "tlog:foo"])
def test_unknown_schemes_are_rejected_with_the_grammar(url):
    with pytest.raises(ValueError) as e:
        open_source(url)
    assert "accepted sources" in str(e.value) and "can://INTERFACE/CHANNEL" in str(e.value)
    assert "sim://SCENARIO" in ACCEPTED


def test_close_is_idempotent_and_read_after_close_fails(tmp_path):
    p = tmp_path / "c.bin"
    p.write_bytes(P.frame(body(0)))
    src = open_source(str(p))
    src.close()
    src.close()
    assert src.closed
    with pytest.raises(ValueError):
        src.read(0)
