"""Board link protocol v1: round trips, CRC, COBS edge cases, sequence rules, scaling, time (protocol.md)."""
from __future__ import annotations

import math

import pytest

from vimu_mav import protocol as P
from vimu_mav.samples import BoardLog, BoardStatus, ImuConfigStatus, ImuSample, RawCounts, SampleFlags


def cfg(unit_sel: int = 0, rate: int = 100) -> ImuConfigStatus:
    return ImuConfigStatus(opr_mode=0x07, unit_sel=unit_sel, acc_config=0x0D, gyr_config0=0x38,
                           mag_config=0x6D, st_result=0x0F, sys_status=5, sys_err=0, i2c_err_count=3,
                           frames_dropped=1, rate_hz=rate)


def raw(k: int = 0, flags: int = 0, quat: tuple[int, int, int, int] | None = None) -> RawCounts:
    k %= 1000
    return RawCounts(acc=(100 + k, -200 - k, 981), mag=(-320, 16 * k, 7), gyr=(16 * k, -5, 32767),
                     temp=-5 + k % 40, calib_stat=0b11_10_01_00, sys=(2 << 4) | 5, flags=flags, quat=quat)


def imu_frame(src: int, seq: int, t_us: int, **kw) -> bytes:
    return P.frame(P.encode_imu(src, seq, t_us, raw(seq, **kw)))


def status_frame(seq: int, t_us: int, boot_id: int = 1, imus: tuple = (cfg(), cfg())) -> bytes:
    return P.frame(P.encode_status(seq, t_us, 0x0102, boot_id, imus))


def samples(events: list) -> list[ImuSample]:
    return [e for e in events if isinstance(e, ImuSample)]


# ------------------------------------------------------------------------------------------- CRC, COBS

def test_crc_check_value():
    assert P.crc16(b"123456789") == 0x29B1
    assert P.crc16(b"") == 0xFFFF


def _run(n: int, start: int = 1) -> bytes:
    return bytes((start + i) % 255 + 1 for i in range(n))        # never 0


@pytest.mark.parametrize("data", [
    b"", b"\x00", b"\x00\x00", b"\x00" * 300, b"\x11\x00", b"\x00\x11", b"\x11\x22\x00",
    _run(253), _run(254), _run(255), _run(508), _run(509), _run(254) + b"\x00", _run(253) + b"\x00",
    b"\x00" + _run(254), _run(254) + b"\x00" + _run(254), _run(1000),
], ids=lambda d: f"len{len(d)}")
def test_cobs_round_trip_and_no_zero(data: bytes):
    enc = P.cobs_encode(data)
    assert 0 not in enc
    assert P.cobs_decode(enc) == data
    assert len(enc) <= len(data) + 1 + len(data) // 254


def test_cobs_known_vectors():
    # Cheshire & Baker / Wikipedia examples
    assert P.cobs_encode(b"") == b"\x01"
    assert P.cobs_encode(b"\x00") == b"\x01\x01"
    assert P.cobs_encode(b"\x00\x00") == b"\x01\x01\x01"
    assert P.cobs_encode(b"\x11\x22\x00\x33") == b"\x03\x11\x22\x02\x33"
    assert P.cobs_encode(b"\x11\x00\x00\x00") == b"\x02\x11\x01\x01\x01"
    r254 = bytes(range(1, 255))
    assert P.cobs_encode(r254) == b"\xff" + r254
    assert P.cobs_encode(b"\x00" + r254) == b"\x01\xff" + r254
    r255 = bytes(range(1, 256))
    assert P.cobs_encode(r255) == b"\xff" + r255[:254] + b"\x02\xff"


@pytest.mark.parametrize("bad", [b"\x00", b"\x05\x11", b"\x03\x11\x00", b"\x02\x11\x03\x11"])
def test_cobs_decode_rejects_malformed(bad: bytes):
    with pytest.raises(ValueError):
        P.cobs_decode(bad)


