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
