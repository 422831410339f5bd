"""tlog: writer/reader round trip, crash and truncation, corruption, rotation, lossless board bodies,
third-party autopilot tlogs (the corrupt one included)."""
from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import math  # noqa: E402
import random  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import textwrap  # noqa: E402
from collections import Counter  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402

from vimu_mav import protocol  # noqa: E402
from vimu_mav.samples import BodyImuSample, ImuConfigStatus, RawCounts  # noqa: E402
from vimu_mav.tlog import (TUNNEL_PAYLOAD_BOARD, AutopilotTlogStats, ReferenceAttitude, TlogReader,  # noqa: E402
                           TlogWriter, board_bodies, board_wire, encode_event_body, pack_records,
                           read_autopilot_tlog, unpack_records)

PUBLIC = Path(__file__).resolve().parents[1].parent / "shared" / "tlogs-public"


def packets(n: int, seed: int = 0) -> list[bytes]:
    """A mix of MAVLink 2 packets of different lengths."""
    rnd = random.Random(seed)
    mav = M.MAVLink(None, 1, 1)
    out = []
    for i in range(n):
        k = i % 3
        if k == 0:
            m = M.MAVLink_attitude_message(i, rnd.random(), rnd.random(), rnd.random(), 0, 0, 0)
        elif k == 1:
            m = M.MAVLink_statustext_message(6, f"text {i}".encode())
        else:
            m = M.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3)
        out.append(m.pack(mav))
        mav.seq = (mav.seq + 1) % 256
    return out


def test_round_trip_exact_bytes_and_timestamps(tmp_path):
    pk = packets(500)
    with TlogWriter(tmp_path / "a.tlog") as w:
        for i, p in enumerate(pk):
            w.write(p, t_us=1_700_000_000_000_000 + i * 1234)
    raw = (tmp_path / "a.tlog").read_bytes()
    assert len(raw) == sum(8 + len(p) for p in pk)
    assert raw[:8] == (1_700_000_000_000_000).to_bytes(8, "big")          # big-endian µs prefix
    got = list(TlogReader(tmp_path / "a.tlog"))
    assert [ts for ts, _ in got] == [1_700_000_000_000_000 + i * 1234 for i in range(500)]
    assert [bytes(m.get_msgbuf()) for _, m in got] == pk


def test_readable_by_pymavlink_mavutil(tmp_path):
    from pymavlink import mavutil
    pk = packets(60)
    with TlogWriter(tmp_path / "a.tlog") as w:
        for i, p in enumerate(pk):
            w.write(p, t_us=1_700_000_000_000_000 + i * 10_000)
    m = mavutil.mavlink_connection(str(tmp_path / "a.tlog"))
    n = 0
    while (x := m.recv_match()) is not None:
        if x.get_type() != "BAD_DATA":
            n += 1
            last = x
    assert n == 60 and last._timestamp == pytest.approx(1_700_000_000.59, abs=1e-6)


def test_truncated_file_reads_up_to_the_cut(tmp_path):
    pk = packets(100)
    with TlogWriter(tmp_path / "a.tlog") as w:
        for i, p in enumerate(pk):
            w.write(p, t_us=1000 + i)
    raw = (tmp_path / "a.tlog").read_bytes()
    for cut in (len(raw) - 1, len(raw) - len(pk[-1]) - 3, len(raw) - len(pk[-1]) - 8, 7):
        (tmp_path / "b.tlog").write_bytes(raw[:cut])
        r = TlogReader(tmp_path / "b.tlog")
        got = [bytes(m.get_msgbuf()) for _, m in r]
        whole = 0
        size = 0
        for p in pk:
            if size + 8 + len(p) > cut:
                break
            size += 8 + len(p)
            whole += 1
        assert got == pk[:whole]
        assert r.counters.bad == 0 and r.counters.truncated_tail == cut - size


def test_corruption_in_the_middle_is_skipped(tmp_path):
    pk = packets(300, seed=3)
    with TlogWriter(tmp_path / "a.tlog") as w:
        for i, p in enumerate(pk):
            w.write(p, t_us=1_600_000_000_000_000 + i * 1000)
    raw = bytearray((tmp_path / "a.tlog").read_bytes())
    rnd = random.Random(1)
    for _ in range(10):                      # flip bytes inside 10 records
        raw[rnd.randrange(len(raw))] ^= 0x5A
    raw[4000:4000] = bytes(rnd.randrange(256) for _ in range(97))   # and splice in garbage
    (tmp_path / "c.tlog").write_bytes(raw)
    r = TlogReader(tmp_path / "c.tlog")
    got = {bytes(m.get_msgbuf()) for _, m in r}
    assert len(got & set(pk)) >= 300 - 10 - 2
    assert r.counters.bad >= 1 and r.counters.skipped_bytes >= 97