# ----------------------------------------------------------------------------------------- round trips

def test_imu_raw_round_trip():
    r = raw(3, flags=SampleFlags.MAG_NEW | SampleFlags.STALE)
    body = P.encode_imu(1, 42, 123456, r)
    assert len(body) == 30 and body[0] == P.MSG_IMU_RAW
    (s,), c = P.decode_all(P.frame(body))
    assert isinstance(s, ImuSample)
    assert (s.imu, s.seq, s.t_us, s.raw) == (1, 42, 123456, r)
    assert s.acc_mps2 == pytest.approx((1.03, -2.03, 9.81))
    assert s.mag_ut == pytest.approx((-20.0, 3.0, 7 / 16))
    assert s.gyr_rads == pytest.approx(tuple(math.radians(v / 16.0) for v in (48, -5, 32767)))
    assert s.temp_c == -2.0 and s.calib_stat == 0b11100100 and s.calib == (3, 2, 1, 0)
    assert (s.sys_status, s.sys_err) == (5, 2)
    assert s.mag_new and s.stale and s.valid and s.quat is None
    assert c.frames_ok == 1 and c.imu[1].frames == 1 and c.imu[1].stale == 1 and c.errors == 0


def test_imu_full_round_trip():
    q = (16384 // 2, -8192, 8192, -8192)     # 0.5, -0.5, 0.5, -0.5
    r = raw(1, flags=SampleFlags.QUAT_VALID, quat=q)
    body = P.encode_imu(7, 65535, 2**32 - 1, r)
    assert len(body) == 38 and body[0] == P.MSG_IMU_FULL
    (s,), c = P.decode_all(P.frame(body))
    assert s.raw == r and s.imu == 7 and s.seq == 65535 and s.t_us == 2**32 - 1
    assert s.quat == (0.5, -0.5, 0.5, -0.5)
    assert c.imu[7].full == 1


def test_imu_full_without_quat_valid_has_no_quat():
    (s,), _ = P.decode_all(P.frame(P.encode_imu(0, 0, 0, raw(0, quat=(16384, 0, 0, 0)))))
    assert s.quat is None and s.raw.quat == (16384, 0, 0, 0)


@pytest.mark.parametrize("n_imu", range(0, P.MAX_IMUS + 1))
def test_status_round_trip(n_imu: int):
    imus = tuple(cfg(unit_sel=k % 4, rate=100 + k) for k in range(n_imu))
    body = P.encode_status(9, 5000, 0x0102, 0xBEEF, imus)
    assert len(body) == 13 + 14 * n_imu
    (st,), c = P.decode_all(P.frame(body))
    assert isinstance(st, BoardStatus)
    assert (st.seq, st.t_us, st.fw_version, st.boot_id, st.imus) == (9, 5000, 0x0102, 0xBEEF, imus)
    assert st.n_imu == n_imu and c.status_frames == 1 and c.frames_ok == 1


def test_status_with_too_many_imus_is_bad_length():
    body = P.encode_status(0, 0, 1, 1, [cfg()] * 9)
    _, c = P.decode_all(P.frame(body))
    assert c.bad_length == 1 and c.frames_ok == 0


def test_log_round_trip_and_truncation():
    (lg,), c = P.decode_all(P.frame(P.encode_log(3, 77, "bno055 #1: SYS_ERR 0x07 — ok")))
    assert isinstance(lg, BoardLog) and lg.text == "bno055 #1: SYS_ERR 0x07 — ok" and lg.seq == 3
    assert lg.t_us == 77 and c.log_frames == 1
    long = P.encode_log(4, 0, "x" * 1000)
    assert len(long) == P.MAX_BODY
    (lg,), c = P.decode_all(P.frame(long))
    assert lg.text == "x" * (P.MAX_BODY - 8) and c.oversize == 0


def test_ack_is_counted_not_emitted():
    body = P.HEADER.pack(P.MSG_ACK, P.SRC_BOARD, 1, 10) + b"\x20\x00"
    ev, c = P.decode_all(P.frame(body) * 2)
    assert ev == [] and c.ack_frames == 2 and c.frames_ok == 2


def test_damage_kinds_are_counted_separately():
    good = P.encode_imu(0, 0, 0, raw(0))
    bad_crc = bytearray(P.cobs_encode(good + b"\x00\x00"))
    wire = (bytes(bad_crc) + b"\x00"                                         # CRC mismatch
            + b"\x09\x11\x22\x00"                                            # COBS block past the end
            + P.frame(good[:20])                                             # IMU_RAW of wrong length
            + P.frame(bytes([0x55]) + good[1:])                              # unknown msg_type
            + P.frame(bytes([1, 8]) + good[2:])                              # src 8: not an IMU
            + P.frame(b"\x01\x00")                                           # shorter than a header
            + b"\x00\x00"                                                    # empty frames
            + P.frame(good))
    ev, c = P.decode_all(wire)
    assert len(ev) == 1 and ev[0].raw == raw(0)
    assert (c.crc_errors, c.cobs_errors, c.bad_length, c.bad_type, c.empty) == (1, 1, 2, 2, 2)
    assert c.errors == 6 and c.frames_ok == 1 and c.bytes == len(wire)


def test_oversize_garbage_resyncs_and_counts_once():
    garbage = bytes((i * 7) % 255 + 1 for i in range(5000))
    wire = imu_frame(0, 0, 0) + garbage + b"\x00" + imu_frame(0, 1, 10)
    ev, c = P.decode_all(wire)
    assert [s.seq for s in samples(ev)] == [0, 1]
    assert c.oversize == 1 and c.cobs_errors == 0 and c.crc_errors == 0


# ------------------------------------------------------------------------------------------- sequence

def seqs(wire: bytes) -> tuple[list[int], P.LinkCounters]:
    ev, c = P.decode_all(wire)
    return [s.seq for s in samples(ev)], c


def test_gap_counts_d_minus_one_lost():
    got, c = seqs(b"".join(imu_frame(0, s, s * 10) for s in (0, 1, 5, 6, 10)))
    assert got == [0, 1, 5, 6, 10]
    assert c.imu[0].lost == 3 + 3 and c.imu[0].gaps == 2


def test_gap_across_seq_wrap():
    got, c = seqs(b"".join(imu_frame(0, s, i * 10) for i, s in enumerate((65534, 65535, 0, 2))))
    assert got == [65534, 65535, 0, 2] and c.imu[0].lost == 1 and c.imu[0].gaps == 1


def test_duplicate_dropped():
    got, c = seqs(imu_frame(0, 7, 0) + imu_frame(0, 7, 0) + imu_frame(0, 8, 10))
    assert got == [7, 8] and c.imu[0].duplicates == 1 and c.imu[0].frames == 2 and c.imu[0].lost == 0


def test_reorder_late_frame_dropped():
    # 10, 12 (gap of 1), then the late 11 (backward): dropped and counted as a reorder
    got, c = seqs(imu_frame(0, 10, 0) + imu_frame(0, 12, 20) + imu_frame(0, 11, 10) + imu_frame(0, 13, 30))
    assert got == [10, 12, 13]
    assert c.imu[0].reorders == 1 and c.imu[0].lost == 1


def test_restart_without_status_resyncs_after_three_backward_frames():
    wire = b"".join(imu_frame(0, s, s * 10) for s in range(1000, 1005))
    wire += b"".join(imu_frame(0, s, s * 10) for s in range(0, 6))
    got, c = seqs(wire)
    assert got == [1000, 1001, 1002, 1003, 1004, 2, 3, 4, 5]
    assert c.imu[0].reorders == 2


def test_sequences_are_per_src():
    got, c = seqs(imu_frame(0, 5, 0) + imu_frame(1, 100, 0) + imu_frame(0, 6, 10) + imu_frame(1, 101, 10))
    assert got == [5, 100, 6, 101] and c.imu[0].lost == 0 and c.imu[1].lost == 0


# -------------------------------------------------------------------------------------------- scaling

@pytest.mark.parametrize("unit_sel, acc_per_lsb, gyr_per_lsb", [
    (0, 0.01, math.radians(1 / 16)),
    (P.UNIT_ACC_MG, 9.80665e-3, math.radians(1 / 16)),
    (P.UNIT_GYR_RADS, 0.01, 1 / 900),
    (P.UNIT_ACC_MG | P.UNIT_GYR_RADS, 9.80665e-3, 1 / 900),
])
def test_unit_sel_from_status(unit_sel: int, acc_per_lsb: float, gyr_per_lsb: float):
    r = RawCounts((1000, -1000, 10), (16, 0, 0), (900, -450, 16), 20, 0, 0, 0)
    wire = (P.frame(P.encode_imu(0, 0, 0, r))                                  # before STATUS: defaults
            + status_frame(0, 5, imus=(cfg(unit_sel), cfg(0)))
            + P.frame(P.encode_imu(0, 1, 10, r)) + P.frame(P.encode_imu(1, 0, 10, r)))
    ev, _ = P.decode_all(wire)
    before, after, other = samples(ev)
    assert before.acc_mps2 == pytest.approx((10.0, -10.0, 0.1)) and before.unit_sel == 0
    assert after.unit_sel == unit_sel
    assert after.acc_mps2 == pytest.approx((1000 * acc_per_lsb, -1000 * acc_per_lsb, 10 * acc_per_lsb))
    assert after.gyr_rads == pytest.approx((900 * gyr_per_lsb, -450 * gyr_per_lsb, 16 * gyr_per_lsb))
    assert after.mag_ut == pytest.approx((1.0, 0.0, 0.0))                      # mag unit is fixed
    assert other.acc_mps2 == pytest.approx((10.0, -10.0, 0.1))                 # IMU 1 kept defaults


def test_mg_means_one_thousandth_of_standard_gravity():
    r = RawCounts((1000, 0, 0), (0, 0, 0), (0, 0, 0), 0, 0, 0, 0)
    ev, _ = P.decode_all(status_frame(0, 0, imus=(cfg(P.UNIT_ACC_MG),)) + P.frame(P.encode_imu(0, 0, 1, r)))
    assert samples(ev)[0].acc_mps2[0] == pytest.approx(P.G0)


# ----------------------------------------------------------------------------------------------- time

def test_t_us_unwraps_monotonic_across_2_32():
    t0 = 2**32 - 25_000
    wire = b"".join(imu_frame(i % 2, i // 2, (t0 + i * 5_000) & 0xFFFFFFFF) for i in range(20))
    ss = samples(P.decode_all(wire)[0])
    ts = [s.t_us for s in ss]
    assert ts == [t0 + i * 5_000 for i in range(20)]
    assert ts[-1] > 2**32 and all(b > a for a, b in zip(ts, ts[1:]))


def test_t_us_two_wraps():
    u = P.TimeUnwrapper()
    out = [u.unwrap(int(t) & 0xFFFFFFFF) for t in range(0, 3 * 2**32, 2**30)]
    assert out == list(range(0, 3 * 2**32, 2**30))


def test_interleaved_imus_slightly_out_of_time_order_do_not_wrap():
    # IMU 1 was polled 300 µs before IMU 0 but its frame is sent after: a small step back, not a wrap
    u = P.TimeUnwrapper()
    assert [u.unwrap(t) for t in (1000, 700, 11000, 10700)] == [1000, 700, 11000, 10700]


def test_straggler_from_before_the_wrap():
    u = P.TimeUnwrapper()
    a = u.unwrap(2**32 - 100)
    b = u.unwrap(50)                  # wrapped
    c = u.unwrap(2**32 - 90)          # late frame from before the wrap
    assert (a, b, c) == (2**32 - 100, 2**32 + 50, 2**32 - 90)


def test_board_reset_counts_once_and_keeps_time_monotonic():
    wire = status_frame(0, 1_000, boot_id=11)
    wire += b"".join(imu_frame(k, s, 2_000 + s * 10_000 + k * 500) for s in range(100) for k in (0, 1))
    # reset: new boot_id, seq and t_us restart near 0, STATUS first (as the firmware sends it)
    wire += status_frame(0, 300, boot_id=12)
    wire += b"".join(imu_frame(k, s, 1_000 + s * 10_000 + k * 500) for s in range(50) for k in (0, 1))
    wire += status_frame(1, 500_000, boot_id=12)
    ev, c = P.decode_all(wire)
    assert c.board_resets == 1 and c.status_frames == 3
    for k in (0, 1):
        ss = [s for s in samples(ev) if s.imu == k]
        assert [s.seq for s in ss] == list(range(100)) + list(range(50))     # nothing dropped at restart
        ts = [s.t_us for s in ss]
        assert all(b > a for a, b in zip(ts, ts[1:]))
        assert c.imu[k].lost == 0 and c.imu[k].reorders == 0
    assert [s.boot_id for s in samples(ev)][::50] == [11, 11, 11, 11, 12, 12]


def test_same_boot_id_is_not_a_reset():
    ev, c = P.decode_all(status_frame(0, 0, 5) + status_frame(1, 10, 5) + status_frame(1, 10, 5))
    assert c.board_resets == 0 and c.status_frames == 2      # the duplicate STATUS is dropped


# ------------------------------------------------------------------------------------------ streaming

def test_chunking_does_not_change_events_or_counters():
    wire = (status_frame(0, 0) + b"\x00\x00garbage\x00"
            + b"".join(imu_frame(i % 2, i // 2, i * 5000) for i in range(30))
            + bytes(range(1, 256)) * 4 + b"\x00" + imu_frame(0, 15, 10**6))
    ref_ev, ref_c = P.decode_all(wire)
    for size in (1, 2, 3, 7, 64, 261, 262, 1000):
        d = P.StreamDecoder()
        ev = []
        for i in range(0, len(wire), size):
            ev += d.feed(wire[i:i + size])
        assert ev == ref_ev and d.counters == ref_c, size


def test_receive_time_is_attached_per_chunk():
    d = P.StreamDecoder()
    f = imu_frame(0, 0, 0)
    assert d.feed(f[:5], 1.0) == []
    (s,) = d.feed(f[5:], 2.5)
    assert s.t_host_s == 2.5


def test_interrupt_ends_a_partial_frame():
    d = P.StreamDecoder()
    f = imu_frame(0, 0, 0)
    d.feed(f[:10])
    d.interrupt()
    (s,) = d.feed(imu_frame(0, 1, 10))
    assert s.seq == 1 and d.counters.errors == 1 and d.counters.bytes == 10 + len(f)


@pytest.mark.parametrize("full,unit_sel", [(False, 0), (True, 0), (False, 0x03)])
def test_serial_hot_path_scales_like_sample_from_raw(full, unit_sel):
    """The decoder builds its samples inline; every one equals sample_from_raw of its raw counts."""
    from vimu_mav.sim import BoardSim, SimConfig
    sim = BoardSim(SimConfig(scenario="flight", duration_s=20.0, seed=4, full=full, unit_sel=unit_sel))
    events, counters = P.decode_all(b"".join(b for _, b in sim.wire()))
    samples = [e for e in events if isinstance(e, ImuSample)]
    assert len(samples) > 3000 and counters.errors == 0
    assert {s.unit_sel for s in samples[-100:]} == {unit_sel}
    assert any(s.quat is not None for s in samples) == full
    for s in samples:
        assert s == P.sample_from_raw(s.imu, s.seq, s.t_us, s.raw, s.unit_sel, s.t_host_s, s.boot_id)
