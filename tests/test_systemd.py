"""The systemd unit, the udev rule and the install script: structure, `systemd-analyze verify`, and that
the Python stack runs under MemoryDenyWriteExecute (kernel PR_SET_MDWE, the same W^X rule)."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
UNIT = ROOT / "systemd" / "vimu-mav.service"
RULE = ROOT / "systemd" / "99-vimu-board.rules"
INSTALL = ROOT / "systemd" / "install.sh"
EXEC = "/opt/vimu-mav/venv/bin/vimu-mav"


def _unit() -> dict[str, dict[str, list[str]]]:
    """section -> key -> values (repeated keys collected), comments dropped."""
    out: dict[str, dict[str, list[str]]] = {}
    sec = None
    for raw in UNIT.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        m = re.fullmatch(r"\[(\w+)\]", line)
        if m:
            sec = m.group(1)
            out.setdefault(sec, {})
            continue
        assert sec is not None and "=" in line, f"unit: not KEY=VALUE inside a section: {raw!r}"
        k, v = line.split("=", 1)
        out[sec].setdefault(k.strip(), []).append(v.strip())
    return out


def test_unit_has_the_required_directives():
    u = _unit()
    s = u["Service"]
    one = {k: v[-1] for k, v in s.items()}
    expect = {
        "Type": "notify", "NotifyAccess": "main", "Restart": "on-failure", "User": "vimu", "Group": "vimu",
        "SupplementaryGroups": "dialout", "StateDirectory": "vimu-mav",
        "ExecStart": f"{EXEC} run --config /etc/vimu-mav/vimu-mav.toml",
        "ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes", "NoNewPrivileges": "yes",
        "SystemCallArchitectures": "native", "CapabilityBoundingSet": "", "DevicePolicy": "closed",
        "ProtectKernelTunables": "yes", "ProtectKernelModules": "yes", "ProtectKernelLogs": "yes",
        "ProtectControlGroups": "yes", "ProtectClock": "yes", "ProtectHostname": "yes",
        "LockPersonality": "yes", "MemoryDenyWriteExecute": "yes", "RestrictRealtime": "yes",
        "RestrictNamespaces": "yes", "RestrictSUIDSGID": "yes", "RemoveIPC": "yes", "UMask": "0027",
        "TimeoutStopSec": "10s", "KillSignal": "SIGTERM",
    }
    for k, v in expect.items():
        assert one.get(k) == v, f"[Service] {k}={one.get(k)!r}, expected {v!r}"
    assert "PYTHONUNBUFFERED=1" in s["Environment"]
    assert set(one["RestrictAddressFamilies"].split()) == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_CAN",
                                                            "AF_NETLINK"}
    assert "@system-service" in s["SystemCallFilter"]
    allowed = {d.split()[0] for d in s["DeviceAllow"]}
    assert {"char-ttyACM", "char-ttyAMA", "char-ttyS", "char-ttyUSB"} <= allowed
    assert all(d.split()[1] == "rw" for d in s["DeviceAllow"])
    # a real serial port: PrivateDevices would hide it
    assert one.get("PrivateDevices", "no") == "no"
    wd = one["WatchdogSec"]
    assert re.fullmatch(r"\d+s?", wd) and int(wd.rstrip("s")) >= 5
    assert int(one["RestartSec"].rstrip("s")) >= 1
    # crash loops end: a finite start limit
    assert int(u["Unit"]["StartLimitBurst"][-1]) > 0 and int(u["Unit"]["StartLimitIntervalSec"][-1]) > 0
    assert u["Install"]["WantedBy"] == ["multi-user.target"]


def _analyze() -> str:
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze is not installed on this machine")
    return exe


def _runnable_copy(tmp_path: pathlib.Path) -> pathlib.Path:
    """The unit with ExecStart pointing at an existing binary (verify checks it), everything else kept."""
    text = UNIT.read_text()
    assert EXEC in text
    copy = tmp_path / "vimu-mav.service"
    copy.write_text(text.replace(EXEC, sys.executable + " -m vimu_mav"))
    return copy


def test_systemd_analyze_verify(tmp_path):
    exe = _analyze()
    copy = _runnable_copy(tmp_path)
    assert "User=vimu" in copy.read_text()
    r = subprocess.run([exe, "verify", str(copy)], capture_output=True, text=True, timeout=60)
    # verify reports unknown keys and bad values as warnings with exit status 0: none may mention the unit
    complaints = [ln for ln in (r.stdout + r.stderr).splitlines() if "vimu-mav.service" in ln]
    assert r.returncode == 0 and not complaints, r.stdout + r.stderr


def test_systemd_analyze_verify_catches_a_bad_directive(tmp_path):
    """The check above can fail: a misspelt directive is reported."""
    exe = _analyze()
    copy = _runnable_copy(tmp_path)
    copy.write_text(copy.read_text().replace("ProtectSystem=strict", "ProtectSystem=stricter"))
    r = subprocess.run([exe, "verify", str(copy)], capture_output=True, text=True, timeout=60)
    assert "vimu-mav.service" in r.stdout + r.stderr


def test_systemd_analyze_security_exposure_below_3(tmp_path):
    exe = _analyze()
    copy = _runnable_copy(tmp_path)
    r = subprocess.run([exe, "security", "--offline=yes", "--no-pager", str(copy)], capture_output=True,
                       text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", r.stdout + r.stderr)
    if m is None:
        pytest.skip(f"systemd-analyze security --offline needs systemd >= 252: {r.stderr.strip()[:200]}")
    assert float(m.group(1)) < 3.0, r.stdout


# ------------------------------------------------------------------------------------- udev rule

_MATCH = {"SUBSYSTEM", "SUBSYSTEMS", "KERNEL", "KERNELS", "ACTION", "DRIVERS", "ATTRS", "ENV", "ATTR"}
_ASSIGN = {"SYMLINK", "GROUP", "MODE", "OWNER", "ENV", "TAG", "RUN"}


def _rule_lines() -> list[list[tuple[str, str, str]]]:
    rules = []
    for raw in RULE.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        pairs = []
        for item in re.split(r",\s*", line):
            m = re.fullmatch(r'([A-Z_]+(?:\{[A-Za-z_]+\})?)\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"', item)
            assert m, f"udev rule: cannot parse {item!r} in {raw!r}"
            key, op, val = m.groups()
            base = key.split("{")[0]
            if op in ("==", "!="):
                assert base in _MATCH, f"{key} is not a match key"
            else:
                assert base in _ASSIGN, f"{key} is not an assignment key"
            pairs.append((key, op, val))
        rules.append(pairs)
    return rules


def test_udev_rule_names_the_launchpad_virtual_com_port():
    rules = _rule_lines()
    assert len(rules) == 1
    r = {(k, op): v for k, op, v in rules[0]}
    assert r[("SUBSYSTEM", "==")] == "tty"
    assert r[("ATTRS{idVendor}", "==")] == "1cbe"
    assert r[("ATTRS{idProduct}", "==")] == "00fd"
    assert r[("ENV{ID_USB_INTERFACE_NUM}", "==")] == "00"
    assert r[("SYMLINK", "+=")] == "vimu-board"
    assert r[("GROUP", "=")] == "dialout"
    assert r[("MODE", "=")] == "0660"


def test_deployment_config_uses_the_udev_name():
    from vimu_mav.config import load_config
    assert load_config(ROOT / "config" / "vimu-mav.toml").source.url == "/dev/vimu-board"


# ------------------------------------------------------------------------------------- install script

def test_install_script_is_valid_bash_and_matches_the_unit():
    r = subprocess.run(["bash", "-n", str(INSTALL)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    text = INSTALL.read_text()
    assert os.access(INSTALL, os.X_OK)
    assert "PREFIX=/opt/vimu-mav" in text and "VENV=$PREFIX/venv" in text   # -> EXEC
    assert "/etc/vimu-mav" in text and "vimu-mav.toml" in text
    assert "useradd --system" in text and "usermod -a -G dialout vimu" in text
    assert "99-vimu-board.rules" in text and "systemctl enable" in text
    assert "check-config" in text and "systemd-analyze verify" in text
    shellcheck = shutil.which("shellcheck")
    if shellcheck:
        r = subprocess.run([shellcheck, str(INSTALL)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stdout


# ------------------------------------------------------------------------------------- W^X

_MDWE_CHILD = r"""
import mmap, os, sys
try:
    mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
    sys.exit("W+X mapping was allowed: MDWE not in force")
