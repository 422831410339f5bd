"""Alignment: mounting rotations into body FRD, lever-arm transfer under spin, epoch grouping."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vimu_mav.align import AlignParams, EpochAligner, ImuAligner, MountConfig, lever_arm_accel
from vimu_mav.rotations import rotation_matrix
from vimu_mav.samples import ImuSample, RawCounts, SampleFlags

DEG = math.pi / 180.0


def sample(imu: int, t_us: int, acc=(0.0, 0.0, -9.8), gyr=(0.0, 0.0, 0.0), mag=(20.0, 0.0, 40.0),
           flags: int = SampleFlags.MAG_NEW, seq: int = 0) -> ImuSample:
    raw = RawCounts(tuple(int(round(x * 100)) for x in acc), tuple(int(round(x * 16)) for x in mag),
                    tuple(int(round(x / DEG * 16)) for x in gyr), 25, 0xFF, 0, flags)
    return ImuSample(imu, seq, t_us, tuple(acc), tuple(gyr), tuple(mag), 25.0, 0xFF, 0, 0, int(flags), raw)


def test_mount_config_validates():
    with pytest.raises(ValueError):
        MountConfig("ROLL_123")
    with pytest.raises(ValueError):
        MountConfig(((1, 0, 0), (0, 1, 0), (0, 0, -1)))      # a reflection
    with pytest.raises(ValueError):
        MountConfig(lever_arm_m=(0.1, 0.2))
    m = MountConfig([[0, 1, 0], [1, 0, 0], [0, 0, -1]], (0.01, 0, 0))
    assert m.rotation == ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0))
    hash(m)  # frozen and hashable, usable as configuration


@pytest.mark.parametrize("name", ["NONE", "YAW_90", "ROLL_180", "ROLL_180_YAW_90", "PITCH_90",
                                  "ROLL_90_PITCH_68_YAW_293", "YAW_45"])
def test_rotated_mounting_maps_sensor_axes_to_body(name):
    R = rotation_matrix(name)
    al = ImuAligner(0, MountConfig(name))
    acc_b = np.array([0.3, -1.2, -9.7])
    gyr_b = np.array([0.5, -0.2, 1.1])
    mag_b = np.array([21.0, -3.0, 41.0])
    # what a chip mounted that way measures in its own axes: v_s = R_bsᵀ v_b
    s = sample(0, 1000, tuple(R.T @ acc_b), tuple(R.T @ gyr_b), tuple(R.T @ mag_b))
    b = al.to_body(s)
    assert np.allclose(b.acc_mps2, acc_b, atol=1e-12)
    assert np.allclose(b.gyr_rads, gyr_b, atol=1e-12)
    assert np.allclose(b.mag_ut, mag_b, atol=1e-12)
    assert b.imu == 0 and b.t_us == 1000


def test_two_differently_mounted_imus_agree_in_body_frame():
    acc_b = np.array([1.0, 2.0, -9.0])
    outs = []
    for name in ("NONE", "ROLL_180_YAW_90", "YAW_270", "PITCH_180"):
        R = rotation_matrix(name)
        outs.append(ImuAligner(0, MountConfig(name)).to_body(sample(0, 0, tuple(R.T @ acc_b))).acc_mps2)
    assert np.ptp(np.array(outs), axis=0).max() < 1e-12
    # ...and they do differ in sensor axes (the test would catch a missing rotation)
    assert not np.allclose(rotation_matrix("ROLL_180_YAW_90").T @ acc_b, acc_b)


def test_mag_calibration_applied_in_sensor_axes():
    M = ((1.02, 0.01, 0.0), (0.01, 0.97, 0.0), (0.0, 0.0, 1.01))
    h = (12.0, -5.0, 3.0)
    al = ImuAligner(0, MountConfig("YAW_90", mag_offset_ut=h, mag_matrix=M))
    m_raw = np.array([30.0, 7.0, 44.0])
    want = rotation_matrix("YAW_90") @ (np.array(M) @ (m_raw - np.array(h)))
    assert np.allclose(al.to_body(sample(0, 0, mag=tuple(m_raw))).mag_ut, want)
    # without MAG_NEW the magnetometer is not repeated
    assert al.to_body(sample(0, 0, flags=0)).mag_ut is None


def _spin(r: tuple, w_z: float, n: int = 200, rate: float = 100.0, alpha_z: float = 0.0):
    """Specific force measured at lever arm r on a board spinning about z (FRD)."""
    out = []
    for i in range(n):
        wz = w_z + alpha_z * i / rate
        w = (0.0, 0.0, wz)
        f_ref = (0.0, 0.0, -9.80665)
        d = lever_arm_accel(w, (0.0, 0.0, alpha_z), r)
        out.append(sample(0, int(i * 1e6 / rate), tuple(f_ref[c] + d[c] for c in range(3)), w))
    return out


def test_lever_arm_compensation_under_spin():
    """Two IMUs 10 cm apart at 3 rad/s differ by ω²·d = 0.9 m/s² raw and agree after the transfer."""
    r0, r1 = (0.05, 0.0, 0.0), (-0.05, 0.0, 0.0)
    a0, a1 = ImuAligner(0, MountConfig(lever_arm_m=r0)), ImuAligner(1, MountConfig(lever_arm_m=r1))
    s0, s1 = _spin(r0, 3.0), _spin(r1, 3.0)
    raw_diff = np.linalg.norm(np.subtract(s0[-1].acc_mps2, s1[-1].acc_mps2))
    assert raw_diff == pytest.approx(0.9, abs=0.01)
    b0 = [a0.to_body(s) for s in s0][-1]
    b1 = [a1.to_body(s) for s in s1][-1]
    assert np.linalg.norm(np.subtract(b0.acc_mps2, b1.acc_mps2)) < 0.005
    assert np.allclose(b0.acc_mps2, (0.0, 0.0, -9.80665), atol=0.005)


def test_tangential_term_during_spin_up():
    """α×r: spinning up at 5 rad/s², a point 10 cm out sees 0.5 m/s² tangential acceleration."""
    r = (0.1, 0.0, 0.0)
    al = ImuAligner(0, MountConfig(lever_arm_m=r), AlignParams(tau_alpha_s=0.02))
    bodies = [al.to_body(s) for s in _spin(r, 0.0, n=100, alpha_z=5.0)]
    assert np.allclose(bodies[-1].acc_mps2, (0.0, 0.0, -9.80665), atol=0.01)
    no_tan = ImuAligner(0, MountConfig(lever_arm_m=r), AlignParams(tangential=False))
    b = [no_tan.to_body(s) for s in _spin(r, 0.0, n=100, alpha_z=5.0)][-1]
    assert abs(b.acc_mps2[1] - 0.5) < 0.01   # the term is real: without it 0.5 m/s² stays


def test_epochs_group_samples_of_one_poll_round():
    ea = EpochAligner(2)
    epochs = []
    for i in range(50):
        t = i * 10_000
        for k, dt in ((0, 0), (1, 500)):
            epochs += ea.push(sample(k, t + dt), object())
    assert len(epochs) == 50
    for j, (t, bodies, raws) in enumerate(epochs):
        assert all(b is not None for b in bodies)
        assert t == j * 10_000 + 250          # the mean of the two sample times


def test_epochs_never_mix_samples_too_far_apart():
    """IMU 1 reads 7 ms after IMU 0 at 100 Hz: nearer the next round; never paired beyond half a period."""
    ea = EpochAligner(2, max_skew_frac=0.5)
    epochs = []
    for i in range(100):
        t = i * 10_000
        epochs += ea.push(sample(0, t), "a")
        epochs += ea.push(sample(1, t + 7_000), "b")
    epochs += ea.flush()
    for t, bodies, raws in epochs:
        ts = [r.t_us for r in raws if r is not None]
        assert max(ts) - min(ts) <= 5_000
    paired = sum(1 for _, b, _ in epochs if all(x is not None for x in b))
    assert paired > 80   # IMU 1 at +7 ms pairs with IMU 0 of the next round (3 ms apart)


def test_dropout_then_epochs_without_the_silent_imu():
    ea = EpochAligner(2, timeout_periods=3.0)
    out = []
    for i in range(40):
        t = i * 10_000
        out += ea.push(sample(0, t), "a")
        if i < 20:
            out += ea.push(sample(1, t + 500), "b")
    out += ea.flush()
    assert len(out) == 40
    late = out[25:]
    assert all(b[1] is None and b[0] is not None for _, b, _ in late)
    assert not ea.expected(1, 39 * 10_000)
    # while IMU 1 was still expected, IMU 0's epochs waited at most one period
    assert all(t2 > t1 for (t1, _, _), (t2, _, _) in zip(out, out[1:]))


def test_a_bus_stall_is_not_a_timeout_but_a_dropout_is():
    """At 400 Hz three periods are 7.5 ms, less than one BNO055 clock stretch (tails of a few ms). The
    board reads both IMUs on one bus, so a stretch delays every read behind it: the other IMU delivers
    one sample in the gap and the stalled IMU is still expected. An IMU that stopped misses whole rounds
    the other completes: two samples of the other and three periods make it a timeout."""
    ea = EpochAligner(2, timeout_periods=3.0)
    for i in range(20):
        ea.push(sample(0, i * 2500), "a")
        ea.push(sample(1, i * 2500 + 500), "b")
    t0 = 20 * 2500
    ea.push(sample(0, t0), "a")                  # IMU 0's burst stretched by 8 ms: IMU 1 is read late
    ea.push(sample(1, t0 + 8500), "b")
    assert ea.timeout_us(0) == pytest.approx(7500.0)
    assert ea.others_since(0) == 1
    assert ea.expected(0, t0 + 8500)             # silent for 8.5 ms > 3 periods, yet a stall
    ea.push(sample(0, t0 + 9000), "a")           # the next round (the ticks in between were lost)
    ea.push(sample(1, t0 + 9500), "b")
    assert ea.expected(0, t0 + 9500) and ea.others_since(0) == 1
    # IMU 0 stops: IMU 1 delivers every period; timed out at the first sample past 3 periods
    out = []
    for j in range(1, 5):
        ea.push(sample(1, t0 + 9500 + j * 2500), "b")
        out.append(ea.expected(0, t0 + 9500 + j * 2500))
    assert out == [True, True, False, False]     # silent 3.0, 5.5, 8.0 (> 7.5 ms, 3 samples of IMU 1), 10.5
    slow = EpochAligner(2, timeout_periods=3.0)
    for i in range(20):
        slow.push(sample(0, i * 10_000), "a")
        slow.push(sample(1, i * 10_000 + 500), "b")
    assert slow.timeout_us(1) == pytest.approx(30_000.0, rel=1e-3)
    floor = EpochAligner(2, timeout_min_us=11_000.0)
    for i in range(20):
        floor.push(sample(0, i * 2500), "a")
        floor.push(sample(1, i * 2500 + 500), "b")
    assert floor.timeout_us(1) == pytest.approx(11_000.0)
    for j in range(1, 5):
        floor.push(sample(0, 19 * 2500 + j * 2500), "a")
    assert floor.expected(1, 19 * 2500 + 500 + 10_500) and not floor.expected(1, 19 * 2500 + 500 + 11_500)


def test_an_earlier_sample_within_the_skew_joins_the_epoch():
    """Autopilot tlogs: SCALED_IMU2 may arrive after SCALED_IMU with a time 1 ms before it. It joins that
    epoch (the epoch time is still the mean); a sample earlier than the skew limit closes the epoch."""
    ea = EpochAligner(2)
    out = []
    for i in range(10):
        t = i * 340_000
        out += ea.push(sample(0, t), "a")
        out += ea.push(sample(1, t - 1_000), "b")
    assert len(out) == 10 and all(b == ["a", "b"] for _, b, _ in out)
    assert out[-1][0] == 9 * 340_000 - 500
    late = EpochAligner(2)
    for i in range(10):
        late.push(sample(0, i * 10_000), "a")
        late.push(sample(1, i * 10_000 + 500), "b")
    late.push(sample(0, 100_000), "a")
    closed = late.push(sample(1, 100_000 - 6_000), "b")      # 6 ms before: more than half a period
    assert len(closed) == 1 and closed[0][1] == ["a", None]
