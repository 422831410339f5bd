"""CAN mapping (protocol.md § CAN): encoder layouts, sample rebuilding, counters, equality with serial."""
from __future__ import annotations

import math
import random
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from vimu_mav import protocol as P
from vimu_mav.canbus import (CAN_ACC, CAN_GYR, CAN_MAG, CAN_QUAT, CAN_STATUS, CanDecoder,
                             body_to_can, can_id, quat_w)
from vimu_mav.samples import BoardStatus, ImuConfigStatus, ImuSample, RawCounts, SampleFlags

MAG_NEW = int(SampleFlags.MAG_NEW)
QV = int(SampleFlags.QUAT_VALID)


def cfg(**kw) -> ImuConfigStatus:
    d = dict(opr_mode=0x0C, unit_sel=0, acc_config=0x0D, gyr_config0=0x38, mag_config=0x6D, st_result=0x0F,
             sys_status=5, sys_err=0, i2c_err_count=513, frames_dropped=0, rate_hz=100)
    d.update(kw)
    return ImuConfigStatus(**d)


def raw(k: int, flags: int = 0, quat=None) -> RawCounts:
    return RawCounts((100 + k, -200, 981 - k), (-320 + k, 48, 7), (16 * k, -5, 3), 23 + k % 3, 0xE4,
                     (1 << 4) | 5, flags, quat)


def feed_all(dec: CanDecoder, frames) -> list:
    out = []
    for arb, data in frames:
        out += dec.feed(arb, data)
    return out


def test_ids():
    assert can_id(0, CAN_GYR) == 0x100 and can_id(1, CAN_ACC) == 0x111 and can_id(7, CAN_STATUS) == 0x17F


def test_imu_raw_layout():
    body = P.encode_imu(1, 0x1234, 0xDEADBEEF, raw(2, flags=MAG_NEW | int(SampleFlags.STALE)))
    frames = body_to_can(body)
    assert [a for a, _ in frames] == [0x110, 0x111, 0x112, 0x114]         # GYR ACC TIME MAG, id order
    assert all(len(d) == 8 for _, d in frames)
    assert struct.unpack("<3hH", frames[0][1]) == (32, -5, 3, 0x1234)
    assert struct.unpack("<3hH", frames[1][1]) == (102, -200, 979, 0x1234)
    assert struct.unpack("<HIBB", frames[2][1]) == (0x1234, 0xDEADBEEF, 0xE4, MAG_NEW | 0x08)
    assert struct.unpack("<3hH", frames[3][1]) == (-318, 48, 7, 0x1234)


def test_no_mag_frame_without_mag_new():
    assert [a for a, _ in body_to_can(P.encode_imu(0, 1, 2, raw(0)))] == [0x100, 0x101, 0x102]


@pytest.mark.parametrize("q", [(8192, 8192, -8192, 8192), (-8192, 8192, -8192, 8192), (-16384, 0, 0, 0),
                               (-32768, -32768, 0, 0)])
def test_quat_frame_keeps_qw_non_negative(q):
    body = P.encode_imu(3, 0x0155, 10, raw(0, flags=QV, quat=q))
    frames = dict(body_to_can(body))
    qx, qy, qz, temp, lo = struct.unpack("<3hbB", frames[can_id(3, CAN_QUAT)])
    sign = -1 if q[0] < 0 else 1
    assert (qx, qy, qz) == tuple(max(-32768, min(32767, sign * v)) for v in q[1:])
    assert temp == 23 and lo == 0x55


def test_status_layout():
    body = P.encode_status(4, 99, 0x0102, 0xABCD, [cfg(), cfg(sys_status=1, sys_err=7, st_result=0x0B,
                                                            opr_mode=0, i2c_err_count=2)])
    frames = body_to_can(body)
    assert [a for a, _ in frames] == [0x10F, 0x11F]
    assert struct.unpack("<BBBBHH", frames[1][1]) == (1, 7, 0x0B, 0, 2, 0xABCD)


def test_unmapped_and_malformed_bodies():
    assert body_to_can(P.encode_log(0, 0, "hello")) == []
    with pytest.raises(ValueError):
        body_to_can(P.encode_imu(0, 0, 0, raw(0))[:-1])
    with pytest.raises(ValueError):
        body_to_can(b"\x55" + bytes(7))
    with pytest.raises(ValueError):
        body_to_can(b"")


