"""Calibration: eq. (1), ellipsoid fit against the simulator's hard/soft iron, refusal, rest noise, TOML."""
from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from vimu_mav import calib as C
from vimu_mav import protocol, sim
from vimu_mav.calibrate import main_calibrate
from vimu_mav.samples import ImuSample


def capture(tmp_path, scenario: str, duration_s: float, seed: int = 0, n_imu: int = 1):
    path = tmp_path / f"{scenario}.bin"
    sim.write_capture(sim.SimConfig(scenario=scenario, duration_s=duration_s, seed=seed, n_imu=n_imu), path)
    return path, dict(np.load(sim.truth_path(path)))


def arrays(path, imu: int = 0):
    ev, _ = protocol.decode_all(path.read_bytes())
    ss = [e for e in ev if isinstance(e, ImuSample) and e.valid and e.imu == imu]
    t = np.array([s.t_us for s in ss]) * 1e-6
    return (t, np.array([s.acc_mps2 for s in ss]), np.array([s.gyr_rads for s in ss]),
            np.array([s.mag_ut for s in ss]))


@pytest.fixture(scope="module")
def magcal(tmp_path_factory):
    return capture(tmp_path_factory.mktemp("cal"), "mag_cal", 40.0, seed=2, n_imu=2)


def test_ellipsoid_recovers_simulated_hard_and_soft_iron(magcal):
    """Tolerance: hard iron within 1.0 µT per axis (σ of the simulated hard iron: 15 µT), soft-iron shape
    within 1 % (W·A_soft ∝ I; the overall scale is not observable without a field reference)."""
    path, tr = magcal
    for imu in (0, 1):
        t, acc, gyr, mag = arrays(path, imu)
        keep = np.r_[True, np.any(np.diff(mag, axis=0) != 0, axis=1)]
        c, W, r = C.fit_ellipsoid(mag[keep])
        np.testing.assert_allclose(c, tr["hard_iron_ut"][imu], atol=1.0)
        WA = W @ tr["soft_iron"][imu]
        WA /= np.cbrt(np.linalg.det(WA))
        assert np.abs(WA - np.eye(3)).max() < 0.01
        assert abs(np.linalg.det(W) - 1.0) < 1e-9
        assert r == pytest.approx(50.0, rel=0.05)                 # field 50 µT, soft iron ≈ volume-neutral


def test_eq1_on_a_calibration_rotation_is_close_but_ignores_soft_iron(magcal):
    path, tr = magcal
    t, acc, gyr, mag = arrays(path, 0)
    h = C.hard_iron_minmax(mag)
    assert np.abs(h - tr["hard_iron_ut"][0]).max() < 4.0       # soft iron shifts min/max by a few µT


def test_refuses_a_recording_without_rotation(tmp_path):
    path, tr = capture(tmp_path, "static", 5.0)
    t, acc, gyr, mag = arrays(path)
    with pytest.raises(C.CoverageError, match="Earth field"):
        C.hard_iron_minmax(mag)
    with pytest.raises(C.CoverageError):
        C.fit_ellipsoid(mag)
    # what eq. (1) would have returned: hard iron + the Earth field in sensor axes, not the hard iron
    h = C.hard_iron_minmax(mag, check=False)
    assert np.linalg.norm(h - tr["hard_iron_ut"][0]) > 30.0


def test_refuses_a_single_axis_turn(tmp_path):
    path, _ = capture(tmp_path, "oscillation_z", 10.0)
    _, _, _, mag = arrays(path)
    with pytest.raises(C.CoverageError, match="calibration rotation"):
        C.fit_ellipsoid(mag)
    # a full turn about one axis only: the two horizontal axes swing, the third does not
    t = np.linspace(0, 2 * np.pi, 400)
    ring = np.c_[20 * np.cos(t), 20 * np.sin(t), np.full_like(t, 45.0)] + np.array([5.0, -3.0, 2.0])
    with pytest.raises(C.CoverageError, match="swing"):
        C.fit_ellipsoid(ring)


def test_gyro_bias_and_rest_noise_at_rest(tmp_path):
    path, tr = capture(tmp_path, "static", 8.0, seed=4)
    t, acc, gyr, mag = arrays(path)
    rest = C.rest_segments(acc, gyr, 0.01)
    assert rest.mean() > 0.9
    b = gyr[rest].mean(0)
    np.testing.assert_allclose(b, tr["gyr_bias_rads"][:, 0].mean(0), atol=math.radians(0.03))
    n = int(0.5 / 0.01)
    sigma = np.nanmedian(C.moving_std(acc, n)[rest])
    # vector σ of white noise with the simulated per-axis σ (quantisation adds LSB²/12 per axis)
    expect = math.sqrt(3 * (tr["acc_noise_mps2"][0] ** 2 + 0.01 ** 2 / 12))
    assert sigma == pytest.approx(expect, rel=0.15)


