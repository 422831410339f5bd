"""sd_notify client: the datagrams arrive on a real AF_UNIX socket (path and abstract namespace)."""
from __future__ import annotations

import os
import socket

import pytest

from vimu_mav.sdnotify import Notifier


@pytest.fixture
def listener(tmp_path):
    path = tmp_path / "notify.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(5.0)
    yield s, str(path)
    s.close()


def _recv(s: socket.socket) -> str:
    return s.recv(4096).decode()


def test_watchdog_pets_are_rate_limited(listener):
    s, path = listener
    now = [100.0]
    with Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "8000000"}, clock=lambda: now[0]) as n:
        assert all(n.watchdog() for _ in range(1000))       # a fast loop petting every turn
        now[0] += 1.9
        assert n.watchdog()                                 # within a quarter interval (2 s): not sent
        now[0] += 0.2
        assert n.watchdog()                                 # 2.1 s after the first: sent
        assert n.status("x")
        assert [_recv(s) for _ in range(3)] == ["WATCHDOG=1", "WATCHDOG=1", "STATUS=x"]


def test_ready_status_watchdog_stopping_arrive(listener):
    s, path = listener
    with Notifier({"NOTIFY_SOCKET": path}) as n:
        assert n.enabled
        assert n.ready("starting")
        assert _recv(s) == "READY=1\nSTATUS=starting"
        assert n.status("2 IMUs, 200 samples/s\nsecond line")
        assert _recv(s) == "STATUS=2 IMUs, 200 samples/s second line"
        assert n.watchdog()
        assert _recv(s) == "WATCHDOG=1"
        assert n.stopping()
        assert _recv(s) == "STOPPING=1"


def test_abstract_namespace():
    name = f"vimu-mav-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(5.0)
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.ready()
        assert _recv(s) == "READY=1"
        n.close()
    finally:
        s.close()


def test_noop_without_systemd():
    n = Notifier({})
    assert not n.enabled
    assert n.ready() is False and n.watchdog() is False and n.status("x") is False
    assert n.watchdog_interval_s() is None


def test_vanished_socket_is_not_fatal(tmp_path, caplog):
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert n.watchdog() is False
    assert n.watchdog() is False
    assert sum("sd_notify" in r.message for r in caplog.records) == 1   # logged once, not per call


def test_watchdog_interval():
    pid = str(os.getpid())
    assert Notifier({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": pid}).watchdog_interval_s() == 5.0
    assert Notifier({"WATCHDOG_USEC": "2500000"}).watchdog_interval_s() == 2.5
    # meant for another process, or malformed / disabled
    assert Notifier({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid() + 1)}) \
        .watchdog_interval_s() is None
    assert Notifier({"WATCHDOG_USEC": "abc"}).watchdog_interval_s() is None
    assert Notifier({"WATCHDOG_USEC": "0"}).watchdog_interval_s() is None


def test_the_service_notifies_ready_status_watchdog_stopping(tmp_path, listener):
    """End to end: `vimu-mav run` on the simulator under a NOTIFY_SOCKET with the watchdog armed."""
    import subprocess
    import sys
    pytest.importorskip("vimu_mav.service")
    s, path = listener
    cfg = tmp_path / "sim.toml"
    cfg.write_text('[source]\nurl = "sim://static?imus=2&rate=100&seed=0&duration=20&realtime=0"\n'
                   '[mavlink]\nendpoints = ["udpout:127.0.0.1:9"]\n[service]\nstatus_interval_s = 0.5\n')
    env = dict(os.environ, NOTIFY_SOCKET=path, WATCHDOG_USEC="10000000", STATE_DIRECTORY=str(tmp_path))
    env.pop("WATCHDOG_PID", None)
    proc = subprocess.Popen([sys.executable, "-m", "vimu_mav", "run", "--config", str(cfg)], cwd=tmp_path,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    s.settimeout(0.2)
    got = []
    try:
        while True:                       # read while it runs (as systemd does), then drain
            try:
                got.append(_recv(s))
            except socket.timeout:
                if proc.poll() is not None:
                    break
        err = proc.stderr.read()
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err[-2000:]
    lines = [ln for msg in got for ln in msg.splitlines()]
    assert "READY=1" in lines
    assert "WATCHDOG=1" in lines
    assert any(ln.startswith("STATUS=") for ln in lines)
    assert lines[-1] == "STOPPING=1"
    assert lines.index("READY=1") < lines.index("WATCHDOG=1")