def test_quat_w_recompute():
    assert quat_w(0, 0, 0) == 16384
    assert quat_w(8192, 8192, 8192) == 8192
    assert quat_w(16384, 1, 0) == 0           # rounding past 1: clamped, not NaN


# ------------------------------------------------------------------------------------------ decoder

def session(n: int, full: bool = False, mag_every: int = 5, src: int = 0, seq0: int = 0, t0: int = 1000):
    """Bodies of one IMU: MAG_NEW every ``mag_every`` samples, QUAT_VALID when ``full``."""
    out = []
    for i in range(n):
        flags = (MAG_NEW if i % mag_every == 0 else 0) | (QV if full else 0)
        a = 0.1 * i                      # a unit quaternion; w < 0 from i = 16 on
        q = tuple(round(16384 * v) for v in (math.cos(a), 0.6 * math.sin(a), 0, -0.8 * math.sin(a))) \
            if full else None
        out.append(P.encode_imu(src, (seq0 + i) & 0xFFFF, t0 + 10_000 * i, raw(i, flags, q)))
    return out


def test_rebuilds_what_serial_decodes():
    bodies = [P.encode_status(0, 0, 1, 9, [cfg(), cfg()])] + [
        b for pair in zip(session(40, full=True), session(40, src=1, mag_every=3)) for b in pair]
    serial = [e for e in P.decode_all(b"".join(P.frame(b) for b in bodies))[0] if isinstance(e, ImuSample)]
    dec = CanDecoder()
    can = [e for b in bodies for e in feed_all(dec, body_to_can(b)) if isinstance(e, ImuSample)]
    assert len(can) == len(serial) == 80
    for c, s in zip(can, serial):
        assert (c.imu, c.seq, c.t_us, c.flags, c.calib_stat) == (s.imu, s.seq, s.t_us, s.flags, s.calib_stat)
        assert c.acc_mps2 == s.acc_mps2 and c.gyr_rads == s.gyr_rads
        assert (c.sys_status, c.sys_err) == (5, 0)           # held from the CAN STATUS, not per sample
        if s.quat is not None:
            sq = s.quat if s.quat[0] >= 0 else tuple(-v for v in s.quat)     # CAN keeps qw >= 0
            assert c.quat[1:] == sq[1:]                                   # vector part exact
            assert c.quat[0] == pytest.approx(sq[0], abs=1e-3)             # qw recomputed, unit norm
            assert sum(v * v for v in c.quat) == pytest.approx(1.0, abs=2e-4)
            assert c.temp_c == s.temp_c
        else:
            assert c.quat is None and math.isnan(c.temp_c)           # no QUAT frame: no temperature
    c = dec.counters
    assert c.imu[0].frames == c.imu[1].frames == 40 and c.imu[0].full == 40 and c.imu[1].full == 0
    assert c.imu[0].incomplete == 0 and c.errors == 0 and c.status_frames == 1


def test_mag_is_held_from_the_last_mag_frame():
    dec = CanDecoder()
    ss = [e for b in session(12, mag_every=5) for e in feed_all(dec, body_to_can(b))]
    assert [s.mag_new for s in ss] == [i % 5 == 0 for i in range(12)]
    for i, s in enumerate(ss):
        src = i - i % 5
        assert s.mag_ut == pytest.approx(((-320 + src) / 16, 3.0, 7 / 16))
        assert s.raw.mag == (-320 + src, 48, 7)


def test_no_mag_before_the_first_mag_frame_is_nan():
    dec = CanDecoder()
    (s,) = feed_all(dec, body_to_can(session(2, mag_every=2)[1]))
    assert all(math.isnan(v) for v in s.mag_ut) and not s.mag_new and s.raw.mag == (0, 0, 0)


def test_incomplete_sample_dropped_and_counted_when_a_newer_completes():
    dec = CanDecoder()
    bodies = session(6, mag_every=100)
    out = []
    for i, b in enumerate(bodies):
        frames = body_to_can(b)
        if i == 2:
            frames = [f for f in frames if f[0] != can_id(0, CAN_ACC)]      # ACC of seq 2 lost
        out += feed_all(dec, frames)
    assert [s.seq for s in out] == [0, 1, 3, 4, 5]
    ic = dec.counters.imu[0]
    assert ic.incomplete == 1 and ic.lost == 1 and ic.gaps == 1 and ic.frames == 5