def test_moving_std_hand_values():
    x = np.array([[0, 0, 0], [2, 0, 0], [0, 0, 0], [2, 0, 0]], float)
    s = C.moving_std(x, 2)
    assert math.isnan(s[0])
    np.testing.assert_allclose(s[1:], [1.0, 1.0, 1.0])


def test_toml_round_trip(tmp_path):
    cal = C.ImuCalibration(imu=1, hard_iron_ut=(1.5, -2.0, 3.25), soft_iron=((1.01, 0.0, 0.002),
                           (0.0, 0.99, 0.0), (0.002, 0.0, 1.0)), field_ut=49.5, gyr_bias_rads=(1e-3, -2e-3, 0.0),
                           acc_rest_noise_mps2=0.02, gyr_rest_noise_rads=1e-3, zupt_th_mps2=0.025,
                           notes='a "quoted" note')
    p = tmp_path / "c.toml"
    C.write_calibration(p, [cal, C.ImuCalibration(imu=0)])
    back = C.load_calibration(p)
    assert back[1] == cal
    assert math.isnan(back[0].field_ut)
    assert back[1].apply_mag((1.5, -2.0, 3.25)) == (0.0, 0.0, 0.0)
    bad = tmp_path / "bad.toml"
    bad.write_text("[[imu]]\nimu = 0\nhard_iron = [0, 0, 0]\n")
    with pytest.raises(ValueError, match="unknown keys"):
        C.load_calibration(bad)


def test_main_calibrate_writes_a_loadable_file(magcal, tmp_path):
    path, tr = magcal
    out = tmp_path / "calib.toml"
    rc = main_calibrate(argparse.Namespace(source=str(path), out=str(out), imu=None, duration=0.0))
    assert rc == 0
    cals = C.load_calibration(out)
    assert sorted(cals) == [0, 1]
    for i in (0, 1):
        np.testing.assert_allclose(cals[i].hard_iron_ut, tr["hard_iron_ut"][i], atol=1.0)
        assert cals[i].zupt_th_mps2 == pytest.approx(C.ZUPT_FACTOR * cals[i].acc_rest_noise_mps2)
        assert cals[i].rest_s > 1.0
        # the turn-on bias drifts slowly (random walk, temperature): compare with its mean at rest
        np.testing.assert_allclose(cals[i].gyr_bias_rads, tr["gyr_bias_rads"][:, i].mean(0),
                                   atol=math.radians(0.05))


def test_main_calibrate_refuses_static_and_non_capture(tmp_path):
    path, _ = capture(tmp_path, "static", 4.0)
    out = tmp_path / "x.toml"
    assert main_calibrate(argparse.Namespace(source=str(path), out=str(out), imu=None, duration=0.0)) == 3
    assert not out.exists()
    # a live source needs a recording time
    assert main_calibrate(argparse.Namespace(source="/dev/ttyNOPE0", out=str(out), imu=None,
                                             duration=0.0)) == 2
    assert not out.exists()


def test_calibrate_from_our_tlog_and_from_a_live_source(magcal, tmp_path):
    """The same fit from a tlog recorded by the service (raw board frames) and from a sim:// source."""
    path, tr = magcal
    from vimu_mav.tlog import TlogWriter
    tl = tmp_path / "session.tlog"
    events, _ = protocol.decode_all(path.read_bytes())
    with TlogWriter(tl) as w:
        for k, ev in enumerate(events):
            w.write_board_event(ev, 1_700_000_000_000_000 + k * 1000)
    out = tmp_path / "from_tlog.toml"
    assert main_calibrate(argparse.Namespace(source=str(tl), out=str(out), imu=[1], duration=0.0)) == 0
    cals = C.load_calibration(out)
    assert sorted(cals) == [1]
    np.testing.assert_allclose(cals[1].hard_iron_ut, tr["hard_iron_ut"][1], atol=1.0)
    out2 = tmp_path / "from_sim.toml"
    url = "sim://mag_cal?duration=60&seed=7&realtime=0"
    assert main_calibrate(argparse.Namespace(source=url, out=str(out2), imu=None, duration=0.0)) == 0
    assert sorted(C.load_calibration(out2)) == [0, 1]
