"""Replay: determinism, third-party tlogs, record → replay equals live, golden sessions in tlogs/."""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from vimu_mav.replay import detect, replay  # noqa: E402
from vimu_mav.sim import SimConfig, write_capture  # noqa: E402
from vimu_mav.tlog import TlogReader, read_autopilot_tlog  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PUBLIC = ROOT.parent / "shared" / "tlogs-public"
OURS = (1, 1)      # standalone identity of the embedded default: system 1, component 1


def _outputs(path: Path, ident=OURS) -> list[tuple[str, bytes]]:
    return [(m.get_type(), bytes(m.get_msgbuf())) for _, m in TlogReader(path)
            if (m.get_srcSystem(), m.get_srcComponent()) == ident and m.get_type() != "TUNNEL"]


@pytest.fixture(scope="module")
def flight_capture(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("cap") / "flight.bin"
    write_capture(SimConfig(scenario="flight", duration_s=20.0, seed=3), p)
    return p


def test_capture_replay_is_byte_identical(flight_capture, tmp_path):
    a, b = tmp_path / "a.tlog", tmp_path / "b.tlog"
    sa = replay(flight_capture, a)
    replay(flight_capture, b)
    assert sa.kind == "capture" and sa.epochs > 1500
    assert a.read_bytes() == b.read_bytes()
    types = {t for t, _ in _outputs(a)}
    assert {"HEARTBEAT", "SYS_STATUS", "ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "ODOMETRY"} <= types


def test_replayed_attitude_matches_simulator_truth(flight_capture, tmp_path):
    """ATTITUDE_QUATERNION of a replayed capture against the simulator's truth: inclination (roll/pitch)
    only — the simulated magnetometers carry uncalibrated hard-iron offsets here, so heading is the
    calibration's business (tests of calib.py), not the replay's."""
    out = tmp_path / "o.tlog"
    replay(flight_capture, out)
    truth = np.load(str(flight_capture) + ".truth.npz")
    t_us = truth["t_us"]
    q = truth["q_nb"]
    errs = []
    for _, m in TlogReader(out):
        if m.get_type() != "ATTITUDE_QUATERNION" or m.time_boot_ms < 5000:
            continue
        k = min(int(np.searchsorted(t_us, m.time_boot_ms * 1000)), len(t_us) - 1)
        w, x, y, z = q[k]
        qe = np.array([m.q1, m.q2, m.q3, m.q4])
        # error quaternion q_est ⊗ q_true*, its inclination part 2·acos(√(w² + z²)) (BROAD's metric)
        ew = qe[0] * w + qe[1] * x + qe[2] * y + qe[3] * z
        ez = -qe[0] * z - qe[1] * y + qe[2] * x + qe[3] * w
        errs.append(math.degrees(2 * math.acos(min(1.0, math.sqrt(ew * ew + ez * ez)))))
    rmse = math.sqrt(np.mean(np.square(errs)))
    assert len(errs) > 500
    assert rmse < 4.0, rmse


@pytest.mark.parametrize("name", ["dronekit_test.tlog", "dronekit_flight.tlog", "ardusub_small.tlog",
                                  "ardusub_2023-04-18_baddata.tlog", "uavlogviewer_vtol.tlog"])
def test_public_tlogs_replay(name, tmp_path):
    src = PUBLIC / name
    if not src.exists():
        pytest.skip("../shared/tlogs-public is not available")
    assert detect(src) == "autopilot"
    out = tmp_path / "out.tlog"
    st = replay(src, out)
    assert st.samples > 0 and st.epochs > 0
    outs = _outputs(out)
    assert any(t == "ATTITUDE" for t, _ in outs)
    assert TlogReader(out).counters.bad == 0


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def test_arducopter_flight_tilt_against_autopilot(tmp_path):
    """Real ArduCopter flight (two IMU streams, ~2.9 Hz): our fused tilt against the autopilot's EKF
    ATTITUDE where the vehicle is quasi-static (|a| within 5 % of g, as ../shared/tlogs-public/README.md
    measured its baseline: accel-only tilt of SCALED_IMU2 is 0.15 / 1.7 deg median roll / pitch)."""
    src = PUBLIC / "dronekit_flight.tlog"
    if not src.exists():
        pytest.skip("../shared/tlogs-public is not available")
    out = tmp_path / "out.tlog"
    replay(src, out)
    ref = [(it.t_us, it.roll_rad, it.pitch_rad) for _, it in read_autopilot_tlog(src)
           if type(it).__name__ == "ReferenceAttitude"]
    ref_t = np.array([r[0] for r in ref])
    quasi = {}
    for _, it in read_autopilot_tlog(src):
        if type(it).__name__ == "BodyImuSample":
            n = math.sqrt(sum(a * a for a in it.acc_mps2))
            quasi[it.t_us // 1000] = abs(n - 9.80665) < 0.05 * 9.80665
    d_roll, d_pitch = [], []
    for _, m in TlogReader(out):
        if m.get_type() != "ATTITUDE" or (m.get_srcSystem(), m.get_srcComponent()) != OURS:
            continue
        if not quasi.get(m.time_boot_ms, False):
            continue
        k = int(np.argmin(np.abs(ref_t - m.time_boot_ms * 1000)))
        if abs(ref_t[k] - m.time_boot_ms * 1000) > 60_000:
            continue
        d_roll.append(math.degrees(_wrap(m.roll - ref[k][1])))
        d_pitch.append(math.degrees(_wrap(m.pitch - ref[k][2])))
    assert len(d_roll) > 200
    med_r, med_p = np.median(np.abs(d_roll)), np.median(np.abs(d_pitch))
    p90_r, p90_p = np.percentile(np.abs(d_roll), 90), np.percentile(np.abs(d_pitch), 90)
    print(f"quasi-static n={len(d_roll)}: |roll| median {med_r:.2f} p90 {p90_r:.2f}; "
          f"|pitch| median {med_p:.2f} p90 {p90_p:.2f} deg")
    assert med_r < 1.5 and med_p < 2.5
    # measured: |roll| median 0.97 p90 2.40, |pitch| median 1.87 p90 2.23 deg with the estimator's
    # tau_acc_s of 3 s for autopilot telemetry ([replay] autopilot_tau_acc_s; with the service's 10 s:
    # p90 5.90 / 3.41, see replay.autopilot_estimator). SCALED_IMU2, arriving after SCALED_IMU with a time
    # 1 ms before it, joins its epoch. IMU2 is excluded for NOISE at 135 s, rightly: at rest (130-300 s)
    # its second differences are 3-9x IMU1's in gyro and 5x in accel (rms), 10-80x in power against the
    # 6x rule; in flight both are dominated by motion at 2.9 Hz.
    assert p90_r < 3.5 and p90_p < 3.5


def test_autopilot_telemetry_takes_its_own_inclination_time_constant():
    """[replay] autopilot_tau_acc_s replaces the estimator's tau_acc_s on autopilot tlogs only; 0 keeps it."""
    from vimu_mav.config import ConfigError, parse_config
    from vimu_mav.replay import autopilot_estimator
    src = "[source]\nurl = \"sim://flight\"\n"
    base = src + "[estimator]\nmethod = \"quaternion\"\ntau_acc_s = 10.0\n"
    assert autopilot_estimator(parse_config(base)).estimator.params.tau_acc_s == 3.0
    assert parse_config(base).estimator.params.tau_acc_s == 10.0          # the service's own run keeps it
    # its error between snapshots is the sampling's, the same on every autopilot IMU: not scaled with them
    assert parse_config(base).estimator.tau_acc_scaling
    assert not autopilot_estimator(parse_config(base)).estimator.tau_acc_scaling
    kept = parse_config(base + "[replay]\nautopilot_tau_acc_s = 0.0\n")
    assert autopilot_estimator(kept).estimator.params.tau_acc_s == 10.0
    paper = parse_config(src + "[estimator]\nmethod = \"paper\"\n")
    assert autopilot_estimator(paper) == paper                            # no tau_acc_s there
    with pytest.raises(ConfigError, match="autopilot_tau_acc_s"):
        parse_config(src + "[replay]\nautopilot_tau_acc_s = -1.0\n")


def test_replay_cli(flight_capture, tmp_path):
    out = tmp_path / "cli.tlog"
    r = subprocess.run([sys.executable, "-m", "vimu_mav", "replay", str(flight_capture), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "capture" in r.stdout and out.stat().st_size > 0


def test_replay_bad_input_is_a_clear_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "vimu_mav", "replay", str(tmp_path / "missing.tlog"), "--out",
                        str(tmp_path / "o.tlog")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "missing.tlog" in r.stderr
    assert not (tmp_path / "o.tlog").exists()