def test_lost_mag_frame_clears_mag_new_and_emits_on_next_seq():
    dec = CanDecoder()
    b0, b1 = session(2, mag_every=1)
    frames0 = [f for f in body_to_can(b0) if f[0] != can_id(0, CAN_MAG)]
    assert feed_all(dec, frames0) == []                  # waiting: TIME announced MAG_NEW
    out = feed_all(dec, body_to_can(b1))
    assert [s.seq for s in out] == [0, 1]
    assert not out[0].mag_new and out[0].raw.flags & MAG_NEW and out[1].mag_new
    assert dec.counters.imu[0].incomplete == 0


def test_any_frame_order_within_a_sample():
    bodies = session(5, full=True, mag_every=1)
    ref = [e for b in bodies for e in feed_all(CanDecoder(), body_to_can(b))]
    dec = CanDecoder()
    out = [e for b in bodies for e in feed_all(dec, list(reversed(body_to_can(b))))]
    assert [(s.seq, s.flags, s.mag_ut, s.quat) for s in out] == [(s.seq, s.flags, s.mag_ut, s.quat) for s in ref]


def test_duplicates_and_reorders_follow_the_serial_rules():
    bodies = session(6, mag_every=100)
    order = [0, 1, 1, 2, 4, 3, 5]
    dec = CanDecoder()
    out = [e for i in order for e in feed_all(dec, body_to_can(bodies[i]))]
    assert [s.seq for s in out] == [0, 1, 2, 4, 5]
    ic = dec.counters.imu[0]
    assert ic.duplicates == 1 and ic.reorders == 1 and ic.lost == 1


def test_board_reset_from_status_boot_id():
    dec = CanDecoder()
    st = lambda boot: body_to_can(P.encode_status(0, 0, 1, boot, [cfg()]))     # noqa: E731
    out = feed_all(dec, st(5)) + [e for b in session(10, t0=5_000_000) for e in feed_all(dec, body_to_can(b))]
    out += feed_all(dec, st(6)) + [e for b in session(10, t0=100) for e in feed_all(dec, body_to_can(b))]
    out += feed_all(dec, st(6))
    ss = [e for e in out if isinstance(e, ImuSample)]
    assert dec.counters.board_resets == 1 and len(ss) == 20
    assert all(b.t_us > a.t_us for a, b in zip(ss, ss[1:]))
    assert [s.boot_id for s in ss][9:11] == [5, 6]
    sts = [e for e in out if isinstance(e, BoardStatus)]
    assert [s.boot_id for s in sts] == [5, 6, 6] and sts[0].imus[0].sys_status == 5


def test_status_per_imu_becomes_one_board_status():
    dec = CanDecoder(unit_sel={0: 3, 1: 0})
    for b in (session(1)[0], session(1, src=1)[0]):
        feed_all(dec, body_to_can(b))
    out = feed_all(dec, body_to_can(P.encode_status(0, 0, 1, 42, [cfg(), cfg(sys_err=3)])))
    (st,) = out
    assert st.n_imu == 2 and st.imus[1].sys_err == 3 and st.imus[0].unit_sel == 3 and st.boot_id == 42
    assert st.imus[0].i2c_err_count == 513


def test_unit_sel_option_scales_like_serial():
    b = P.encode_imu(0, 0, 0, raw(9))
    (s,) = feed_all(CanDecoder(unit_sel=P.UNIT_ACC_MG | P.UNIT_GYR_RADS), body_to_can(b))
    assert s.acc_mps2[0] == pytest.approx(109 * P.G0 / 1000) and s.gyr_rads[0] == pytest.approx(144 / 900)


def test_foreign_bad_length_and_bad_type():
    dec = CanDecoder()
    assert dec.feed(0x7E0, bytes(8)) == [] and dec.feed(0x0FF, bytes(8)) == [] and dec.feed(0x180, b"") == []
    assert dec.feed(0x101, bytes(6)) == [] and dec.feed(0x105, bytes(8)) == []
    c = dec.counters
    assert dec.foreign == 3 and c.bad_length == 1 and c.bad_type == 1 and c.frames_ok == 0


