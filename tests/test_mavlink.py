"""MavComponent: streams on sample time, identity, SYS_STATUS bits, STATUSTEXT, ODOMETRY, commands,
TIMESYNC, the QGC handshake; and a real pymavlink client in another process (and MAVProxy if installed)."""
from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import json  # noqa: E402
import math  # noqa: E402
import shutil  # noqa: E402
import socket  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402

import pytest  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402

from vimu_mav.endpoints import Router, open_endpoint  # noqa: E402
from vimu_mav.mavlink import (ODOM_ARDUPILOT, ODOM_PX4, Identity, MavComponent, OdometryConfig,  # noqa: E402
                              RateScheduler, Rates, TextLimit, mavlink_param_specs, quat_to_euler,
                              ut_index)
from vimu_mav.params import ParamRegistry  # noqa: E402
from vimu_mav.samples import (BodyImuSample, BoardStatus, Epoch, FaultReason, Health, ImuConfigStatus,  # noqa: E402
                              ImuHealth, NavState, VirtualImuSample)
from vimu_mav.tlog import TlogReader  # noqa: E402

T0 = 5_000_000


def quat_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def make_epoch(t_us: int, states: tuple[Health, ...] = (Health.HEALTHY, Health.HEALTHY), *,
               reasons: tuple[FaultReason, ...] | None = None, q=(1.0, 0.0, 0.0, 0.0), degraded=False,
               n_used: int | None = None, mag_excluded: tuple[bool, ...] | None = None, reset_counter=0,
               vel=(0.0, 0.0, 0.0), pos=(0.0, 0.0, 0.0), att_var=(1e-4, 1e-4, 4e-4), events=()) -> Epoch:
    reasons = reasons or tuple(FaultReason.NONE for _ in states)
    mag_excluded = mag_excluded or tuple(False for _ in states)
    used = [s != Health.EXCLUDED for s in states]
    w = [1.0 / max(1, sum(used)) if u else 0.0 for u in used]
    health = tuple(ImuHealth(k, s, w[k], w[k], reasons[k], mag_excluded[k]) for k, s in enumerate(states))
    v = VirtualImuSample(t_us, (0.1, -0.2, -9.8), (0.01, 0.02, -0.03), (20.0, 1.0, 45.0), (1e-3, 1e-3, 1e-3),
                         (1e-5, 2e-5, 3e-5), health, degraded, sum(used) if n_used is None else n_used, 25.0)
    nav = NavState(t_us, q, (0.01, 0.02, -0.03), vel, pos, att_var, (0.01, 0.02, 0.03), (1.0, 2.0, 3.0),
                   False, reset_counter)
    per = tuple(BodyImuSample(k, t_us, (0.1 * k, 0.0, -9.8), (0.0, 0.001 * k, 0.0), (20.0, 1.0, 45.0) if k else None)
                for k in range(len(states)))
    return Epoch(t_us, v, nav, per, events=tuple(events))


def run(comp: MavComponent, n: int, dt_us: int = 10_000, t0: int = T0, **kw) -> list:
    out = []
    for i in range(n):
        out += comp.on_epoch(make_epoch(t0 + i * dt_us, **kw))
    return out


def decode(msgs) -> list:
    """Round-trip through the wire: what a receiver sees."""
    p = M.MAVLink(None)
    out = []
    for m in msgs:
        out.append(p.decode(bytearray(m.get_msgbuf())))
    return out


def cmd(command: int, *params: float, ts=1, tc=1, src=(255, 190)):
    p = list(params) + [0.0] * (7 - len(params))
    m = M.MAVLink_command_long_message(ts, tc, command, 0, *p)
    m.pack(M.MAVLink(None, *src))
    return decode([m])[0]


def msg_from(m, src=(255, 190)):
    m.pack(M.MAVLink(None, *src))
    return decode([m])[0]


# --------------------------------------------------------------------------------------------- unit

def test_scheduler_rate_exact_on_sample_time_and_restarts_after_gap():
    s = RateScheduler()
    s.set_rate("A", 30.0)
    fired = [t for t in range(0, 10_000_000, 10_000) if s.due("A", t)]
    assert abs(len(fired) - 300) <= 1
    # after a 5 s silence it does not burst
    burst = [t for t in range(15_000_000, 15_100_000, 10_000) if s.due("A", t)]
    assert len(burst) <= 4


def test_next_due_us_says_exactly_which_epochs_carry_an_output():
    """The live loop leaves the epochs before ``next_due_us`` unprocessed until then: it must be exact —
    an epoch before it sends nothing, the first at or after it sends a scheduled stream."""
    from vimu_mav.mavlink import DUE_NOW
    comp = MavComponent(Identity.vehicle(), Rates(attitude_hz=50, odometry_hz=30, highres_imu_per_imu_hz=7))
    assert comp.next_due_us() == DUE_NOW                 # nothing fired yet: the first epoch sends
    carried = 0
    for i in range(3000):                                # 7.5 s of 400 Hz epochs with jitter
        t = T0 + i * 2500 + (37 * i) % 23
        due = comp.next_due_us()
        out = comp.on_epoch(make_epoch(t))
        assert bool(out) == (t >= due), (i, t, due, [m.get_type() for m in out])
        carried += bool(out)
    assert 450 < carried < 700                           # 50, 30, 7 and 1 Hz streams, partly on the same epochs
    # a command that resets a schedule, and a waiting STATUSTEXT, make the next epoch due
    comp.on_message(msg_from(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 10_000)))
    assert comp.next_due_us() == DUE_NOW
    comp.on_epoch(make_epoch(T0 + 3000 * 2500))
    assert comp.next_due_us() > T0 + 3000 * 2500
    comp.statustext(M.MAV_SEVERITY_INFO, "hello")
    assert comp.next_due_us() == DUE_NOW
    assert any(m.get_type() == "STATUSTEXT" for m in comp.on_epoch(make_epoch(T0 + 3001 * 2500)))
    # the scheduler's view: off streams never count; the cached earliest follows every change
    s = RateScheduler()
    s.set_rate("A", 0.0)
    assert s.earliest_us(("A",)) is None and s.next_us("A") is None
    s.set_rate("B", 100.0)
    assert s.earliest_us(("A", "B")) == DUE_NOW
    assert s.due("B", 1000) and s.earliest_us(("A", "B")) == 11_000
    assert not s.due("B", 10_999) and s.earliest_us(("A", "B")) == 11_000
    s.set_rate("A", 1000.0)
    assert s.earliest_us(("A", "B")) == DUE_NOW