def test_clock_step_mid_file_is_followed(tmp_path):
    """A Raspberry Pi without RTC logs from 1970 (or fake-hwclock) until NTP steps the clock by years."""
    pk = packets(200)
    ts = [1_000_000 + i * 1000 if i < 100 else 1_700_000_000_000_000 + i * 1000 for i in range(200)]
    with TlogWriter(tmp_path / "a.tlog") as w:
        for t, p in zip(ts, pk):
            w.write(p, t_us=t)
    assert [t for t, _ in TlogReader(tmp_path / "a.tlog")] == ts
    raw = bytearray((tmp_path / "a.tlog").read_bytes())
    cut = sum(8 + len(p) for p in pk[:100])
    raw[cut + 8 + 3] ^= 0xFF              # damage the first record after the step
    (tmp_path / "b.tlog").write_bytes(raw)
    got = [t for t, _ in TlogReader(tmp_path / "b.tlog")]
    assert got == ts[:100] + ts[101:]


def test_rotation_by_size_and_by_time(tmp_path):
    pk = packets(400)
    w = TlogWriter(tmp_path / "run.tlog", rotate_bytes=4000)
    for i, p in enumerate(pk):
        w.write(p, t_us=10_000 + i * 1000)
    w.close()
    assert len(w.paths) > 3 and w.paths[0] == tmp_path / "run.tlog" and w.paths[1] == tmp_path / "run.1.tlog"
    assert all(p.stat().st_size <= 4000 for p in w.paths)
    assert [bytes(m.get_msgbuf()) for _, m in TlogReader(w.paths)] == pk
    w = TlogWriter(tmp_path / "t.tlog", rotate_s=0.1)
    for i, p in enumerate(pk):
        w.write(p, t_us=10_000 + i * 1000)          # 0.4 s of timestamps
    w.close()
    assert len(w.paths) == 4
    for p in w.paths:
        ts = [t for t, _ in TlogReader(p)]
        assert ts[-1] - ts[0] < 100_000
    assert len(list(TlogReader(w.paths))) == 400