def test_sim_session_over_can_equals_serial():
    sim = pytest.importorskip("vimu_mav.sim")
    cfgs = sim.SimConfig(scenario="static", duration_s=3.0, seed=3, n_imu=2, full=True)
    bodies = [b for _, b in sim.BoardSim(cfgs).bodies()]
    serial = [e for e in P.decode_all(b"".join(P.frame(b) for b in bodies))[0] if isinstance(e, ImuSample)]
    dec = CanDecoder()
    can = [e for b in bodies for e in feed_all(dec, body_to_can(b)) if isinstance(e, ImuSample)]
    assert len(can) == len(serial) > 500
    for c, s in zip(can, serial):
        assert (c.imu, c.seq, c.t_us, c.flags, c.acc_mps2, c.gyr_rads) == \
            (s.imu, s.seq, s.t_us, s.flags, s.acc_mps2, s.gyr_rads)
        if s.mag_new:
            assert c.mag_ut == s.mag_ut
    assert dec.counters.imu[0].incomplete == 0


def test_late_mag_frame_only_updates_the_hold():
    dec = CanDecoder()
    b0, b1, b2 = session(3, mag_every=1)
    f0 = body_to_can(b0)
    mag0 = [f for f in f0 if f[0] == can_id(0, CAN_MAG)]
    out = feed_all(dec, [f for f in f0 if f not in mag0])        # seq 0 waits for its MAG
    out += feed_all(dec, body_to_can(b1)[:1])                     # GYR of seq 1: seq 0 goes out without it
    out += feed_all(dec, mag0)                                    # the late MAG of seq 0
    out += feed_all(dec, body_to_can(b1)[1:]) + feed_all(dec, body_to_can(b2))
    assert [s.seq for s in out] == [0, 1, 2]
    assert [s.mag_new for s in out] == [False, True, True]
    assert dec.counters.imu[0].incomplete == 0


@given(st.integers(0, 2**32 - 1), st.floats(0.0, 0.6))
def test_fuzz_lost_duplicated_swapped_frames_and_junk_never_corrupt(seed: int, p_damage: float):
    """Whatever is lost, repeated, swapped or injected, every emitted sample is one that was sent."""
    rng = random.Random(seed)
    bodies = [P.encode_status(0, 0, 1, 9, [cfg(), cfg()])] + \
        session(12, full=True, mag_every=2) + session(12, src=1, seq0=65530, mag_every=3)
    sent = {}
    for b in bodies[1:]:
        v = (P.IMU_FULL if b[0] == P.MSG_IMU_FULL else P.IMU_RAW).unpack(b)
        sent[(v[1], v[2])] = (v[3], v[4:7], v[10:13], v[14], v[16])
    frames = [f for b in bodies for f in body_to_can(b)]
    dec = CanDecoder()
    out = []
    i = 0
    while i < len(frames):
        arb, data = frames[i]
        r = rng.random()
        if r < p_damage:
            op = rng.choice(["drop", "dup", "swap", "junk", "short"])
            if op == "drop":
                i += 1
                continue
            if op == "swap" and i + 1 < len(frames):
                frames[i], frames[i + 1] = frames[i + 1], frames[i]
                arb, data = frames[i]
            elif op == "dup":
                out += dec.feed(arb, data)
            elif op == "junk":                   # unknown message nibble, or another node's id
                out += dec.feed(rng.choice([0x105, 0x13A, 0x7DF, 0x0FF]), rng.randbytes(8))
            elif op == "short":
                data = data[:rng.randint(0, 7)]
        out += dec.feed(arb, data)
        i += 1
    got = [s for s in out if isinstance(s, ImuSample)]
    for s in got:
        t, acc, gyr, calib, flags = sent[(s.imu, s.seq)]
        assert (s.t_us & 0xFFFFFFFF, s.raw.acc, s.raw.gyr, s.calib_stat, s.raw.flags) == (t, acc, gyr, calib, flags)
        assert s.flags & ~flags == 0                                     # flags can only be cleared
    keys = [(s.imu, s.seq) for s in got]
    assert len(keys) == len(set(keys))                                   # never twice
    if p_damage == 0.0:
        assert len(got) == len(sent)