def test_streams_at_configured_rates_measured_on_time_fields():
    comp = MavComponent(Identity.vehicle(), Rates(attitude_hz=25, highres_imu_hz=50, highres_imu_per_imu_hz=10,
                                                  odometry_hz=20, sys_status_hz=2))
    got = decode(run(comp, 1000))     # 10 s at 100 Hz epochs
    by = {}
    for m in got:
        key = (m.get_type(), getattr(m, "id", None) if m.get_type() == "HIGHRES_IMU" else None)
        by.setdefault(key, []).append(m)
    span = 10.0

    def rate(key, tf):
        ts = [getattr(m, tf) for m in by[key]]
        unit = 1e-3 if tf == "time_boot_ms" else 1e-6
        return (len(ts) - 1) / ((ts[-1] - ts[0]) * unit)

    assert rate(("ATTITUDE", None), "time_boot_ms") == pytest.approx(25, rel=0.05)
    assert rate(("ATTITUDE_QUATERNION", None), "time_boot_ms") == pytest.approx(50, rel=0.05)
    assert rate(("HIGHRES_IMU", 0), "time_usec") == pytest.approx(50, rel=0.05)
    assert rate(("HIGHRES_IMU", 1), "time_usec") == pytest.approx(10, rel=0.05)
    assert rate(("HIGHRES_IMU", 2), "time_usec") == pytest.approx(10, rel=0.05)
    assert rate(("ODOMETRY", None), "time_usec") == pytest.approx(20, rel=0.05)
    assert len(by[("HEARTBEAT", None)]) == pytest.approx(1 * span, abs=1)
    assert len(by[("SYS_STATUS", None)]) == pytest.approx(2 * span, abs=1)
    nvf = Counter(m.name for m in by[("NAMED_VALUE_FLOAT", None)])
    assert nvf["IMU1_W"] >= span and nvf["IMU2_W"] >= span       # ≥ 1 Hz per IMU weight
    assert ("HIGHRES_IMU", 3) not in by


def test_replay_is_byte_identical_and_never_reads_the_clock(monkeypatch):
    a = b"".join(bytes(m.get_msgbuf()) for m in run(MavComponent(seq_start=7), 300))
    comp = MavComponent(seq_start=7)      # (pymavlink's constructor notes its start time; packing does not)
    for name in ("time", "monotonic", "time_ns", "perf_counter"):
        monkeypatch.setattr(time, name, lambda: (_ for _ in ()).throw(AssertionError("clock read")))
    b = b"".join(bytes(m.get_msgbuf()) for m in run(comp, 300))
    assert a == b and len(a) > 10_000
    assert a[4] == 7     # MAVLink 2 seq byte of the first packet


def test_encoded_values_si_gauss_fields_updated_and_attitude():
    q = quat_from_euler(0.3, -0.2, 1.0)
    comp = MavComponent()
    got = decode(comp.on_epoch(make_epoch(T0, q=q)))
    by = {}
    for m in got:
        by.setdefault(m.get_type(), []).append(m)
    att = by["ATTITUDE"][0]
    assert (att.roll, att.pitch, att.yaw) == pytest.approx((0.3, -0.2, 1.0), abs=1e-5)
    assert att.time_boot_ms == T0 // 1000
    aq = by["ATTITUDE_QUATERNION"][0]
    assert (aq.q1, aq.q2, aq.q3, aq.q4) == pytest.approx(q, abs=1e-6)
    hr = [m for m in by["HIGHRES_IMU"] if m.id == 0][0]
    assert (hr.xacc, hr.yacc, hr.zacc) == pytest.approx((0.1, -0.2, -9.8), abs=1e-5)
    assert (hr.xmag, hr.ymag, hr.zmag) == pytest.approx((0.20, 0.01, 0.45), abs=1e-6)   # µT → gauss
    assert hr.fields_updated == 0x1FF | 0x1000 and hr.temperature == pytest.approx(25.0)
    assert roundtrip_euler(q) == pytest.approx((0.3, -0.2, 1.0), abs=1e-9)


def roundtrip_euler(q):
    return quat_to_euler(q)


def test_physical_imu_without_mag_clears_mag_bits():
    comp = MavComponent(rates=Rates(highres_imu_per_imu_hz=10))
    got = decode(comp.on_epoch(make_epoch(T0)))
    per = {m.id: m for m in got if m.get_type() == "HIGHRES_IMU" and m.id > 0}
    assert set(per) == {1, 2}
    assert per[1].fields_updated & 0x1C0 == 0 and per[2].fields_updated & 0x1C0 == 0x1C0
    assert per[2].xacc == pytest.approx(0.1)


def test_identity_standalone_vs_companion_and_sysid_learning():
    hb = [m for m in decode(MavComponent(Identity.vehicle(3)).on_epoch(make_epoch(T0)))
          if m.get_type() == "HEARTBEAT"][0]
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (3, 1)
    assert hb.type == M.MAV_TYPE_QUADROTOR and hb.autopilot == M.MAV_AUTOPILOT_GENERIC

    comp = MavComponent(Identity.companion())
    # a GCS heartbeat must not be taken for the autopilot
    comp.on_message(msg_from(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)))
    assert comp.sysid == 1 and comp.autopilot is None
    comp.on_message(msg_from(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                         0, 0, 0, 3), src=(42, 1)))
    assert comp.sysid == 42 and comp.autopilot == (42, 1)
    hb = [m for m in decode(comp.on_epoch(make_epoch(T0))) if m.get_type() == "HEARTBEAT"][0]
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (42, M.MAV_COMP_ID_IMU)
    assert hb.autopilot == M.MAV_AUTOPILOT_INVALID and hb.type == M.MAV_TYPE_ONBOARD_CONTROLLER
    with pytest.raises(ValueError):
        Identity.companion(compid=1)


