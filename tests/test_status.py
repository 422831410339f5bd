"""`vimu-mav status`: the model from real MAVLink packets, and the command against a UDP sender."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402

from vimu_mav.status import StatusModel, render, summary_line  # noqa: E402


def _packets(t_ms: int, us: M.MAVLink, other: M.MAVLink) -> list[bytes]:
    """What the service sends in one 20 ms tick (+ an autopilot's ATTITUDE routed through it)."""
    out = [M.MAVLink_attitude_message(t_ms, 0.1, -0.2, 1.0, 0.0, 0.0, 0.0).pack(us),
           M.MAVLink_highres_imu_message(t_ms * 1000, 0, 0, -9.8, 0, 0, 0, 0.2, 0, 0.4, 0, 0, 0, 25, 0x1FFF, 0)
           .pack(us),
           M.MAVLink_attitude_message(t_ms, 3.0, 3.0, 3.0, 0, 0, 0).pack(other)]
    if t_ms % 1000 == 0:
        out.append(M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_GENERIC, 0, 0,
                                               M.MAV_STATE_ACTIVE, 3).pack(us))
        present = 0x01 | 0x02 | 0x04 | 0x8000000 | 0x4000000 | 0x10000000 | 0x200000
        health = present & ~0x4000000            # accel2 bad
        out.append(M.MAVLink_sys_status_message(present, present, health, 0, 0xFFFF, -1, -1, 150, 7,
                                                3, 12, 0, 0).pack(us))
        for k, (w, st, flt) in enumerate(((1.0, 0, 0), (0.0, 2, 1 << 1))):
            for suffix, v in (("W", w), ("MW", w), ("ST", st), ("FLT", flt)):
                out.append(M.MAVLink_named_value_float_message(t_ms, f"IMU{k + 1}_{suffix}".encode(), v).pack(us))
        out.append(M.MAVLink_named_value_float_message(t_ms, b"VIMU_NUSED", 1).pack(us))
    if t_ms == 500:
        out.append(M.MAVLink_statustext_message(M.MAV_SEVERITY_ERROR, b"vIMU: IMU2 HEALTHY->EXCLUDED STUCK")
                   .pack(us))
    return out


def test_model_and_render_from_packets():
    us, other, rx = M.MAVLink(None, 1, 1), M.MAVLink(None, 1, 50), M.MAVLink(None)
    m = StatusModel()
    for k in range(150):                          # 3 s at 50 Hz
        for buf in _packets(k * 20, us, other):
            for msg in rx.parse_buffer(buf) or []:
                m.feed(msg, k * 0.02)
    now = 149 * 0.02
    assert m.confirmed and m.src == (1, 1) and (1, 50) in m.other_sources
    assert m.imus == [1, 2]
    rates = m.rates_hz(now)
    assert 48.0 <= rates["ATTITUDE"] <= 52.0       # the other component's ATTITUDE not counted
    assert 48.0 <= rates["HIGHRES_IMU[0]"] <= 52.0
    text = "\n".join(render(m, "udpin:127.0.0.1:14551", now))
    assert "board-link errors 7" in text and "drop 1.50 %" in text and "IMU1 3  IMU2 12" in text
    assert "accel2 BAD" in text and "gyro ok" in text
    assert "IMU2  EXCLUDED" in text and "faults STUCK" in text and "IMUs used 1" in text
    assert "roll    5.73°" in text and "yaw   57.30°" in text
    assert "vIMU: IMU2 HEALTHY->EXCLUDED STUCK" in text and "ERROR" in text
    line = summary_line(m, now)
    assert "IMU2 EXCLUDED w=0.00" in line and "link_errors 7" in line


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_status_once_against_a_udp_sender():
    port = _free_udp_port()
    proc = subprocess.Popen([sys.executable, "-m", "vimu_mav", "status", "--connect", f"udpin:127.0.0.1:{port}",
                             "--once", "--timeout", "30"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    us, other = M.MAVLink(None, 1, 1), M.MAVLink(None, 1, 50)
    k = 0
    try:
        deadline = time.monotonic() + 60
        while proc.poll() is None and time.monotonic() < deadline:
            for buf in _packets((k * 20) % 100_000, us, other):
                tx.sendto(buf, ("127.0.0.1", port))
            k += 1
            time.sleep(0.02)
        out, err = proc.communicate(timeout=30)
    finally:
        tx.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert f"udpin:127.0.0.1:{port}" in out
    assert "system 1 component 1  state ACTIVE" in out
    assert "IMU2  EXCLUDED" in out and "ATTITUDE" in out


def test_status_once_reports_silence():
    port = _free_udp_port()
    r = subprocess.run([sys.executable, "-m", "vimu_mav", "status", "--connect", f"udpin:127.0.0.1:{port}",
                        "--once", "--timeout", "1"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "nothing from the service" in r.stderr


def test_status_once_against_the_simulated_service(tmp_path):
    """The names the live view reads are the ones the service emits (mavlink.py)."""
    import pytest
    pytest.importorskip("vimu_mav.service")
    port = _free_udp_port()
    cfg = tmp_path / "sim.toml"
    cfg.write_text(f"""
[source]
url = "sim://static?imus=2&rate=100&seed=0&duration=60"
[[imu]]
index = 0
rotation = "NONE"
lever_arm_m = [0.02, -0.015, 0.0]
[[imu]]
index = 1
rotation = "ROLL_180_YAW_90"
lever_arm_m = [-0.02, 0.015, 0.005]
[mavlink]
endpoints = ["udpout:127.0.0.1:{port}"]
[mavlink.rates]
named_value_hz = 2.0
""")
    env = dict(os.environ, STATE_DIRECTORY=str(tmp_path))
    svc = subprocess.Popen([sys.executable, "-m", "vimu_mav", "run", "--config", str(cfg), "--duration", "40"],
                           cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        r = subprocess.run([sys.executable, "-m", "vimu_mav", "status", "--connect", f"udpin:127.0.0.1:{port}",
                            "--once", "--timeout", "30"], capture_output=True, text=True, timeout=60)
    finally:
        svc.terminate()
        try:
            svc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            svc.kill()
            svc.wait()
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "system 1 component 1" in out
    import re
    for k in (1, 2):        # the state is the fusion's business; the line must be decoded, not "?"
        assert re.search(rf"IMU{k}  (HEALTHY|SUSPECT|EXCLUDED|READMITTING) +weight [01]\.\d\d", out), out
    assert re.search(r"IMUs used [012]\b", out)
    assert "attitude  roll" in out and "ATTITUDE" in out and "HIGHRES_IMU[0]" in out
    assert "board-link errors 0" in out


def test_model_reassembles_a_chunked_statustext():
    from vimu_mav.mavlink import MavComponent
    from vimu_mav.status import StatusModel
    comp = MavComponent()
    text = "IMU2 SUSPECT: silent, and no other usable IMU delivered meanwhile (TIMEOUT)"
    comp.statustext(M.MAV_SEVERITY_WARNING, "vIMU: short")      # (identifies our component first)
    comp.statustext(M.MAV_SEVERITY_WARNING, text)
    mav = M.MAVLink(None)
    model = StatusModel()
    n = 0
    for pkt in comp.on_tick(1_000_000):
        msg = mav.parse_char(pkt.get_msgbuf() if hasattr(pkt, "get_msgbuf") else bytes(pkt))
        if msg is not None and msg.get_type() == "STATUSTEXT":
            n += 1
            model.feed(msg, 1.0)
    assert n == 3                                   # the short one and two chunks
    assert [t for _, _, t in model.texts] == ["vIMU: short", text]