except OSError:
    pass
os.environ["MAVLINK20"] = "1"
import numpy as np, serial, can
from pymavlink import mavutil
from pymavlink.dialects.v20 import common
mav = common.MAVLink(None, 1, 1)
nan = float("nan")
buf = mav.odometry_encode(1, 1, 2, nan, nan, nan, [1.0, 0.0, 0.0, 0.0], nan, nan, nan, 0.0, 0.0, 0.0,
                          [nan] * 21, [nan] * 21).pack(mav)
assert len(buf) > 20
assert abs(np.linalg.det(np.eye(3) * 2.0) - 8.0) < 1e-12
from vimu_mav.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _under_mdwe(args: list[str], cwd: pathlib.Path) -> subprocess.CompletedProcess:
    """``python -m vimu_mav ARGS`` with W^X enforced by the kernel (inherited across exec)."""
    code = (f"import ctypes, os, sys\n"
            f"libc = ctypes.CDLL(None, use_errno=True)\n"
            f"if libc.prctl(65, 1, 0, 0, 0) != 0: sys.exit(77)\n"      # PR_SET_MDWE, REFUSE_EXEC_GAIN
            f"os.execv(sys.executable, [sys.executable, '-c', {_MDWE_CHILD!r}, *sys.argv[1:]])\n")
    env = dict(os.environ, STATE_DIRECTORY=str(cwd))
    r = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=300,
                       cwd=cwd, env=env)
    if r.returncode == 77:
        pytest.skip("this kernel has no PR_SET_MDWE (Linux < 6.3)")
    return r


def test_python_stack_runs_without_writable_executable_memory(tmp_path):
    r = _under_mdwe(["check-config", str(ROOT / "config" / "vimu-mav.toml")], tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.startswith("OK:")


SIM_SERVICE = """
[source]
url = "sim://flight?imus=2&rate=100&seed=0&duration=20&realtime=0"
[[imu]]
index = 0
rotation = "NONE"
lever_arm_m = [0.02, -0.015, 0.0]
[[imu]]
index = 1
rotation = "ROLL_180_YAW_90"
lever_arm_m = [-0.02, 0.015, 0.005]
[mavlink]
endpoints = ["udpout:127.0.0.1:9"]
[tlog]
path = "mdwe.tlog"
"""


def test_the_service_runs_without_writable_executable_memory(tmp_path):
    """The whole service (simulated board, estimators, fusion, MAVLink, UDP, tlog) under W^X."""
    pytest.importorskip("vimu_mav.service")
    (tmp_path / "sim.toml").write_text(SIM_SERVICE)
    r = _under_mdwe(["run", "--config", str(tmp_path / "sim.toml")], tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    assert (tmp_path / "mdwe.tlog").stat().st_size > 10_000