def test_sys_status_bits_per_imu_and_ahrs():
    S = M
    comp = MavComponent()
    st = [m for m in decode(comp.on_epoch(make_epoch(T0))) if m.get_type() == "SYS_STATUS"][0]
    all_bits = (S.MAV_SYS_STATUS_SENSOR_3D_GYRO | S.MAV_SYS_STATUS_SENSOR_3D_ACCEL | S.MAV_SYS_STATUS_SENSOR_3D_MAG
                | S.MAV_SYS_STATUS_SENSOR_3D_GYRO2 | S.MAV_SYS_STATUS_SENSOR_3D_ACCEL2
                | S.MAV_SYS_STATUS_SENSOR_3D_MAG2 | S.MAV_SYS_STATUS_AHRS)
    assert st.onboard_control_sensors_present == all_bits
    assert st.onboard_control_sensors_health == all_bits
    # IMU 2 excluded: its *2 bits are present but neither enabled nor healthy; AHRS still healthy
    e = make_epoch(T0, (Health.HEALTHY, Health.EXCLUDED), reasons=(FaultReason.NONE, FaultReason.STUCK))
    p, en, h = comp.sensor_bits(e)
    two = S.MAV_SYS_STATUS_SENSOR_3D_GYRO2 | S.MAV_SYS_STATUS_SENSOR_3D_ACCEL2 | S.MAV_SYS_STATUS_SENSOR_3D_MAG2
    assert p & two == two and en & two == 0 and h & two == 0
    assert h & S.MAV_SYS_STATUS_SENSOR_3D_GYRO and h & S.MAV_SYS_STATUS_AHRS
    # IMU 1 suspect for gyro disagreement only: its accel stays healthy, its gyro not
    e = make_epoch(T0, (Health.SUSPECT, Health.HEALTHY), reasons=(FaultReason.DISAGREE_GYR, FaultReason.NONE))
    _, _, h = comp.sensor_bits(e)
    assert not h & S.MAV_SYS_STATUS_SENSOR_3D_GYRO and h & S.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    # mag excluded on IMU 1 only
    e = make_epoch(T0, mag_excluded=(True, False))
    _, en, h = comp.sensor_bits(e)
    assert not en & S.MAV_SYS_STATUS_SENSOR_3D_MAG and h & S.MAV_SYS_STATUS_SENSOR_3D_MAG2
    # degraded: AHRS unhealthy, heartbeat CRITICAL
    e = make_epoch(T0, degraded=True)
    _, _, h = comp.sensor_bits(e)
    assert not h & S.MAV_SYS_STATUS_AHRS
    comp2 = MavComponent()
    hb = [m for m in decode(comp2.on_epoch(e)) if m.get_type() == "HEARTBEAT"][0]
    assert hb.system_status == M.MAV_STATE_CRITICAL
    # board I2C error counters go to errors_count1/2
    comp2.on_board_status(BoardStatus(0, T0, 1, 1, (ImuConfigStatus(12, 0, 0, 0, 0, 15, 5, 0, 7, 0, 100),
                                                    ImuConfigStatus(12, 0, 0, 0, 0, 15, 5, 0, 9, 0, 100))))
    st = [m for m in decode(run(comp2, 120, t0=T0 + 10_000)) if m.get_type() == "SYS_STATUS"][0]
    assert (st.errors_count1, st.errors_count2) == (7, 9)


def test_statustext_on_transitions_with_severity_and_rate_limit():
    comp = MavComponent(text_limit=TextLimit(burst=3, per_s=1.0, queue=50))
    texts = []
    seq = [Health.HEALTHY, Health.SUSPECT, Health.EXCLUDED, Health.READMITTING, Health.HEALTHY]
    t = T0
    for s in seq:
        for _ in range(150):     # 1.5 s per state: the bucket refills
            texts += [m for m in decode(comp.on_epoch(make_epoch(t, (Health.HEALTHY, s)))) if m.get_type() == "STATUSTEXT"]
            t += 10_000
    sev = [(m.text, m.severity) for m in texts]
    assert [x[1] for x in sev] == [M.MAV_SEVERITY_WARNING, M.MAV_SEVERITY_ERROR, M.MAV_SEVERITY_NOTICE,
                                   M.MAV_SEVERITY_INFO]
    assert "IMU2" in sev[1][0] and "EXCLUDED" in sev[1][0]
    # flapping 20 times within 0.2 s: only the burst goes out at once, the rest later, none lost
    comp = MavComponent(text_limit=TextLimit(burst=3, per_s=1.0, queue=50))
    first = []
    for i in range(20):
        s = Health.SUSPECT if i % 2 else Health.HEALTHY
        first += [m for m in decode(comp.on_epoch(make_epoch(T0 + i * 10_000, (Health.HEALTHY, s))))
                  if m.get_type() == "STATUSTEXT"]
    assert len(first) == 3
    later = [m for m in decode(run(comp, 3000, t0=T0 + 200_000)) if m.get_type() == "STATUSTEXT"]
    assert len(first) + len(later) == 20      # 19 flaps + the return to HEALTHY in run()
    # queue overflow: dropped messages are counted and announced
    comp = MavComponent(text_limit=TextLimit(burst=1, per_s=1.0, queue=4))
    for i in range(10):
        comp.statustext(M.MAV_SEVERITY_INFO, f"m{i}")
    out = [m.text for m in decode(run(comp, 1000)) if m.get_type() == "STATUSTEXT"]
    assert out[:4] == ["m6", "m7", "m8", "m9"] and "6 status texts dropped" in out[4]


def test_statustext_sends_the_most_severe_first_and_drops_the_least_severe():
    """Behind the rate limit the most severe pending text goes first (FIFO within a severity): a fallback's
    CRITICAL was held 5.7 s behind INFO texts queued before it. A full queue drops its oldest least severe
    text, or the new one when nothing pending is less severe."""
    comp = MavComponent(text_limit=TextLimit(burst=1, per_s=1.0, queue=6))
    for i in range(4):
        comp.statustext(M.MAV_SEVERITY_INFO, f"info{i}")
    comp.statustext(M.MAV_SEVERITY_CRITICAL, "crit0")
    comp.statustext(M.MAV_SEVERITY_WARNING, "warn0")
    comp.statustext(M.MAV_SEVERITY_CRITICAL, "crit1")     # full: info0 is dropped
    comp.statustext(M.MAV_SEVERITY_INFO, "info4")         # full: info1 is dropped
    sent = []
    for i in range(1000):
        t = T0 + i * 10_000
        sent += [(t - T0, m.text) for m in decode(comp.on_epoch(make_epoch(t))) if m.get_type() == "STATUSTEXT"]
    assert [x for _, x in sent[:6]] == ["crit0", "crit1", "warn0", "info2", "info3", "info4"]
    assert sent[0][0] == 0 and sent[1][0] == 1_000_000    # one token a second
    assert "2 status texts dropped" in sent[6][1]
    comp = MavComponent(text_limit=TextLimit(burst=1, per_s=1.0, queue=2))
    comp.statustext(M.MAV_SEVERITY_ERROR, "e0")
    comp.statustext(M.MAV_SEVERITY_ERROR, "e1")
    comp.statustext(M.MAV_SEVERITY_INFO, "late info")     # nothing pending is less severe: it is dropped
    out = [m.text for m in decode(run(comp, 500)) if m.get_type() == "STATUSTEXT"]
    assert out[:2] == ["e0", "e1"] and "1 status texts dropped" in out[2] and "late info" not in out
    comp = MavComponent(text_limit=TextLimit(burst=1, per_s=1.0, queue=0))    # no queue: each is dropped
    comp.statustext(M.MAV_SEVERITY_CRITICAL, "c")
    assert [m.text for m in decode(run(comp, 10)) if m.get_type() == "STATUSTEXT"] == ["vIMU: 1 status texts dropped"]


def test_events_and_degraded_texts():
    comp = MavComponent()
    out = [m for m in decode(comp.on_epoch(make_epoch(T0, degraded=True, events=("nav reset",))))
           if m.get_type() == "STATUSTEXT"]
    assert {m.text for m in out} == {"vIMU: DEGRADED, culprit unknown", "nav reset"}
    assert {m.severity for m in out} == {M.MAV_SEVERITY_CRITICAL, M.MAV_SEVERITY_INFO}


