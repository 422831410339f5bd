"""The live service as a user runs it: a real process, real UDP on loopback, a real MAVLink client."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402

from vimu_mav.replay import replay  # noqa: E402
from vimu_mav.service import load_resume  # noqa: E402
from vimu_mav.tlog import TUNNEL_PAYLOAD_RESUME, TlogReader  # noqa: E402


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(tmp_path: Path, *args: str, env: dict | None = None) -> subprocess.Popen:
    e = dict(os.environ, STATE_DIRECTORY=str(tmp_path), MAVLINK20="1")
    e.update(env or {})
    return subprocess.Popen([sys.executable, "-m", "vimu_mav", "-v", "run", *args], cwd=tmp_path, env=e,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _stop(p: subprocess.Popen, timeout: float = 10.0) -> tuple[int, str]:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
    try:
        _, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        _, err = p.communicate()
        pytest.fail(f"service did not stop within {timeout} s after SIGTERM:\n{err[-3000:]}")
    return p.returncode, err


def _outputs(path: Path, ident=(1, 1)) -> list[bytes]:
    """The packets our component sent, in order; the parameter snapshot at the head of a live tlog (written
    for replays, never sent on a link) is left out."""
    out, head = [], True
    for _, m in TlogReader(path):
        t = m.get_type()
        if head and t == "PARAM_VALUE":
            continue
        head = False
        if (m.get_srcSystem(), m.get_srcComponent()) == ident and t != "TUNNEL":
            out.append(bytes(m.get_msgbuf()))
    return out



def test_service_streams_commands_and_stops_cleanly(tmp_path):
    port = _free_udp_port()
    tlog = tmp_path / "live.tlog"
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    p = _start(tmp_path, "--source", "sim://flight?duration=120&seed=4", "--endpoint",
               f"udpout:127.0.0.1:{port}", "--tlog", str(tlog))
    try:
        got: dict[str, list] = {}
        t_end = time.monotonic() + 20
        changed_at = None
        while time.monotonic() < t_end:
            m = conn.recv_match(blocking=True, timeout=0.5)
            if m is None:
                assert p.poll() is None, p.stderr.read()[-3000:]
                continue
            if (m.get_srcSystem(), m.get_srcComponent()) != (1, 1):
                continue
            got.setdefault(m.get_type(), []).append((time.monotonic(), m))
            if changed_at is None and len(got.get("ATTITUDE", [])) > 50:
                # QGroundControl's way of changing a stream rate
                conn.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                           M.MAVLINK_MSG_ID_ATTITUDE, 200_000, 0, 0, 0, 0, 0)
                changed_at = time.monotonic()
            if changed_at is not None and time.monotonic() - changed_at > 4:
                break
        for t in ("HEARTBEAT", "SYS_STATUS", "ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "ODOMETRY"):
            assert t in got, f"no {t}; got {sorted(got)}"
        hb = got["HEARTBEAT"][-1][1]
        assert hb.autopilot == M.MAV_AUTOPILOT_GENERIC and hb.type != M.MAV_TYPE_ONBOARD_CONTROLLER
        acks = [m for _, m in got.get("COMMAND_ACK", []) if m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL]
        assert acks and acks[0].result == M.MAV_RESULT_ACCEPTED
        # ATTITUDE rate on its own time field: ~50 Hz before, 5 Hz after the change (1 s settling)
        att = [m for t, m in got["ATTITUDE"] if changed_at is not None and t > changed_at + 1.0]
        span_s = (att[-1].time_boot_ms - att[0].time_boot_ms) / 1000.0
        rate = (len(att) - 1) / span_s
        assert 3.5 < rate < 6.5, rate
        before = [m for t, m in got["ATTITUDE"] if t < changed_at]
        rate0 = (len(before) - 1) / ((before[-1].time_boot_ms - before[0].time_boot_ms) / 1000.0)
        assert rate0 > 25, rate0
    finally:
        rc, err = _stop(p)
        conn.close()
    assert rc == 0, err[-3000:]
    assert "tlog closed" in err
    # the tlog is complete: every record parses, nothing truncated at the end
    r = TlogReader(tlog)
    msgs = [m for _, m in r]
    assert r.counters.bad == 0 and r.counters.truncated_tail == 0
    assert any(m.get_type() == "TUNNEL" for m in msgs)
    assert any(m.get_type() == "COMMAND_LONG" for m in msgs), "received commands are recorded too"
    assert (tmp_path / "params.json").exists()


def test_record_then_replay_reproduces_live_outputs(tmp_path):
    """What the service sent live, a replay of its tlog sends again — with the command it received."""
    port = _free_udp_port()
    tlog = tmp_path / "live.tlog"
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    p = _start(tmp_path, "--source", "sim://oscillation_z?duration=10&seed=5", "--endpoint",
               f"udpout:127.0.0.1:{port}", "--tlog", str(tlog))
    try:
        sent = False
        t_end = time.monotonic() + 30
        while p.poll() is None and time.monotonic() < t_end:
            m = conn.recv_match(blocking=True, timeout=0.5)
            if m is not None and not sent and m.get_type() == "ATTITUDE":
                conn.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                           M.MAVLINK_MSG_ID_HIGHRES_IMU, 100_000, 0, 0, 0, 0, 0)
                sent = True
        rc, err = _stop(p)
    finally:
        conn.close()
    assert rc == 0, err[-3000:]
    assert sent
    out = tmp_path / "replay.tlog"
    st = replay(tlog, out)
    assert st.kind == "vimu" and st.inputs >= 1

    live, again = _outputs(tlog), _outputs(out)
    assert len(live) > 300
    assert again == live


def test_sd_notify_ready_watchdog_status_stopping(tmp_path):
    sock_path = tmp_path / "notify.sock"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(str(sock_path))
    srv.settimeout(0.5)
    p = _start(tmp_path, "--source", "sim://static?duration=60&seed=1", "--endpoint",
               f"udpout:127.0.0.1:{_free_udp_port()}",
               env={"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "2000000"})
    seen: list[str] = []
    try:
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end and not ({"READY=1", "WATCHDOG=1"} <= set(seen)
                                                 and any(s.startswith("STATUS=") for s in seen)):
            try:
                seen += srv.recv(4096).decode().splitlines()
            except socket.timeout:
                assert p.poll() is None, p.stderr.read()[-3000:]
    finally:
        rc, err = _stop(p)
    try:
        while True:
            seen += srv.recv(4096).decode().splitlines()
    except (socket.timeout, OSError):
        pass
    srv.close()
    assert "READY=1" in seen and "WATCHDOG=1" in seen and "STOPPING=1" in seen, seen[:20]
    assert any(s.startswith("STATUS=") and "samples" in s for s in seen)
    assert rc == 0


def test_bad_config_is_refused_with_the_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[fusion]\nreadmit_s = -3\n')
    r = subprocess.run([sys.executable, "-m", "vimu_mav", "run", "--config", str(bad)], capture_output=True,
                       text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2
    assert "readmit_s" in (r.stdout + r.stderr)


def _param(conn, name: str, timeout: float = 10.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=1)
        if v is not None and v.param_id == name:
            return v
    return None


def test_parameters_persist_across_restarts_and_replay(tmp_path):
    """PARAM_SET persists; the next session runs with it, and a replay of that session's tlog (which
    starts with the parameter snapshot) reproduces its outputs — here a changed ATTITUDE rate."""
    port = _free_udp_port()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    args = ("--source", "sim://static?duration=60&seed=1", "--endpoint", f"udpout:127.0.0.1:{port}")
    p = _start(tmp_path, *args)
    try:
        assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=20) is not None
        conn.mav.param_set_send(1, 1, b"FU_READMIT_S", 25.0, M.MAV_PARAM_TYPE_REAL32)
        v = _param(conn, "FU_READMIT_S")
        assert v is not None and abs(v.param_value - 25.0) < 1e-6
        conn.mav.param_set_send(1, 1, b"MAV_R_ATT", 10.0, M.MAV_PARAM_TYPE_REAL32)
        v = _param(conn, "MAV_R_ATT")
        assert v is not None and abs(v.param_value - 10.0) < 1e-6
    finally:
        rc, _ = _stop(p)
    assert rc == 0
    saved = json.loads((tmp_path / "params.json").read_text())
    assert "FU_READMIT_S" in json.dumps(saved) and "MAV_R_ATT" in json.dumps(saved)
    tlog = tmp_path / "second.tlog"
    p = _start(tmp_path, "--source", "sim://oscillation_z?duration=10&seed=2", "--endpoint",
               f"udpout:127.0.0.1:{port}", "--tlog", str(tlog))
    try:
        conn.recv_match(type="HEARTBEAT", blocking=True, timeout=20)
        conn.mav.param_request_read_send(1, 1, b"FU_READMIT_S", -1)
        v = _param(conn, "FU_READMIT_S")
        assert v is not None and abs(v.param_value - 25.0) < 1e-6
        p.wait(timeout=60)                       # the finite sim source ends the run
    finally:
        _stop(p)
        conn.close()
    out = tmp_path / "replay.tlog"
    replay(tlog, out)

    att = [m for _, m in TlogReader(tlog) if m.get_type() == "ATTITUDE"]
    rate = (len(att) - 1) / ((att[-1].time_boot_ms - att[0].time_boot_ms) / 1000.0)
    assert 8.0 < rate < 12.0, rate              # the persisted 10 Hz, not the configured 50 Hz
    assert _outputs(out) == _outputs(tlog)


def test_a_restart_on_the_same_board_boot_resumes_the_gyro_biases_and_replays_them(tmp_path):
    """The service saves its estimators' gyro biases (resume.bin in the state directory, on the way out
    here); a second process on the same board boot takes them over, says so in a STATUSTEXT, records them
    at the head of its tlog, and a replay of that tlog starts from them: its outputs are the live ones."""
    url = "sim://oscillation_z?duration=8&seed=7"
    p = _start(tmp_path, "--source", url, "--endpoint", f"udpout:127.0.0.1:{_free_udp_port()}")
    p.wait(timeout=60)
    rc, err = _stop(p)
    assert rc == 0, err[-3000:]
    state = load_resume(tmp_path / "resume.bin", 600.0)
    assert state is not None and max(map(abs, state.estimator_bias_rads)) > 1e-4, err[-3000:]
    tlog = tmp_path / "second.tlog"
    p = _start(tmp_path, "--source", url, "--endpoint", f"udpout:127.0.0.1:{_free_udp_port()}", "--tlog", str(tlog))
    p.wait(timeout=60)
    rc, err = _stop(p)
    assert rc == 0 and "gyro biases resumed" in err, err[-3000:]
    msgs = [m for _, m in TlogReader(tlog)]
    assert any(m.get_type() == "TUNNEL" and m.payload_type == TUNNEL_PAYLOAD_RESUME for m in msgs)
    texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
    assert any("gyro biases resumed" in x for x in texts), (texts, err[-3000:])          # to the GCS
    out = tmp_path / "replay.tlog"
    replay(tlog, out)
    live, again = _outputs(tlog), _outputs(out)
    first = next((i for i, (a, b) in enumerate(zip(live, again)) if a != b), min(len(live), len(again)))
    assert len(live) > 100 and again == live, (len(live), len(again), first, err[-3000:])


def test_missing_board_is_retried_and_then_used(tmp_path):
    """No board at start: READY and HEARTBEAT anyway (no restart loop under systemd); when the board
    appears at the configured path (a real pty from `vimu-mav sim --pty`), the service picks it up."""
    port = _free_udp_port()
    board = tmp_path / "board"
    sock_path = tmp_path / "notify.sock"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(str(sock_path))
    srv.settimeout(0.2)
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    p = _start(tmp_path, "--source", str(board), "--endpoint", f"udpout:127.0.0.1:{port}",
               env={"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "2000000"})
    sim = None
    try:
        hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=20)
        assert hb is not None and p.poll() is None
        seen: list[str] = []
        t_end = time.monotonic() + 10
        while time.monotonic() < t_end and not {"READY=1", "WATCHDOG=1"} <= set(seen):
            try:
                seen += srv.recv(4096).decode().splitlines()
            except socket.timeout:
                pass
        assert {"READY=1", "WATCHDOG=1"} <= set(seen), seen
        assert conn.recv_match(type="ATTITUDE", blocking=True, timeout=1.5) is None
        sim = subprocess.Popen([sys.executable, "-m", "vimu_mav", "sim", "--pty", "--scenario", "static",
                                "--duration", "60"], stdout=subprocess.PIPE, text=True)
        pts = sim.stdout.readline().strip()
        assert pts.startswith("/dev/")
        board.symlink_to(pts)
        att = conn.recv_match(type="ATTITUDE", blocking=True, timeout=30)
        assert att is not None, "the service did not pick up the board"
    finally:
        rc, err = _stop(p)
        if sim is not None:
            # SIGTERM, which the simulator handles itself: a shell that starts the tests in the background
            # (`pytest &`) leaves SIGINT ignored in its children, and this sim then never stopped
            sim.send_signal(signal.SIGTERM)
            sim.wait(timeout=10)
        conn.close()
        srv.close()
    assert rc == 0, err[-3000:]


def _has_open(pid: int, path: str) -> bool:
    try:
        return any(os.readlink(f"/proc/{pid}/fd/{fd}") == path for fd in os.listdir(f"/proc/{pid}/fd"))
    except OSError:                              # an fd closed while listing: look again next time
        return False


def _board_writer(master: int, wire, done: threading.Event | None = None) -> threading.Thread:
    """The board's UART: every frame written at its time (s from the start), none dropped (a blocking
    master: a full pty waits); ``done`` is set after the last frame."""
    def board() -> None:
        t0 = time.monotonic()
        for t, data in wire:
            delay = t0 + t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            os.write(master, data)
        if done is not None:
            done.set()
    return threading.Thread(target=board, daemon=True)


def _start_board_when_open(p, pts: str, writer: threading.Thread) -> None:
    """Start ``writer`` once the service has the pty open (and pyserial has flushed its input)."""
    t_end = time.monotonic() + 30
    while not _has_open(p.pid, pts):
        assert p.poll() is None and time.monotonic() < t_end, p.stderr.read()[-3000:]
        time.sleep(0.02)
    time.sleep(0.3)                              # pyserial flushes the input after opening: start after it
    writer.start()


def test_batched_loop_on_a_tty_delivers_every_sample_and_answers_the_gcs(tmp_path):
    """A board streaming 2 x 400 Hz into a real pty: the batched loop (it sleeps between due outputs and
    reads the frames in batches) still hands every sample to the session, sends ATTITUDE at its configured
    rate, answers a GCS while the board streams, and sends ATTITUDE at every epoch once the GCS asks."""
    import tty

    from vimu_mav.protocol import decode_all
    from vimu_mav.samples import ImuSample
    from vimu_mav.sim import BoardSim, SimConfig
    from vimu_mav.tlog import board_wire

    wire = list(BoardSim(SimConfig(scenario="static", duration_s=5.0, seed=3, rate_hz=400.0,
                                   odr_hz=400.0)).wire())
    sent = [e for e in decode_all(b"".join(b for _, b in wire))[0] if isinstance(e, ImuSample)]
    master, slave = os.openpty()
    tty.setraw(slave)
    pts = os.ttyname(slave)
    port = _free_udp_port()
    tlog = tmp_path / "live.tlog"
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    p = _start(tmp_path, "--source", pts, "--endpoint", f"udpout:127.0.0.1:{port}", "--tlog", str(tlog))
    done = threading.Event()
    writer = _board_writer(master, wire, done)
    try:
        _start_board_when_open(p, pts, writer)
        att, param, ack, interval, set_ack = [], None, None, None, None
        asked = False
        n_before_set = 0
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end and not (done.is_set() and param and ack and interval and set_ack):
            m = conn.recv_match(blocking=True, timeout=0.5)
            if m is None or (m.get_srcSystem(), m.get_srcComponent()) != (1, 1):
                continue
            t = m.get_type()
            if t == "ATTITUDE":
                att.append(m.time_boot_ms)
                if not asked and len(att) >= 60:     # the board is streaming: ask, as a GCS does
                    conn.mav.param_request_read_send(1, 1, b"MAV_R_ATT", -1)
                    conn.mav.command_long_send(1, 1, M.MAV_CMD_GET_MESSAGE_INTERVAL, 0,
                                               M.MAVLINK_MSG_ID_ATTITUDE, 0, 0, 0, 0, 0, 0)
                    asked = True
            elif t == "PARAM_VALUE" and m.param_id == "MAV_R_ATT":
                param = m
            elif t == "COMMAND_ACK" and m.command == M.MAV_CMD_GET_MESSAGE_INTERVAL:
                ack = m
            elif t == "COMMAND_ACK" and m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
                set_ack = m
            elif t == "MESSAGE_INTERVAL" and m.message_id == M.MAVLINK_MSG_ID_ATTITUDE and interval is None:
                interval = m                     # then the GCS raises ATTITUDE to the epoch rate
                n_before_set = len(att)
                conn.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                           M.MAVLINK_MSG_ID_ATTITUDE, 2500, 0, 0, 0, 0, 0)
        assert done.is_set(), "the board thread did not finish writing"
        assert param is not None and abs(param.param_value - 50.0) < 1e-6
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        assert interval is not None and interval.interval_us == 20_000
        assert set_ack is not None and set_ack.result == M.MAV_RESULT_ACCEPTED
        time.sleep(0.5)                          # the last frames reach the service
    finally:
        rc, err = _stop(p)
        conn.close()
        os.close(master)
        os.close(slave)
    assert rc == 0, err[-3000:]
    # every sample the board sent reached the session, in order, none lost on the way
    got = [e for e in decode_all(b"".join(c for _, c in board_wire(tlog)))[0] if isinstance(e, ImuSample)]
    key = lambda s: (s.imu, s.seq, s.t_us)       # noqa: E731
    assert [key(s) for s in got] == [key(s) for s in sent]
    assert f"{len(sent)} samples" in err
    # the loop batched: it slept on the endpoints while frames waited in the kernel
    coasts = int(err.split(" sleeps on the endpoints")[0].rsplit("(", 1)[1])
    assert coasts > 0
    # ATTITUDE at the configured 50 Hz on sample time, one per 20 ms, until the GCS raised it: all those
    # received before the command was sent (the step into the epoch rate, from the last 50 Hz ATTITUDE to
    # the first epoch after the command, is anything up to 20 ms: the epoch-rate part starts at the first
    # ATTITUDE followed by five steps of at most 6 ms)
    before = att[:n_before_set]
    steps = [b - a for a, b in zip(before, before[1:])]
    assert len(before) >= 60
    rate = (len(before) - 1) / ((before[-1] - before[0]) / 1000.0)
    assert 47.0 < rate < 53.0, rate
    assert all(15 <= d <= 25 for d in steps), (sorted(steps)[:5], sorted(steps)[-5:])
    tail = att[n_before_set:]
    tail_steps = [b - a for a, b in zip(tail, tail[1:])]
    k = next(i for i in range(len(tail_steps)) if all(d <= 6 for d in tail_steps[i:i + 5]))
    after = tail[k:]
    # then at every epoch (2.5 ms): none missing
    epochs = (after[-1] - after[0]) / 2.5 + 1
    assert len(after) > 400 and 0.97 * epochs <= len(after) <= 1.03 * epochs, (len(after), epochs)
    assert max(b - a for a, b in zip(after, after[1:])) <= 6


def test_batching_follows_the_configuration(tmp_path, monkeypatch):
    """``[service] batch`` / ``max_sleep_s`` reach the loop (batch = false: the plain loop on a tty too)."""
    import dataclasses

    from vimu_mav.config import load_config
    from vimu_mav.service import Service
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    cfg = load_config(None)
    cfg = dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink, endpoints=()))
    on = Service(cfg)
    assert on.batch and on.max_sleep_s == pytest.approx(0.02)
    off = Service(dataclasses.replace(cfg, service=dataclasses.replace(cfg.service, batch=False,
                                                                       max_sleep_s=0.005)))
    assert not off.batch and off.max_sleep_s == pytest.approx(0.005)


def _loop_counts(err: str) -> dict[str, float]:
    """The service's loop counters (its ``loop:`` log line at exit) and the clock skew (``clock:`` line)."""
    import re
    line = err.split("loop: ", 1)[1].splitlines()[0]
    out: dict[str, float] = {}
    for name in ("passes", "sleeps on the endpoints", "waits on the board", "re-reads", "probes",
                 "due epochs on time", "late", "not due", "samples", "epochs"):
        out[name] = int(re.search(r"(\d+) " + re.escape(name) + r"\b", line).group(1))
    out["skew_ppm"] = float(re.search(r"skew (-?[\d.]+) ppm", err).group(1))
    return out


