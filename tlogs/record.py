#!/usr/bin/env python3
"""Record the small simulated sessions of tlogs/ and refresh their golden replays.

    python tlogs/record.py            # record every session again (live runs, real time, ~1 min)
    python tlogs/record.py --golden   # only replay the recorded sessions into tlogs/golden/

Recording runs the real service (``vimu-mav run``) on a simulated board, with a UDP endpoint on loopback
(and, for the serial session, the simulator streaming on a pseudo-terminal), exactly as a user would.
The golden files are what ``vimu-mav replay`` makes of each session; ``tests/test_golden.py`` replays the
sessions on every CI run and compares byte for byte (``pytest --update-golden`` refreshes them on purpose).
"""
from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

#: name -> (source URL or "pty:SIM ARGS", seconds to run, description)
SESSIONS: dict[str, tuple[str, float, str]] = {
    "sim_flight": ("sim://flight?duration=20&seed=11", 20.0,
                   "two BNO055, the flight profile (take-off, tilts, yaw turns, landing), 100 Hz"),
    "sim_gyro_step": ("sim://flight?duration=20&seed=12&fault=1:gyro_bias_step:6:20:5", 20.0,
                      "as sim_flight, IMU1 (the second) has its gyro bias step by 5 deg/s at t = 6 s (exclusion)"),
    "sim_pty_oscillation": ("pty:--scenario oscillation_z --duration 12 --seed 13", 12.0,
                            "the paper's Fig. 5/6 yaw oscillation, streamed by `vimu-mav sim --pty` through a "
                            "real pseudo-terminal into the service's serial source"),
}


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def record(name: str) -> Path:
    src, seconds, _ = SESSIONS[name]
    out = HERE / f"{name}.tlog"
    if out.exists():
        out.unlink()
    env = dict(os.environ, MAVLINK20="1")
    sim = None
    with tempfile.TemporaryDirectory() as state:
        env["STATE_DIRECTORY"] = state
        if src.startswith("pty:"):
            sim = subprocess.Popen([sys.executable, "-m", "vimu_mav", "sim", "--pty", *src[4:].split()],
                                   stdout=subprocess.PIPE, text=True, env=env)
            src = sim.stdout.readline().strip()           # the slave path, one line
        cmd = [sys.executable, "-m", "vimu_mav", "run", "--source", src, "--endpoint",
               f"udpout:127.0.0.1:{_port()}", "--tlog", str(out), "--duration", str(seconds + 3)]
        svc = subprocess.Popen(cmd, env=env)
        try:
            svc.wait(timeout=seconds + 30)
        finally:
            if svc.poll() is None:
                svc.send_signal(signal.SIGTERM)
                svc.wait(timeout=10)
            if sim is not None:
                sim.send_signal(signal.SIGINT)
                sim.wait(timeout=10)
    print(f"recorded {out} ({out.stat().st_size} bytes)")
    return out


def golden(name: str) -> Path:
    sys.path.insert(0, str(HERE.parent))
    from vimu_mav.replay import replay
    out = HERE / "golden" / f"{name}.replay.tlog"
    replay(HERE / f"{name}.tlog", out)
    print(f"golden {out} ({out.stat().st_size} bytes)")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--golden", action="store_true", help="only refresh the golden replays")
    ap.add_argument("names", nargs="*", default=list(SESSIONS))
    a = ap.parse_args()
    for n in a.names:
        if not a.golden:
            record(n)
        golden(n)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