def test_odometry_px4_mode_nan_pos_vel_and_covariance_layout():
    comp = MavComponent(odometry=OdometryConfig(mode=ODOM_PX4))
    q = quat_from_euler(0.1, 0.2, 0.3)
    od = [m for m in decode(comp.on_epoch(make_epoch(T0, q=q, reset_counter=3))) if m.get_type() == "ODOMETRY"][0]
    assert od.frame_id == M.MAV_FRAME_LOCAL_NED and od.child_frame_id == M.MAV_FRAME_BODY_FRD
    assert all(math.isnan(x) for x in (od.x, od.y, od.z, od.vx, od.vy, od.vz))
    assert od.q == pytest.approx(list(q), abs=1e-6)
    pc = od.pose_covariance
    assert (pc[15], pc[18], pc[20]) == pytest.approx((1e-4, 1e-4, 4e-4))
    assert math.isnan(pc[0]) and math.isnan(pc[ut_index(0, 3)]) and pc[ut_index(3, 4)] == 0.0
    vc = od.velocity_covariance
    assert (vc[15], vc[18], vc[20]) == pytest.approx((1e-5, 2e-5, 3e-5))
    assert od.reset_counter == 3 and 1 <= od.quality <= 100
    assert [ut_index(i, i) for i in range(6)] == [0, 6, 11, 15, 18, 20]


def test_odometry_dead_reckoning_velocity_in_body_frame_and_ardupilot_frames():
    yaw = math.pi / 2                      # body x points east
    comp = MavComponent(odometry=OdometryConfig(mode=ODOM_ARDUPILOT, dead_reckoning=True))
    e = make_epoch(T0, q=quat_from_euler(0, 0, yaw), vel=(0.0, 2.0, 0.0), pos=(1.0, 2.0, 3.0))
    od = [m for m in decode(comp.on_epoch(e)) if m.get_type() == "ODOMETRY"][0]
    assert od.frame_id == M.MAV_FRAME_LOCAL_FRD and od.child_frame_id == M.MAV_FRAME_BODY_FRD
    assert (od.x, od.y, od.z) == pytest.approx((1.0, 2.0, 3.0))
    assert (od.vx, od.vy, od.vz) == pytest.approx((2.0, 0.0, 0.0), abs=1e-6)     # east speed = forward
    pc, vc = od.pose_covariance, od.velocity_covariance
    assert (pc[0], pc[6], pc[11]) == pytest.approx((1.0, 2.0, 3.0))
    # NED variances (0.01, 0.02, 0.03) seen from a body rotated 90° in yaw: x_body ↔ east
    assert (vc[0], vc[6], vc[11]) == pytest.approx((0.02, 0.01, 0.03), abs=1e-7)
    # quality reflects the estimate: worse attitude → lower quality, degraded capped, no IMU → -1
    good = comp.odometry_quality(make_epoch(T0, att_var=(math.radians(0.5) ** 2,) * 3))
    bad = comp.odometry_quality(make_epoch(T0, att_var=(math.radians(5) ** 2,) * 3))
    assert 100 >= good > bad >= 1
    assert comp.odometry_quality(make_epoch(T0, att_var=(1e-8,) * 3, degraded=True)) == 50
    assert comp.odometry_quality(make_epoch(T0, (Health.EXCLUDED, Health.EXCLUDED))) == -1
    assert comp.odometry_quality(make_epoch(T0, att_var=(math.nan,) * 3)) == 0


def test_set_message_interval_request_message_and_unsupported():
    comp = MavComponent()
    run(comp, 10)
    r = decode(comp.on_message(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 200_000)))
    assert r[0].get_type() == "COMMAND_ACK" and r[0].result == M.MAV_RESULT_ACCEPTED
    assert (r[0].target_system, r[0].target_component) == (255, 190)
    att = [m for m in decode(run(comp, 1000, t0=T0 + 100_000)) if m.get_type() == "ATTITUDE"]
    assert len(att) == pytest.approx(50, abs=1)
    r = decode(comp.on_message(cmd(M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE)))
    assert r[0].get_type() == "MESSAGE_INTERVAL" and r[0].interval_us == 200_000
    # disable, then back to the configured default
    comp.on_message(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1))
    assert not [m for m in run(comp, 100, t0=T0 + 20_000_000) if m.get_type() == "ATTITUDE"]
    comp.on_message(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 0))
    assert len([m for m in run(comp, 100, t0=T0 + 30_000_000) if m.get_type() == "ATTITUDE"]) == pytest.approx(50, abs=1)
    r = decode(comp.on_message(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GPS_RAW_INT, 1000)))
    assert r[0].result == M.MAV_RESULT_DENIED
    # HEARTBEAT cannot be switched off or set absurdly (the vehicle would drop off every GCS)
    for iv in (-1, 10_000_000, 1000):
        r = decode(comp.on_message(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, iv)))
        assert r[0].result == M.MAV_RESULT_DENIED
    r = decode(comp.on_message(cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 500_000)))
    assert r[0].result == M.MAV_RESULT_ACCEPTED
    r = decode(comp.on_message(cmd(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)))
    assert [m.get_type() for m in r] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    assert r[1].capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    r = decode(comp.on_message(cmd(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_ODOMETRY)))
    assert [m.get_type() for m in r] == ["COMMAND_ACK", "ODOMETRY"]
    r = decode(comp.on_message(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)))
    assert r[0].get_type() == "COMMAND_ACK" and r[0].result == M.MAV_RESULT_UNSUPPORTED
    assert r[0].command == M.MAV_CMD_COMPONENT_ARM_DISARM
    # not for us: another component, or a broadcast of something we do not implement
    assert comp.on_message(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, tc=100)) == []
    assert comp.on_message(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, tc=0)) == []
    assert comp.on_message(cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, ts=9)) == []
    # REQUEST_MESSAGE of a stream before any epoch: temporarily rejected
    r = decode(MavComponent().on_message(cmd(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_ATTITUDE)))
    assert r[0].result == M.MAV_RESULT_TEMPORARILY_REJECTED