def test_a_crash_leaves_a_readable_file_up_to_the_last_flush(tmp_path):
    script = tmp_path / "crash.py"
    script.write_text(textwrap.dedent(f"""
        import os, sys
        os.environ["MAVLINK20"] = "1"
        sys.path.insert(0, {str(Path(__file__).resolve().parents[1])!r})
        from pymavlink.dialects.v20 import ardupilotmega as M
        from vimu_mav.tlog import TlogWriter
        w = TlogWriter({str(tmp_path / 'crash.tlog')!r}, flush_interval_s=3600, fsync_interval_s=None)
        mav = M.MAVLink(None, 1, 1)
        for i in range(200):
            w.write(M.MAVLink_attitude_message(i, 0, 0, 0, 0, 0, 0).pack(mav), t_us=1000 + i)
            if i == 149:
                w.flush()
        print("ready", flush=True)
        sys.stdin.readline()
    """))
    proc = subprocess.Popen([sys.executable, str(script)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    got = [m.time_boot_ms for _, m in TlogReader(tmp_path / "crash.tlog")]
    assert got[:150] == list(range(150)) and len(got) < 200


def _board_session() -> list[bytes]:
    st = protocol.encode_status(0, 100, 0x0102, 7, [ImuConfigStatus(12, 1, 0, 0, 0, 15, 5, 0, 0, 0, 100)] * 2)
    bodies = [st]
    rnd = random.Random(5)
    for i in range(300):
        for k in range(2):
            v = lambda: rnd.randrange(-32768, 32768)  # noqa: E731
            q = (v(), v(), v(), v()) if k == 1 else None
            raw = RawCounts((v(), v(), v()), (v(), v(), v()), (v(), v(), v()), rnd.randrange(-128, 128),
                            rnd.randrange(256), rnd.randrange(256), rnd.randrange(256) & 0x7F, q)
            bodies.append(protocol.encode_imu(k, i, (0xFFFF0000 + i * 10_000) & 0xFFFFFFFF, raw))
    bodies.append(protocol.encode_log(1, 5, "hello"))
    return bodies


def test_board_bodies_round_trip_losslessly_through_the_decoder(tmp_path):
    bodies = _board_session()
    live = protocol.StreamDecoder()
    events = live.feed(b"".join(protocol.frame(b) for b in bodies), 1.0)
    with TlogWriter(tmp_path / "s.tlog") as w:
        # interleave with ordinary packets, as the service does
        for j, ev in enumerate(events):
            w.write_board_event(ev, t_us=2_000_000 + j // 3)
            if j % 50 == 0:
                w.write(packets(1)[0], t_us=2_000_000 + j // 3)
    assert [b for _, b in board_bodies(tmp_path / "s.tlog")] == [encode_event_body(e) for e in events]
    assert [b for _, b in board_bodies(tmp_path / "s.tlog")] == bodies
    replay = protocol.StreamDecoder()
    again = [e for t, chunk in board_wire(tmp_path / "s.tlog") for e in replay.feed(chunk, t)]
    strip = lambda e: e.__class__(**{**{f: getattr(e, f) for f in e.__slots__}, "t_host_s": None})  # noqa: E731
    assert [strip(e) for e in again] == [strip(e) for e in events]
    assert replay.counters.errors == 0
    tunnels = [m for _, m in TlogReader(tmp_path / "s.tlog") if m.get_type() == "TUNNEL"]
    assert {m.payload_type for m in tunnels} == {TUNNEL_PAYLOAD_BOARD}
    assert len(tunnels) < len(bodies) / 2         # several bodies share one TUNNEL


def test_records_pack_and_long_bodies_truncate():
    assert unpack_records(pack_records([b"abc", b"", b"x" * 200])) == [b"abc"]  # empty ends the list
    assert unpack_records(pack_records([b"abc", b"x" * 200])) == [b"abc", b"x" * 127]


# --------------------------------------------------------------------------------------------- third party

PUBLIC_FILES = sorted(PUBLIC.glob("*.tlog")) if PUBLIC.exists() else []


@pytest.mark.skipif(not PUBLIC_FILES, reason="../shared/tlogs-public not present")
@pytest.mark.parametrize("path", PUBLIC_FILES, ids=lambda p: p.name)
def test_public_tlogs_read_without_error(path):
    r = TlogReader(path)
    types = Counter(m.get_type() for _, m in r)
    assert types["HEARTBEAT"] > 0 and types["ATTITUDE"] > 0
    st = AutopilotTlogStats()
    items = list(read_autopilot_tlog(path, stats=st))
    imus = [x for _, x in items if isinstance(x, BodyImuSample)]
    atts = [x for _, x in items if isinstance(x, ReferenceAttitude)]
    assert imus and atts and st.autopilot is not None and st.autopilot[1] == 1
    # units: the median specific force of an autopilot sitting mostly still is about 1 g
    mags = sorted(math.dist((0, 0, 0), s.acc_mps2) for s in imus)
    assert mags[len(mags) // 2] == pytest.approx(9.81, abs=0.6)
    # t_us monotonic per IMU across reboots
    for k in {s.imu for s in imus}:
        ts = [s.t_us for s in imus if s.imu == k]
        assert all(b >= a for a, b in zip(ts, ts[1:]))


@pytest.mark.skipif(not (PUBLIC / "ardusub_2023-04-18_baddata.tlog").exists(), reason="fixture missing")
def test_corrupt_public_tlog_matches_pymavlink_message_count():
    from pymavlink import mavutil
    path = PUBLIC / "ardusub_2023-04-18_baddata.tlog"
    r = TlogReader(path)
    ours = Counter(m.get_type() for _, m in r)
    m = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    theirs: Counter = Counter()
    while (x := m.recv_match()) is not None:
        theirs[x.get_type()] += 1
    bad = theirs.pop("BAD_DATA")
    assert bad > 1000 and r.counters.bad > 1000
    assert sum(ours.values()) >= sum(theirs.values())
    assert ours["ATTITUDE"] == theirs["ATTITUDE"] and ours["RAW_IMU"] == theirs["RAW_IMU"]


@pytest.mark.skipif(not (PUBLIC / "dronekit_flight.tlog").exists(), reason="fixture missing")
def test_two_imu_streams_of_the_real_flight_and_identity_filtering():
    st = AutopilotTlogStats()
    imus = [x for _, x in read_autopilot_tlog(PUBLIC / "dronekit_flight.tlog", stats=st) if isinstance(x, BodyImuSample)]
    assert st.sources == {0: "RAW_IMU", 1: "SCALED_IMU2"} and min(st.samples.values()) > 1000
    # body FRD: at rest z points down, so specific force z ≈ -g
    z = sorted(s.acc_mps2[2] for s in imus)
    assert z[len(z) // 2] == pytest.approx(-9.81, abs=0.6)
    # the companion (1:194) and the GCS of ardusub_small are not taken for the autopilot
    st2 = AutopilotTlogStats()
    list(read_autopilot_tlog(PUBLIC / "ardusub_small.tlog", stats=st2))
    assert st2.autopilot == (1, 1) and st2.zero_skipped > 0          # SCALED_IMU2 all zeros there


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 5000), st.binary(min_size=1, max_size=30)), max_size=5),
       st.integers(0, 6000))
def test_reader_property_never_raises_and_keeps_intact_records(tmp_path_factory, damage, cut):
    pk = packets(80, seed=9)
    recs = [(1_650_000_000_000_000 + i * 20_000).to_bytes(8, "big") + p for i, p in enumerate(pk)]
    raw = bytearray(b"".join(recs))
    bounds, pos = [], 0
    for r in recs:
        bounds.append((pos, pos + len(r)))
        pos += len(r)
    hit = set()
    for at, junk in damage:
        at = min(at, len(raw) - 1)
        end = min(len(raw), at + len(junk))
        raw[at:end] = junk[:end - at]
        hit |= {k for k, (a, b) in enumerate(bounds) if a < end and at < b}
    cut = min(cut, len(raw))
    hit |= {k for k, (a, b) in enumerate(bounds) if b > cut}
    path = tmp_path_factory.mktemp("prop") / "x.tlog"
    path.write_bytes(bytes(raw[:cut]))
    got = [bytes(m.get_msgbuf()) for _, m in TlogReader(path)]
    intact = [pk[k] for k in range(len(pk)) if k not in hit]
    assert [p for p in got if p in intact] == intact
