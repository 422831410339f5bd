"""``vimu-mav dump`` as a user runs it: a real subprocess on a capture, a pty, a live simulator."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tty

import pytest

from vimu_mav import protocol as P
from vimu_mav.samples import ImuConfigStatus, RawCounts

CFG = ImuConfigStatus(8, 1, 0x0D, 0x38, 0x6D, 0x0F, 5, 0, 0, 0, 100)      # IMU 0 in mg
CFG0 = ImuConfigStatus(8, 0, 0x0D, 0x38, 0x6D, 0x0F, 5, 0, 0, 0, 100)     # IMU 1 in m/s²
KEYS = {"imu", "seq", "t_us", "acc_mps2", "gyr_rads", "mag_ut", "flags", "temp_c", "calib_stat", "t_host_s"}


def dump(*args: str, timeout: float = 30.0, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vimu_mav", "dump", *args], capture_output=True, text=True,
                          timeout=timeout, **kw)


@pytest.fixture()
def capture(tmp_path):
    """A capture across the t_us wrap: STATUS, 2 IMUs × 60 samples, a gap, a CRC error, a LOG."""
    t0 = 2**32 - 200_000
    parts = [P.frame(P.encode_status(0, t0, 0x0102, 9, [CFG, CFG0])),
             P.frame(P.encode_log(1, t0, "hello"))]
    for i in range(60):
        if i == 30:
            continue                                            # lost on the wire
        for imu in (0, 1):
            r = RawCounts((1000, 0, -1000), (16, 32, 48), (16, 0, 900), 21, 0xFF, 0x05, 0x01 if i % 5 == 0 else 0)
            parts.append(P.frame(P.encode_imu(imu, i, (t0 + i * 10_000 + imu * 500) & 0xFFFFFFFF, r)))
    parts.insert(10, b"\x05\x01\x02\x03\x04\x00")              # a damaged frame
    path = tmp_path / "cap.bin"
    path.write_bytes(b"".join(parts))
    return path


def test_json_lines_and_summary(capture):
    r = dump(str(capture), "--json")
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    samples, summary = lines[:-1], lines[-1]["summary"]
    assert len(samples) == 118 and all(set(s) == KEYS for s in samples)
    s0 = samples[0]
    assert s0["imu"] == 0 and s0["seq"] == 0 and s0["flags"] == 1 and s0["calib_stat"] == 0xFF
    assert s0["acc_mps2"] == pytest.approx([9.80665, 0.0, -9.80665])          # unit_sel mg honoured
    assert samples[1]["acc_mps2"] == pytest.approx([10.0, 0.0, -10.0])        # IMU 1: m/s²
    assert s0["mag_ut"] == [1.0, 2.0, 3.0] and s0["temp_c"] == 21.0 and s0["t_host_s"] is None
    ts = [s["t_us"] for s in samples if s["imu"] == 0]
    assert ts[-1] > 2**32 and all(b > a for a, b in zip(ts, ts[1:]))           # 64-bit, unwrapped
    assert summary["imu"]["0"]["lost"] == 1 and summary["imu"]["1"]["gaps"] == 1
    assert summary["errors"] == 1 and summary["log_frames"] == 1 and summary["status_frames"] == 1
    assert summary["samples"] == 118 and summary["bytes"] == capture.stat().st_size
    assert summary["sources"]["eof"] is True and summary["sources"]["reopens"] == 0


def test_count_and_plain_lines(capture):
    r = dump(str(capture), "--count", "5")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    body = [x for x in lines if not x.startswith("#")]
    assert len(body) == 5 and body[0].startswith("imu 0 seq     0 ")
    assert "acc_mps2" in body[0] and "gyr_rads" in body[0] and "mag_ut" in body[0]
    assert lines[-1].startswith("# summary ") and json.loads(lines[-1][len("# summary "):])["samples"] == 5


def test_closed_pipe_ends_quietly(capture):
    p = subprocess.Popen([sys.executable, "-m", "vimu_mav", "dump", str(capture), "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    first = p.stdout.readline()
    p.stdout.close()                                           # like `| head -1`
    _, err = p.communicate(timeout=30)
    assert json.loads(first)["seq"] == 0
    assert p.returncode == 0 and b"Traceback" not in err and b"BrokenPipe" not in err


def test_sigint_on_a_live_source_prints_the_summary():
    pytest.importorskip("vimu_mav.sim")
    p = subprocess.Popen([sys.executable, "-m", "vimu_mav", "dump", "sim://static?duration=60&realtime=1",
                          "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = p.stdout.readline()
        p.send_signal(signal.SIGINT)
        rest, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert "seq" in json.loads(first)
    last = json.loads(rest.splitlines()[-1])
    assert last["summary"]["samples"] >= 1 and last["summary"]["sources"]["eof"] is False
    assert p.returncode == 130 and "Traceback" not in err


def test_timeout_without_data_on_a_pty():
    m, s = os.openpty()
    tty.setraw(s)
    try:
        r = dump(os.ttyname(s), "--json", "--timeout", "0.3")
    finally:
        os.close(m)
        os.close(s)
    assert r.returncode == 0, r.stderr
    (line,) = r.stdout.splitlines()
    assert json.loads(line)["summary"]["samples"] == 0


def test_bad_source_is_a_usage_error(tmp_path):
    r = dump("gopher://nowhere")
    assert r.returncode == 2 and "accepted sources" in r.stderr and "Traceback" not in r.stderr
    r = dump(str(tmp_path / "missing.bin"))
    assert r.returncode == 2 and "cannot open capture" in r.stderr


def test_dump_of_a_simulator_capture(tmp_path):
    pytest.importorskip("vimu_mav.sim")
    out = tmp_path / "sim.bin"
    r = subprocess.run([sys.executable, "-m", "vimu_mav", "sim", "--scenario", "static", "--duration", "2",
                        "--seed", "5", "--out", str(out)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    r = dump(str(out), "--json")
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    summary = lines[-1]["summary"]
    assert summary["samples"] == len(lines) - 1 >= 380 and summary["errors"] == 0
    assert {x["imu"] for x in lines[:-1]} == {0, 1}