def test_qgc_sequence_params_version_mission():
    reg = ParamRegistry(mavlink_param_specs())
    comp = MavComponent(params=reg)
    r = decode(comp.on_message(msg_from(M.MAVLink_param_request_list_message(1, 0))))
    assert len(r) == len(reg) and {m.param_count for m in r} == {len(reg)}
    assert sorted(m.param_index for m in r) == list(range(len(reg)))
    r = decode(comp.on_message(cmd(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)))
    assert [m.get_type() for m in r] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    for mt in (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY):
        r = decode(comp.on_message(msg_from(M.MAVLink_mission_request_list_message(1, 1, mt))))
        assert [(m.get_type(), m.count, m.mission_type) for m in r] == [("MISSION_COUNT", 0, mt)]
    r = decode(comp.on_message(msg_from(M.MAVLink_mission_count_message(1, 1, 3, 0))))
    assert r[0].get_type() == "MISSION_ACK" and r[0].type == M.MAV_MISSION_UNSUPPORTED
    assert comp.on_message(msg_from(M.MAVLink_mission_ack_message(1, 1, 0, 0))) == []
    # a parameter change of a rate param takes effect on the stream
    r = decode(comp.on_message(msg_from(M.MAVLink_param_set_message(1, 1, b"MAV_R_ATT", 10.0, 9))))
    assert r[0].param_value == 10.0
    att = [m for m in run(comp, 500) if m.get_type() == "ATTITUDE"]
    assert len(att) == pytest.approx(50, abs=1)
    # companion mode: missions are the autopilot's business
    comp2 = MavComponent(Identity.companion(1))
    assert comp2.on_message(msg_from(M.MAVLink_mission_request_list_message(1, 1, 0))) == []


def test_timesync_answered_and_offset_estimated():
    comp = MavComponent(Identity.companion(1))
    r = decode(comp.on_message(msg_from(M.MAVLink_timesync_message(0, 123_456_789)), t_us=2_000_000))
    assert (r[0].tc1, r[0].ts1) == (2_000_000_000, 123_456_789)
    # a simulated autopilot whose clock is ours + 7.5 s; requests go out once it has been heard
    comp.on_message(msg_from(M.MAVLink_heartbeat_message(2, 3, 0, 0, 0, 3), src=(1, 1)))
    offset_ns = 7_500_000_000
    t = T0
    for i in range(300):
        for m in decode(comp.on_epoch(make_epoch(t))):
            if m.get_type() == "TIMESYNC" and m.tc1 == 0:
                rtt_half = 1_000_000 + (i % 5) * 400_000       # 1-2.6 ms each way
                reply = M.MAVLink_timesync_message(m.ts1 + rtt_half + offset_ns, m.ts1)
                comp.on_message(msg_from(reply, src=(1, 1)), t_us=(m.ts1 + 2 * rtt_half) // 1000)
        t += 10_000
    assert comp.timesync.offset_ns == pytest.approx(offset_ns, abs=50_000)
    assert comp.autopilot_time_us(1_000_000) == pytest.approx(1_000_000 + offset_ns // 1000, abs=50)


def test_on_tick_keeps_heartbeat_when_board_silent():
    comp = MavComponent()
    run(comp, 10)
    assert comp.on_tick(T0 + 200_000) == []          # recent epoch: nothing extra
    out = decode(comp.on_tick(T0 + 2_000_000))
    hb = [m for m in out if m.get_type() == "HEARTBEAT"][0]
    st = [m for m in out if m.get_type() == "SYS_STATUS"][0]
    assert hb.system_status == M.MAV_STATE_CRITICAL and st.onboard_control_sensors_health == 0


# --------------------------------------------------------------------------------------------- real client

CLIENT = r'''
import os, sys, json, time
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
m = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
print(m.port.getsockname()[1], flush=True)
wall_end = time.time() + 30
times = {}
counts = {}
target = None
def recv():
    msg = m.recv_match(blocking=True, timeout=0.5)
    if msg is None or msg.get_type() == "BAD_DATA":
        return None
    return msg
def record(phase, msg):
    t = msg.get_type()
    key = t if t != "HIGHRES_IMU" else "HIGHRES_IMU%d" % msg.id
    counts.setdefault(phase, {}).setdefault(key, 0)
    counts[phase][key] += 1
    tf = getattr(msg, "time_usec", None)
    if tf is None and hasattr(msg, "time_boot_ms"):
        tf = msg.time_boot_ms * 1000
    if tf is not None:
        times.setdefault(phase, {}).setdefault(key, []).append(tf)
def span(phase, key):
    ts = times.get(phase, {}).get(key, [])
    return (ts[-1] - ts[0]) * 1e-6 if len(ts) > 1 else 0.0
# phase 1: default rates over >= 3 s of message time
while time.time() < wall_end and span(1, "ATTITUDE") < 3.0:
    msg = recv()
    if msg is None:
        continue
    if msg.get_type() == "HEARTBEAT" and target is None:
        target = (msg.get_srcSystem(), msg.get_srcComponent())
    record(1, msg)
out = {"target": target, "phase1": counts.get(1, {}), "span1": {k: span(1, k) for k in times.get(1, {})},
       "rate1": {k: (len(v) - 1) / span(1, k) for k, v in times.get(1, {}).items() if span(1, k) > 0}}
# QGC-style parameter download
m.mav.param_request_list_send(target[0], 0)
params = {}
count = None
t_end = time.time() + 8
while time.time() < t_end and (count is None or len(params) < count):
    msg = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
    if msg is None:
        continue
    count = msg.param_count
    params[msg.param_id] = (msg.param_value, msg.param_index)
out["param_count"] = count
out["params"] = params
def param_set(name, value):
    m.mav.param_set_send(target[0], target[1], name.encode(), value, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
    t_end = time.time() + 5
    while time.time() < t_end:
        msg = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        if msg is not None and msg.param_id == name:
            return msg.param_value
    return None
out["set_out_of_range"] = param_set("MAV_R_ATT", 100000.0)
out["set_in_range"] = param_set("MAV_R_ODOM", 5.0)
# change a rate with SET_MESSAGE_INTERVAL and wait for the ack
m.mav.command_long_send(target[0], target[1], mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                        mavutil.mavlink.MAVLINK_MSG_ID_ATTITUDE, 100000, 0, 0, 0, 0, 0)
ack = None
t_end = time.time() + 5
while time.time() < t_end and ack is None:
    msg = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
    if msg is not None and msg.command == mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
        ack = msg.result
out["ack"] = ack
# the rest of QGC's connection sequence: AUTOPILOT_VERSION, an empty mission list, an unsupported command
def wait(types, cond=lambda m: True, seconds=5):
    t_end = time.time() + seconds
    while time.time() < t_end:
        msg = m.recv_match(type=types, blocking=True, timeout=0.5)
        if msg is not None and cond(msg):
            return msg
    return None
m.mav.command_long_send(target[0], target[1], mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                        mavutil.mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
av = wait("AUTOPILOT_VERSION")
out["autopilot_version_caps"] = av.capabilities if av else None
m.mav.mission_request_list_send(target[0], target[1], 0)
mc = wait("MISSION_COUNT")
out["mission_count"] = mc.count if mc else None
m.mav.command_long_send(target[0], target[1], 519, 0, 1, 0, 0, 0, 0, 0, 0)
a = wait("COMMAND_ACK", lambda x: x.command == 519)
out["unsupported_ack"] = a.result if a else None
# phase 2: skip 0.2 s of message time (packets in flight), then measure >= 3 s
t_start = None
while time.time() < wall_end:
    msg = recv()
    if msg is None:
        continue
    tf = getattr(msg, "time_usec", None) or (getattr(msg, "time_boot_ms", 0) * 1000) or None
    if tf is None:
        continue
    if t_start is None:
        t_start = tf
    if tf - t_start < 200000:
        continue
    record(2, msg)
    if span(2, "ATTITUDE") >= 3.0 and span(2, "ODOMETRY") >= 3.0:
        break
out["rate2"] = {k: (len(v) - 1) / span(2, k) for k, v in times.get(2, {}).items() if span(2, k) > 0}
print(json.dumps(out), flush=True)
'''


def drive(comp: MavComponent, router: Router, proc: subprocess.Popen, timeout_s: float = 45.0,
          pace_s: float = 0.004, dt_us: int = 10_000) -> int:
    """Feed 100 Hz synthetic epochs (about 2.5× real time), pump the router, until the client exits."""
    t = T0
    n = 0
    deadline = time.monotonic() + timeout_s
    while proc.poll() is None and time.monotonic() < deadline:
        router.send(comp.on_epoch(make_epoch(t, q=quat_from_euler(0.1, 0.0, 0.001 * n))))
        for msg, src in router.poll(0.0):
            router.send(comp.on_message(msg, src))
        time.sleep(pace_s)
        t += dt_us
        n += 1
    return n


def test_pymavlink_client_in_another_process(tmp_path):
    script = tmp_path / "client.py"
    script.write_text(CLIENT)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "MAVLINK20": "1"})
    try:
        port = int(proc.stdout.readline())
        rates = Rates(highres_imu_per_imu_hz=10.0)
        reg = ParamRegistry(mavlink_param_specs(rates), tmp_path / "params.json")
        comp = MavComponent(Identity.vehicle(), rates, reg)
        with Router([open_endpoint(f"udpout:127.0.0.1:{port}")]) as router:
            drive(comp, router, proc)
        out_text, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    out = json.loads(out_text.strip().splitlines()[-1])
    assert out["target"] == [1, 1]
    r1 = out["rate1"]
    assert r1["ATTITUDE"] == pytest.approx(50, rel=0.2)
    assert r1["ATTITUDE_QUATERNION"] == pytest.approx(50, rel=0.2)
    assert r1["HIGHRES_IMU0"] == pytest.approx(50, rel=0.2)
    assert r1["HIGHRES_IMU1"] == pytest.approx(10, rel=0.2) and r1["HIGHRES_IMU2"] == pytest.approx(10, rel=0.2)
    assert r1["ODOMETRY"] == pytest.approx(30, rel=0.2)
    span = out["span1"]["ATTITUDE"]
    assert out["phase1"]["HEARTBEAT"] / span == pytest.approx(1.0, abs=0.5)
    assert out["phase1"]["SYS_STATUS"] / span == pytest.approx(1.0, abs=0.5)
    assert out["params"]["MAV_R_HRIMU_N"][0] == 10.0
    assert out["param_count"] == len(reg) and len(out["params"]) == len(reg)
    assert out["set_out_of_range"] == pytest.approx(50.0)          # refused: unchanged value echoed
    assert out["set_in_range"] == pytest.approx(5.0)
    assert reg.get("MAV_R_ODOM") == 5.0 and ParamRegistry(mavlink_param_specs(rates), tmp_path / "params.json").get("MAV_R_ODOM") == 5.0
    assert out["ack"] == M.MAV_RESULT_ACCEPTED
    assert out["autopilot_version_caps"] & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert out["mission_count"] == 0 and out["unsupported_ack"] == M.MAV_RESULT_UNSUPPORTED
    r2 = out["rate2"]
    assert r2["ATTITUDE"] == pytest.approx(10, rel=0.2)
    assert r2["ODOMETRY"] == pytest.approx(5, rel=0.2)
    assert r2["ATTITUDE_QUATERNION"] == pytest.approx(50, rel=0.2)


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _mavproxy() -> list[str] | None:
    """How to start MAVProxy: the one installed beside this interpreter (a venv), else on PATH."""
    here = os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
    if os.path.exists(here):
        return [sys.executable, here]
    found = shutil.which("mavproxy.py")
    return [found] if found else None


