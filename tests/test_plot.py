"""`vimu-mav plot`: figures from a tlog written with the project's TlogWriter, and the computations."""
from __future__ import annotations

import argparse
import logging
import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402

from vimu_mav import plot  # noqa: E402

from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
from vimu_mav.rotations import quat_from_euler, quat_rotate, quat_conj  # noqa: E402
from vimu_mav.tlog import TlogWriter  # noqa: E402

G = 9.80665
MAG_NED_UT = (20.0, 0.0, 45.0)
ROLL_AMP = math.radians(20.0)
F_HZ = 0.2


def _truth(t: float) -> tuple[float, float]:
    """Roll angle (rad) and roll rate (rad/s) of the synthetic motion (pitch = yaw = 0)."""
    w = 2 * math.pi * F_HZ
    return ROLL_AMP * math.sin(w * t), ROLL_AMP * w * math.cos(w * t)


def write_session(path, duration_s: float = 20.0, dead_reckoning: bool = True, per_imu: bool = True,
                  named: bool = True) -> None:
    """A tlog as the service writes it: our component (1, 1) plus an autopilot (1, 1 is us; 1, 2 other)."""
    us = M.MAVLink(None, 1, 1)
    other = M.MAVLink(None, 1, 50)          # another component's ATTITUDE must not mix in
    t0_us = 1_700_000_000_000_000
    with TlogWriter(path, clock_us=lambda: 0) as w:
        def put(mav, msg, t):
            w.write(msg.pack(mav), t_us=t0_us + int(t * 1e6))
        n = int(duration_s * 50)
        for k in range(n):
            t = k / 50.0
            roll, p = _truth(t)
            q = quat_from_euler(roll, 0.0, 0.0)
            acc = quat_rotate(quat_conj(q), (0.0, 0.0, -G))
            mag = np.asarray(quat_rotate(quat_conj(q), MAG_NED_UT)) / 100.0
            t_us = int(t * 1e6)
            put(us, M.MAVLink_attitude_message(t_us // 1000, roll, 0.0, 0.0, p, 0.0, 0.0), t)
            put(other, M.MAVLink_attitude_message(t_us // 1000, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0), t)
            for imu_id in ((0, 1, 2) if per_imu else (0,)):
                put(us, M.MAVLink_highres_imu_message(t_us, *acc, p, 0.0, 0.0, *mag, 0, 0, 0, 25.0,
                                                      0x1FF | 0x1000, imu_id), t)
            if k % 2 == 0:      # 25 Hz ODOMETRY
                if dead_reckoning:
                    x, y = 2.0 * math.cos(0.3 * t), 2.0 * math.sin(0.3 * t)
                    vn, ve = -0.6 * math.sin(0.3 * t), 0.6 * math.cos(0.3 * t)
                    vb = quat_rotate(quat_conj(q), (vn, ve, 0.0))
                else:
                    x = y = float("nan")
                    vb = (float("nan"),) * 3
                put(us, M.MAVLink_odometry_message(t_us, M.MAV_FRAME_LOCAL_FRD, M.MAV_FRAME_BODY_FRD, x, y, 0.0,
                                                   list(q), *vb, p, 0.0, 0.0, [float("nan")] * 21,
                                                   [float("nan")] * 21, 0, 0, 100), t)
            if k % 25 == 0 and named:  # 2 Hz weights and health; IMU2 excluded 8..12 s
                bad = 8.0 <= t < 12.0
                for i, (wt, st) in enumerate(((1.0 if bad else 0.5, 0), (0.0 if bad else 0.5, 2 if bad else 0))):
                    put(us, M.MAVLink_named_value_float_message(t_us // 1000, f"IMU{i + 1}_W".encode(), wt), t)
                    put(us, M.MAVLink_named_value_float_message(t_us // 1000, f"IMU{i + 1}_ST".encode(), st), t)
                put(us, M.MAVLink_named_value_float_message(t_us // 1000, b"VIMU_NUSED", 1 if bad else 2), t)
            if k % 50 == 0:      # 1 Hz heartbeat; rest (STANDBY) in the first 3 s
                put(us, M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_GENERIC, 0, 0,
                                                    M.MAV_STATE_STANDBY if t < 3 else M.MAV_STATE_ACTIVE, 3), t)
            if k == 400:
                put(us, M.MAVLink_statustext_message(M.MAV_SEVERITY_ERROR, b"vIMU: IMU2 HEALTHY->EXCLUDED STUCK"),
                    t)


def test_load_series_keeps_our_component_only(tmp_path):
    path = tmp_path / "s.tlog"
    write_session(path, duration_s=4.0)
    s = plot.load_series(path)
    assert len(s.att_t_s) == 200                     # the other component's 200 ATTITUDE are not ours
    assert max(abs(r[0]) for r in s.att_rpy_rad) < ROLL_AMP + 1e-6
    assert sorted(s.imu) == [0, 1, 2] and s.imu_indices == [0, 1]
    assert s.hb_rest[:3] == [True, True, True] and s.hb_rest[3] is False
    t, w = s.named_series("IMU2_W")
    assert len(t) == 8 and w[0] == 0.5
    # ODOMETRY velocity is sent in body FRD and read back in NED
    v = np.asarray(s.odo_vel_ned_mps)
    np.testing.assert_allclose(v[0], (0.0, 0.6, 0.0), atol=1e-6)


def test_gyro_only_integration_and_accel_reference_match_the_truth():
    t = np.arange(0, 10, 0.002)
    truth = np.array([_truth(x) for x in t])
    gyr = np.column_stack([truth[:, 1], np.zeros_like(t), np.zeros_like(t)])
    rpy = plot.gyro_only_attitude((1.0, 0.0, 0.0, 0.0), t, gyr)
    assert np.max(np.abs(rpy[:, 0] - truth[:, 0])) < math.radians(0.1)
    acc = np.array([quat_rotate(quat_conj(quat_from_euler(r, 0.0, 0.0)), (0, 0, -G)) for r in truth[:, 0]])
    rp = plot.accel_roll_pitch(acc)
    np.testing.assert_allclose(rp[:, 0], truth[:, 0], atol=1e-9)
    np.testing.assert_allclose(rp[:, 1], 0.0, atol=1e-9)


def _args(tlog, out):
    return argparse.Namespace(tlog=str(tlog), out=str(out))


def test_plot_writes_every_figure(tmp_path):
    pytest.importorskip("matplotlib")
    path = tmp_path / "s.tlog"
    write_session(path)
    out = tmp_path / "png"
    assert plot.main_plot(_args(path, out)) == 0
    names = sorted(p.name for p in out.glob("*.png"))
    assert names == ["faults_timeline.png", "fig5_complementary.png", "fig6_attitude_per_imu.png",
                     "fig7_velocity_zupt.png", "fig8_xy_position.png"]
    for p in out.glob("*.png"):
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, p


def test_figures_without_data_are_skipped_with_a_reason(tmp_path, caplog):
    pytest.importorskip("matplotlib")
    path = tmp_path / "s.tlog"
    write_session(path, duration_s=3.0, dead_reckoning=False, per_imu=False, named=False)
    out = tmp_path / "png"
    with caplog.at_level(logging.INFO, logger="vimu_mav.plot"):
        assert plot.main_plot(_args(path, out)) == 0
    assert sorted(p.name for p in out.glob("*.png")) == ["fig5_complementary.png"]
    text = caplog.text
    for fig in ("fig6 skipped", "fig7 skipped", "fig8 skipped", "fault timeline skipped"):
        assert fig in text


def test_no_figure_is_an_error(tmp_path):
    pytest.importorskip("matplotlib")
    path = tmp_path / "hb.tlog"
    mav = M.MAVLink(None, 1, 1)
    with TlogWriter(path, clock_us=lambda: 1) as w:
        w.write(M.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3).pack(mav), t_us=1)
    assert plot.main_plot(_args(path, tmp_path / "png")) == 1
    assert plot.main_plot(_args(tmp_path / "missing.tlog", tmp_path / "png")) == 2


SIM_RUN = """
[source]
url = "sim://shuttle_x?imus=2&rate=100&seed=1&duration=20&realtime=0"
[[imu]]
index = 0
rotation = "NONE"
lever_arm_m = [0.02, -0.015, 0.0]
[[imu]]
index = 1
rotation = "ROLL_180_YAW_90"
lever_arm_m = [-0.02, 0.015, 0.005]
[navigation]
dead_reckoning = true
[mavlink]
endpoints = []
[mavlink.rates]
highres_imu_per_imu_hz = 10.0
named_value_hz = 2.0
[tlog]
path = "sim.tlog"
[service]
param_file = "params.json"
"""


def write_sim_run_config(directory) -> "os.PathLike[str]":
    """A config for `vimu-mav run` on the simulator, as fast as it goes, recording a tlog in ``directory``."""
    p = directory / "sim.toml"
    p.write_text(SIM_RUN)
    return p


def test_plot_from_a_simulated_service_run(tmp_path):
    pytest.importorskip("matplotlib")
    pytest.importorskip("vimu_mav.service")
    import subprocess
    import sys
    cfg = write_sim_run_config(tmp_path)
    env = dict(os.environ, STATE_DIRECTORY=str(tmp_path))
    r = subprocess.run([sys.executable, "-m", "vimu_mav", "run", "--config", str(cfg)], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    tlog = tmp_path / "sim.tlog"
    series = plot.load_series(tlog)
    assert 19.0 < series.att_t_s[-1] < 21.0          # sample time, not the (faster) wall clock
    out = tmp_path / "png"
    assert plot.main_plot(_args(tlog, out)) == 0
    names = sorted(p.name for p in out.glob("*.png"))
    assert names == ["faults_timeline.png", "fig5_complementary.png", "fig6_attitude_per_imu.png",
                     "fig7_velocity_zupt.png", "fig8_xy_position.png"]
    assert all(p.stat().st_size > 10_000 for p in out.glob("*.png"))
    assert any(series.hb_rest)                          # the scenario's rests: ZUPT intervals drawn


def test_per_imu_rerun_from_recorded_raw_samples():
    """Figs. 6 and 8 from one of our tlogs: the recorded raw samples re-run at output level give each
    IMU's own attitude and position beside the fused ones, at the full sample rate."""
    from vimu_mav.plot import rerun_raw
    tl = ROOT / "tlogs" / "sim_flight.tlog"
    r = rerun_raw(tl)
    assert r is not None and len(r.t_s) > 1500
    assert sorted(r.imu_pos_ned_m) == [0, 1]
    for k in (0, 1):
        assert len(r.imu_pos_ned_m[k]) == len(r.t_s) == len(r.imu_rpy_rad[k])
        rpy = np.asarray(r.imu_rpy_rad[k])
        assert np.all(np.abs(np.degrees(rpy[100:, :2])) < 10.0)     # a level flight: small roll, pitch
    # the fused track lies between the single-IMU tracks on average (output-level eqs. 9-10)
    f = np.asarray(r.fused_pos_ned_m)
    p0, p1 = np.asarray(r.imu_pos_ned_m[0]), np.asarray(r.imu_pos_ned_m[1])
    lo, hi = np.minimum(p0, p1), np.maximum(p0, p1)
    inside = np.mean(np.all((f[:, :2] >= lo[:, :2] - 1e-9) & (f[:, :2] <= hi[:, :2] + 1e-9), axis=1))
    assert inside > 0.9


def test_a_third_party_tlog_has_no_rerun():
    from vimu_mav.plot import rerun_raw
    src = ROOT.parent / "shared" / "tlogs-public" / "dronekit_test.tlog"
    if not src.exists():
        pytest.skip("../shared is not available")
    assert rerun_raw(src) is None