def test_batched_loop_wakes_once_per_due_epoch_and_keeps_the_clock_on_the_arrivals(tmp_path):
    """2 x 400 Hz into a real pty at the default stream rates (ATTITUDE 50 Hz, ODOMETRY 30 Hz: ~80 of the
    400 epochs per second carry an output): the loop sleeps until just after the predicted arrival of
    each due epoch's closing frame and reads it with the frames before it, so it makes well under two
    passes per due epoch (the loop that woke before the frame and then waited on the board made three:
    the timer, IMU0's frame, IMU1's frame); one due epoch in every 0.2 s of board time is a probe whose
    frames are read as they arrive, which keeps the clock model's envelope on the true arrivals (with
    only late reads it climbs, and the wake-ups and the latency with it: bench/latency.py)."""
    import tty

    from vimu_mav.protocol import decode_all
    from vimu_mav.samples import ImuSample
    from vimu_mav.sim import BoardSim, SimConfig
    from vimu_mav.tlog import board_wire

    board_s = 5.0
    wire = list(BoardSim(SimConfig(scenario="static", duration_s=board_s, seed=7, rate_hz=400.0,
                                   odr_hz=400.0)).wire())
    sent = [e for e in decode_all(b"".join(b for _, b in wire))[0] if isinstance(e, ImuSample)]
    master, slave = os.openpty()
    tty.setraw(slave)
    pts = os.ttyname(slave)
    tlog = tmp_path / "live.tlog"
    p = _start(tmp_path, "--source", pts, "--endpoint", f"udpout:127.0.0.1:{_free_udp_port()}",
               "--tlog", str(tlog))
    writer = _board_writer(master, wire)
    try:
        _start_board_when_open(p, pts, writer)
        writer.join(board_s + 30.0)
        assert not writer.is_alive(), "the board thread did not finish writing"
        time.sleep(0.5)                          # the last frames reach the service
    finally:
        rc, err = _stop(p)
        os.close(master)
        os.close(slave)
    assert rc == 0, err[-3000:]
    got = [e for e in decode_all(b"".join(c for _, c in board_wire(tlog)))[0] if isinstance(e, ImuSample)]
    assert [(s.imu, s.seq, s.t_us) for s in got] == [(s.imu, s.seq, s.t_us) for s in sent]
    # the due epochs: the sample times (ms) of the epoch outputs the service sent
    due: set[int] = set()
    for _, m in TlogReader(tlog):
        if (m.get_srcSystem(), m.get_srcComponent()) != (1, 1):
            continue
        t = m.get_type()
        if t == "ATTITUDE":
            due.add(m.time_boot_ms)
        elif t in ("ODOMETRY", "HIGHRES_IMU", "ATTITUDE_QUATERNION"):
            due.add(getattr(m, "time_usec", getattr(m, "time_boot_ms", 0) * 1000) // 1000)
    c = _loop_counts(err)
    assert c["samples"] == len(sent)
    assert 60 * board_s <= len(due) <= 100 * board_s, len(due)
    # one probe per 0.2 s of board time (chosen on the due times, not on any host timing)
    assert 0.8 * board_s / 0.2 <= c["probes"] <= board_s / 0.2 + 2, c
    # most sleeps past the arrival found the due epoch complete, and the loop made well under two passes
    # per due epoch (three or more before)
    assert c["due epochs on time"] > c["late"], c
    assert c["due epochs on time"] >= 0.3 * len(due), (c, len(due))
    assert c["passes"] < 2.2 * len(due), (c, len(due))
    # the board's time and the host's are one clock here: the envelope's skew estimate stays near 0 (a
    # sanity check of the mapping the prediction rests on; the climb without probes takes longer than
    # this run to show)
    assert abs(c["skew_ppm"]) < 200.0, c