@pytest.mark.skipif(_mavproxy() is None, reason="MAVProxy not installed (pip install --no-deps MAVProxy)")
def test_mavproxy_receives_our_streams_and_parameters(tmp_path):
    """A real MAVProxy (with its param module) connects, downloads our parameters and logs our streams."""
    port = _free_udp_port()
    proc = subprocess.Popen(
        [*_mavproxy(), f"--master=udpin:127.0.0.1:{port}", "--daemon", f"--state-basedir={tmp_path}",
         f"--logfile={tmp_path}/mav.tlog", "--default-modules=param", "--nowait"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
    parm = tmp_path / "mav.parm"
    reg = ParamRegistry(mavlink_param_specs())
    try:
        comp = MavComponent(Identity.vehicle(), Rates(), reg)
        got: Counter = Counter()
        with Router([open_endpoint(f"udpout:127.0.0.1:{port}")]) as router:
            t = T0
            deadline = time.monotonic() + 25
            while time.monotonic() < deadline and (t < T0 + 3_000_000 or not parm.exists()):
                router.send(comp.on_epoch(make_epoch(t)))
                for msg, src in router.poll(0.0):
                    got[msg.get_type()] += 1
                    router.send(comp.on_message(msg, src))
                time.sleep(0.004)
                t += 10_000
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    # MAVProxy is a real peer: it heartbeats to us as a GCS and asks for the parameter list ...
    assert got["HEARTBEAT"] >= 1 and got["PARAM_REQUEST_LIST"] >= 1
    # ... received all of them (its own parameter file) ...
    saved = dict(line.split()[:2] for line in parm.read_text().splitlines() if line.strip())
    assert set(saved) == set(reg.names())
    assert all(float(saved[n]) == pytest.approx(reg.get(n)) for n in reg.names())
    # ... and logged what it received from us, decodable, from our identity
    seen = Counter()
    for _, m in TlogReader(tmp_path / "mav.tlog"):
        if (m.get_srcSystem(), m.get_srcComponent()) == (1, 1):
            seen[m.get_type()] += 1
    for t in ("HEARTBEAT", "ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "ODOMETRY", "SYS_STATUS"):
        assert seen[t] > 0, (t, seen)
    assert seen["ATTITUDE"] > 50


AUTOPILOT = r'''
import os, sys, json, time
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
OFFSET_NS = 3_000_000_000_000          # the autopilot's clock: ours (CLOCK_MONOTONIC) + 3000 s
m = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=42, source_component=1)
print(m.port.getsockname()[1], flush=True)
out = {"replies": [], "acks": [], "hb": None}
t_end = time.time() + 20
next_hb = 0.0
asked = None
while time.time() < t_end:
    now = time.time()
    if m.clients:                                               # once the companion has spoken
        if now >= next_hb:
            m.mav.heartbeat_send(2, 3, 0, 0, 4)               # ArduCopter quad
            next_hb = now + 0.5
            if asked is None:
                asked = time.monotonic_ns() + OFFSET_NS
                m.mav.timesync_send(0, asked)                   # our own request to the companion
    msg = m.recv_match(blocking=True, timeout=0.05)
    if msg is None or msg.get_type() == "BAD_DATA":
        continue
    t = msg.get_type()
    if t == "HEARTBEAT":                                        # the latest one (after learning our sysid)
        out["hb"] = [msg.get_srcSystem(), msg.get_srcComponent(), msg.type, msg.autopilot]
    elif t == "TIMESYNC" and msg.tc1 == 0:                      # the companion asks: answer with our clock
        m.mav.timesync_send(time.monotonic_ns() + OFFSET_NS, msg.ts1)
    elif t == "TIMESYNC" and msg.ts1 == asked:
        out["replies"].append([msg.tc1, asked, time.monotonic_ns() + OFFSET_NS])
    elif t == "COMMAND_ACK":
        out["acks"].append([msg.command, msg.result, msg.get_srcComponent()])
    if out["hb"] and out["hb"][0] == 42 and out["replies"] and out["acks"] and out.get("done"):
        break
    if t == "STATUSTEXT" and msg.text == "done":
        out["done"] = True
        m.mav.command_long_send(42, 200, 511, 0, 30, 200000, 0, 0, 0, 0, 0)   # SET_MESSAGE_INTERVAL ATTITUDE
print(json.dumps(out), flush=True)
'''


def test_behind_a_simulated_autopilot_in_another_process(tmp_path):
    """Companion identity: learns the autopilot's sysid, answers and uses TIMESYNC, ACKs its commands."""
    script = tmp_path / "autopilot.py"
    script.write_text(AUTOPILOT)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "MAVLINK20": "1"})
    try:
        port = int(proc.stdout.readline())
        comp = MavComponent(Identity.companion(), Rates(timesync_hz=5.0))
        told = False
        with Router([open_endpoint(f"udpout:127.0.0.1:{port}")]) as router:
            deadline = time.monotonic() + 30
            while proc.poll() is None and time.monotonic() < deadline:
                t_us = time.monotonic_ns() // 1000           # board time = host monotonic in this test
                router.send(comp.on_epoch(make_epoch(t_us)))
                for msg, src in router.poll(0.005):
                    router.send(comp.on_message(msg, src, t_us=time.monotonic_ns() // 1000))
                if not told and comp.timesync.offset_ns is not None and len(comp.timesync._samples) >= 5:
                    comp.statustext(M.MAV_SEVERITY_INFO, "done")
                    told = True
        out_text, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    out = json.loads(out_text.strip().splitlines()[-1])
    assert comp.sysid == 42 and comp.autopilot == (42, 1)
    assert out["hb"][:2] == [42, M.MAV_COMP_ID_IMU] and out["hb"][3] == M.MAV_AUTOPILOT_INVALID
    # our offset estimate of the autopilot's clock (true: +3000 s); bounded by the best round trip
    print(f"timesync offset error {(comp.timesync.offset_ns - 3_000_000_000_000) / 1e3:.0f} us, "
          f"best rtt {comp.timesync.rtt_ns / 1e3:.0f} us")
    assert comp.timesync.offset_ns == pytest.approx(3_000_000_000_000, abs=20_000_000)
    assert comp.timesync.rtt_ns < 40_000_000
    # the autopilot's own TIMESYNC request was answered with our clock
    tc1, asked, t_back = out["replies"][0]
    assert asked - 3_000_000_000_000 <= tc1 <= t_back - 3_000_000_000_000
    assert [M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_RESULT_ACCEPTED, M.MAV_COMP_ID_IMU] in out["acks"]


def test_without_a_registry_a_gcs_still_gets_parameters_and_storage_commands_work():
    comp = MavComponent(rates=Rates(attitude_hz=20))
    r = decode(comp.on_message(msg_from(M.MAVLink_param_request_list_message(1, 0))))
    names = {m.param_id: m.param_value for m in r}
    assert len(r) == len(mavlink_param_specs()) and names["MAV_R_ATT"] == 20.0
    comp.on_message(msg_from(M.MAVLink_param_set_message(1, 1, b"MAV_R_ATT", 5.0, 9)))
    r = decode(comp.on_message(cmd(M.MAV_CMD_PREFLIGHT_STORAGE, 2)))
    assert r[0].result == M.MAV_RESULT_ACCEPTED and comp.params.get("MAV_R_ATT") == 20.0
    assert len([m for m in run(comp, 100) if m.get_type() == "ATTITUDE"]) == 20


def test_block_covariance_upper_triangle_matches_the_full_matrix():
    import math as _m
    import random
    import numpy as np
    from vimu_mav.mavlink import _block_cov_ut, upper_triangle
    rng = random.Random(5)
    for _ in range(50):
        a = [[rng.random() for _ in range(3)] for _ in range(3)]
        b = [[rng.random() for _ in range(3)] for _ in range(3)]
        for x, y in ((a, b), (None, b), (a, None), (None, None)):
            full = np.zeros((6, 6))
            full[:3, :3] = x if x is not None else _m.nan
            full[3:, 3:] = y if y is not None else _m.nan
            if x is None or y is None:
                full[:3, 3:] = full[3:, :3] = _m.nan
            np.testing.assert_array_equal(np.array(_block_cov_ut(x, y)), np.array(upper_triangle(full)))


def test_long_statustext_goes_out_in_mavlink2_chunks():
    """Over 50 bytes: chunks of one text (same non-zero id, chunk_seq 0, 1, ...), the last one shorter
    than 50 bytes so that a receiver knows it is the last; 50 bytes or fewer: one message with id 0."""
    comp = MavComponent(text_limit=TextLimit(burst=5, per_s=1.0, queue=10))
    long_text = "IMU2 SUSPECT: silent, and no other usable IMU delivered meanwhile (TIMEOUT) " * 2
    comp.statustext(M.MAV_SEVERITY_WARNING, long_text)
    comp.statustext(M.MAV_SEVERITY_INFO, "x" * 100)            # exactly two full chunks: an empty third
    comp.statustext(M.MAV_SEVERITY_INFO, "short")
    out = [m for m in decode(run(comp, 10)) if m.get_type() == "STATUSTEXT"]
    first = [m for m in out if m.severity == M.MAV_SEVERITY_WARNING]
    assert len(first) == 4 and len({m.id for m in first}) == 1 and first[0].id != 0
    assert [m.chunk_seq for m in first] == [0, 1, 2, 3]
    assert "".join(m.text for m in first) == long_text[:199]  # at most 4 chunks, the last NUL-terminated
    xs = [m for m in out if m.text.startswith("x") or (m.severity == M.MAV_SEVERITY_INFO and m.text == "")]
    assert [len(m.text) for m in xs] == [50, 50, 0] and xs[0].id != first[0].id
    short = [m for m in out if m.text == "short"]
    assert len(short) == 1 and short[0].id == 0 and short[0].chunk_seq == 0


# --------------------------------------------------------------------------------------------- fast paths

def _share_health(epochs: list[Epoch]) -> list[Epoch]:
    """The same epochs with one health tuple object shared while it stays equal, as the fusion does."""
    from dataclasses import replace
    out, prev = [], None
    for e in epochs:
        h = prev if prev is not None and e.virtual.health == prev else e.virtual.health
        prev = h
        out.append(replace(e, virtual=replace(e.virtual, health=h)))
    return out


def test_shared_health_tuples_send_the_same_bytes_as_fresh_ones_and_every_transition():
    """on_epoch skips the health bookkeeping while the tuple object, ``degraded`` and ``n_used`` stay: a
    replay whose epochs share tuples gives the bytes of one with a fresh tuple each (always the full
    path), with every transition text, including a degraded flip and n_used reaching 0 under an
    unchanged tuple; the streams keep their rates."""
    H, S, X = Health.HEALTHY, Health.SUSPECT, Health.EXCLUDED
    epochs = []
    for i in range(4000):                                 # 10 s of 400 Hz epochs
        t = T0 + i * 2500
        states = (H, S) if 1000 <= i < 1400 else (H, X) if 2000 <= i < 2100 else (H, H)
        epochs.append(make_epoch(t, states, degraded=1500 <= i < 1700, n_used=0 if 3000 <= i < 3050 else None,
                                 mag_excluded=(False, 2500 <= i < 2600),
                                 events=("nav reset",) if i == 3333 else ()))
    shared = _share_health(epochs)
    assert sum(a.virtual.health is b.virtual.health for a, b in zip(shared, shared[1:])) > 3900
    fresh = MavComponent(text_limit=TextLimit(burst=20))
    a = [m for e in epochs for m in fresh.on_epoch(e)]
    comp = MavComponent(text_limit=TextLimit(burst=20))
    b = [m for e in shared for m in comp.on_epoch(e)]
    assert [bytes(m.get_msgbuf()) for m in a] == [bytes(m.get_msgbuf()) for m in b]
    texts = [m.text for m in decode(b) if m.get_type() == "STATUSTEXT"]
    assert texts == ["vIMU: IMU2 HEALTHY->SUSPECT", "vIMU: IMU2 SUSPECT->HEALTHY", "vIMU: DEGRADED, culprit unknown",
                     "vIMU: degraded cleared", "vIMU: IMU2 HEALTHY->EXCLUDED", "vIMU: IMU2 EXCLUDED->HEALTHY",
                     "vIMU: IMU2 mag excluded", "vIMU: IMU2 mag readmitted", "vIMU: no IMU in use", "nav reset"]
    n = Counter(m.get_type() for m in b)
    assert abs(n["ATTITUDE"] - 500) <= 1 and abs(n["HIGHRES_IMU"] - 500) <= 1
    assert abs(n["ODOMETRY"] - 300) <= 1 and abs(n["HEARTBEAT"] - 10) <= 1


def test_a_health_change_on_an_epoch_with_nothing_due_sends_its_text_and_the_streams_keep_time():
    comp = MavComponent()
    dt = 2500
    t_att = []
    for i in range(400):                                  # 1 s of 400 Hz epochs, IMU2 SUSPECT from epoch 13
        t = T0 + i * dt
        states = (Health.HEALTHY, Health.SUSPECT if i >= 13 else Health.HEALTHY)
        if i == 13:
            assert comp.next_due_us() > t                 # nothing scheduled for this epoch ...
        out = decode(comp.on_epoch(make_epoch(t, states)))
        if i == 13:                                       # ... but it carries the transition
            assert [(m.get_type(), m.text) for m in out] == [("STATUSTEXT", "vIMU: IMU2 HEALTHY->SUSPECT")]
        t_att += [t for m in out if m.get_type() == "ATTITUDE"]
    assert t_att == [T0 + k * 20_000 for k in range(50)]  # 50 Hz on sample time, unmoved by the text


def test_fire_is_due_for_each_stream_in_order():
    """RateScheduler.fire(names, t) == [n for n in names if due(n, t)], with its cached earliest due time
    right after every change (rates set mid-run, streams off, gaps)."""
    import random
    from vimu_mav.mavlink import DUE_NOW
    rng = random.Random(3)
    names = ("A", "B", "C", "D")
    a, b = RateScheduler(), RateScheduler()
    for s in (a, b):
        for n, hz in zip(names, (50.0, 30.0, 0.0, 1.0)):
            s.set_rate(n, hz)
    t = 1_000_000
    fired_any = 0
    for i in range(20_000):
        t += rng.choice((2500, 2500, 2499, 2501, 10_000)) if i % 5000 else 3_000_000     # and gaps
        if i % 3000 == 1500:
            n, hz = rng.choice(names), rng.choice((0.0, 7.0, 50.0, 400.0))
            a.set_rate(n, hz)
            b.set_rate(n, hz)
        got = a.fire(names, t)
        assert got == [n for n in names if b.due(n, t)]
        fired_any += bool(got)
        nxt = [x for x in (b.next_us(n) for n in names) if x is not None]
        assert a.earliest_us(names) == (min(nxt) if nxt else None) != DUE_NOW
    assert 4000 < fired_any < 16_000


def test_text_bucket_refills_on_sample_time_while_idle():
    """The bucket, full and idle, still follows the epochs' time: after a quiet spell a burst goes out
    at once, then one text per 1/per_s of sample time — not a second burst."""
    comp = MavComponent(text_limit=TextLimit(burst=3, per_s=2.0, queue=20))
    for k in range(3):
        comp.statustext(M.MAV_SEVERITY_INFO, f"first{k}")
    assert sum(m.get_type() == "STATUSTEXT" for m in run(comp, 500)) == 3   # the bucket empty, then 5 s quiet
    for k in range(6):
        comp.statustext(M.MAV_SEVERITY_INFO, f"t{k}")
    when = {}
    for i in range(500, 800):
        t = T0 + i * 10_000
        for m in decode(comp.on_epoch(make_epoch(t))):
            if m.get_type() == "STATUSTEXT":
                when[m.text] = t - (T0 + 500 * 10_000)
    assert [when[f"t{k}"] for k in range(3)] == [0, 0, 0]
    for k in (3, 4, 5):                                   # one token per 0.5 s (± one epoch of rounding)
        assert abs(when[f"t{k}"] - (k - 2) * 500_000) <= 10_000, when
