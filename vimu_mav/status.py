"""``vimu-mav status``: a live view of a running service, read over MAVLink on loopback.

The service sends everything to ``udpout:127.0.0.1:14551`` (both configs list it); this command listens
there (``--connect``) and shows what the MAVLink layer emits (``vimu_mav.mavlink``):

* link counters: SYS_STATUS ``errors_comm`` (board-link frames lost to CRC/COBS/length errors),
  ``drop_rate_comm`` (0.01 %), ``errors_count1..4`` (each IMU's I²C error counter from the board);
  any NAMED_VALUE_INT as further counters;
* per-IMU health and weights: NAMED_VALUE_FLOAT ``IMU<k>_W`` / ``_MW`` / ``_ST`` / ``_FLT`` (k = index + 1)
  and ``VIMU_NUSED``; SYS_STATUS sensor health bits;
* attitude: ATTITUDE (fused, body FRD -> NED);
* output rates measured from arrivals over the last few seconds, per message (HIGHRES_IMU per id);
* the latest STATUSTEXT lines.

On a terminal the view refreshes in place; otherwise one line per refresh. ``--once`` waits until it has
seen the service for a rate window (or ``--timeout``) and prints one snapshot.
"""
from __future__ import annotations

import logging
import math
import os
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, TextIO

os.environ.setdefault("MAVLINK20", "1")

from .samples import FaultReason, Health  # noqa: E402

logger = logging.getLogger(__name__)

__all__ = ["StatusModel", "render", "summary_line", "main_status"]

RATE_WINDOW_S = 3.0
MAV_STATE = {0: "UNINIT", 1: "BOOT", 2: "CALIBRATING", 3: "STANDBY", 4: "ACTIVE", 5: "CRITICAL",
             6: "EMERGENCY", 7: "POWEROFF", 8: "TERMINATION"}
SEVERITY = ("EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO", "DEBUG")
# SYS_STATUS sensor bits (MAV_SYS_STATUS_SENSOR_*): the ones the service reports
SENSORS = (("gyro", 0x01), ("accel", 0x02), ("mag", 0x04), ("gyro2", 0x8000000), ("accel2", 0x4000000),
           ("mag2", 0x10000000), ("ahrs", 0x200000))


def _text(v: Any) -> str:
    return (v if isinstance(v, str) else bytes(v).decode(errors="replace")).rstrip("\0")


@dataclass
class StatusModel:
    """What the live view shows, fed one received message at a time (``t_s``: local monotonic time).

    The service's own component is recognised by its NAMED_VALUE_FLOAT (``VIMU_NUSED`` / ``IMU<k>_…``)
    or a ``vIMU`` STATUSTEXT; until then the first HEARTBEAT sender is assumed. Messages of other
    components (an autopilot routed through the service) are not mixed in.
    """

    src: tuple[int, int] | None = None
    confirmed: bool = False
    first_t_s: float | None = None
    last_t_s: float | None = None
    heartbeat: Any = None
    sys_status: Any = None
    attitude: Any = None
    named: dict[str, float] = field(default_factory=dict)
    named_int: dict[str, int] = field(default_factory=dict)
    texts: deque = field(default_factory=lambda: deque(maxlen=5))
    arrivals: dict[str, deque] = field(default_factory=dict)
    other_sources: set = field(default_factory=set)
    bad: int = 0
    chunks: dict[int, list[str]] = field(default_factory=dict)   # STATUSTEXT id → chunks so far

    def feed(self, msg: Any, t_s: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.bad += 1
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        ours = (mtype == "NAMED_VALUE_FLOAT" and _text(msg.name).startswith(("VIMU_", "IMU"))) or \
               (mtype == "STATUSTEXT" and _text(msg.text).startswith("vIMU"))
        if ours and (not self.confirmed or src != self.src):
            if self.src is not None and src != self.src:
                self._reset()
            self.src, self.confirmed = src, True
        elif self.src is None and mtype == "HEARTBEAT":
            self.src = src
        if src != self.src:
            self.other_sources.add(src)
            return
        if self.first_t_s is None:
            self.first_t_s = t_s
        self.last_t_s = t_s
        key = mtype if mtype != "HIGHRES_IMU" else f"HIGHRES_IMU[{getattr(msg, 'id', 0)}]"
        dq = self.arrivals.setdefault(key, deque())
        dq.append(t_s)
        while dq and dq[0] < t_s - RATE_WINDOW_S:
            dq.popleft()
        if mtype == "HEARTBEAT":
            self.heartbeat = msg
        elif mtype == "SYS_STATUS":
            self.sys_status = msg
        elif mtype == "ATTITUDE":
            self.attitude = msg
        elif mtype == "NAMED_VALUE_FLOAT":
            self.named[_text(msg.name)] = float(msg.value)
        elif mtype == "NAMED_VALUE_INT":
            self.named_int[_text(msg.name)] = int(msg.value)
        elif mtype == "STATUSTEXT":
            text = _text(msg.text)
            tid = int(getattr(msg, "id", 0) or 0)
            if tid:
                # a chunk of a long text (MAVLink 2 id / chunk_seq): shown whole once its last chunk came
                parts = self.chunks.setdefault(tid, [])
                if int(getattr(msg, "chunk_seq", 0)) == 0:
                    parts.clear()
                parts.append(text)
                if len(text) == 50:
                    return
                text = "".join(self.chunks.pop(tid))
                while len(self.chunks) > 8:            # chunks whose end never came
                    self.chunks.pop(next(iter(self.chunks)))
            self.texts.append((t_s, int(msg.severity), text))

    def _reset(self) -> None:
        keep = self.other_sources
        self.__init__()  # type: ignore[misc]
        self.other_sources = keep

    def rates_hz(self, now_s: float) -> dict[str, float]:
        """Arrivals per second over the last :data:`RATE_WINDOW_S` (or since the first message)."""
        out = {}
        if self.first_t_s is None:
            return out
        window = min(RATE_WINDOW_S, max(now_s - self.first_t_s, 1e-3))
        for k, dq in self.arrivals.items():
            n = sum(1 for t in dq if t >= now_s - window)
            out[k] = n / window
        return out

    @property
    def imus(self) -> list[int]:
        """1-based IMU numbers (k of ``IMU<k>_W``) seen."""
        ks = set()
        for name in self.named:
            head, _, tail = name.partition("_")
            if head.startswith("IMU") and head[3:].isdigit():
                ks.add(int(head[3:]))
        return sorted(ks)

    def ready(self, now_s: float) -> bool:
        """Seen the service for a whole rate window (what ``--once`` waits for)."""
        return self.confirmed and self.first_t_s is not None and now_s - self.first_t_s >= RATE_WINDOW_S


def _reasons(bits: float | None) -> str:
    if bits is None or math.isnan(bits):
        return "?"
    r = FaultReason(int(bits))
    return "|".join(m.name for m in FaultReason if m and (r & m) and m.name) or "-"


def _state(v: float | None) -> str:
    if v is None or math.isnan(v):
        return "?"
    try:
        return Health(int(v)).name
    except ValueError:
        return str(int(v))


def _fmt_rates(rates: dict[str, float]) -> str:
    order = ("HEARTBEAT", "SYS_STATUS", "ATTITUDE", "ATTITUDE_QUATERNION", "ODOMETRY", "NAMED_VALUE_FLOAT",
             "TIMESYNC", "STATUSTEXT")
    keys = [k for k in order if k in rates] + sorted(k for k in rates if k.startswith("HIGHRES_IMU")) + \
        sorted(k for k in rates if k not in order and not k.startswith("HIGHRES_IMU"))
    return "  ".join(f"{k} {rates[k]:.1f}" for k in keys)


def render(m: StatusModel, url: str, now_s: float) -> list[str]:
    """The snapshot as lines of text (no terminal codes)."""
    lines = [f"vimu-mav status  {url}"]
    if m.src is None:
        lines.append("  waiting for the service (no HEARTBEAT yet)")
        if m.other_sources:
            lines.append(f"  heard other systems: {sorted(m.other_sources)}")
        return lines
    age = now_s - m.last_t_s if m.last_t_s is not None else math.inf
    hb = m.heartbeat
    state = MAV_STATE.get(hb.system_status, str(hb.system_status)) if hb is not None else "?"
    lines.append(f"  system {m.src[0]} component {m.src[1]}  state {state}  last message {age:.1f} s ago"
                 + ("" if m.confirmed else "  (not yet identified as vimu-mav)"))
    s = m.sys_status
    if s is not None:
        i2c = "  ".join(f"IMU{k + 1} {getattr(s, f'errors_count{k + 1}')}" for k in range(4)
                        if k + 1 in m.imus or getattr(s, f"errors_count{k + 1}"))
        lines.append(f"  link      board-link errors {s.errors_comm}  drop {s.drop_rate_comm / 100:.2f} %"
                     + (f"  I2C errors {i2c}" if i2c else ""))
        bits = "  ".join(f"{name} {'ok' if s.onboard_control_sensors_health & b else 'BAD'}"
                         for name, b in SENSORS if s.onboard_control_sensors_present & b)
        lines.append(f"  sensors   {bits}")
    if m.named_int:
        lines.append("  counters  " + "  ".join(f"{k} {v}" for k, v in sorted(m.named_int.items())))
    nused = m.named.get("VIMU_NUSED")
    lines.append(f"  fusion    IMUs used {int(nused) if nused is not None else '?'}")
    for k in m.imus:
        g = m.named.get
        w, mw = g(f"IMU{k}_W"), g(f"IMU{k}_MW")
        lines.append(f"    IMU{k}  {_state(g(f'IMU{k}_ST')):<12} weight {_num(w)}  mag weight {_num(mw)}  "
                     f"faults {_reasons(g(f'IMU{k}_FLT'))}")
    a = m.attitude
    if a is not None:
        lines.append(f"  attitude  roll {math.degrees(a.roll):7.2f}°  pitch {math.degrees(a.pitch):7.2f}°  "
                     f"yaw {math.degrees(a.yaw):7.2f}°   rates {math.degrees(a.rollspeed):6.1f} "
                     f"{math.degrees(a.pitchspeed):6.1f} {math.degrees(a.yawspeed):6.1f} °/s")
    lines.append(f"  rates Hz  {_fmt_rates(m.rates_hz(now_s))}")
    for t, sev, text in m.texts:
        lines.append(f"  text      {now_s - t:5.1f} s ago  {SEVERITY[sev] if 0 <= sev < 8 else sev:<9} {text}")
    if m.bad:
        lines.append(f"  {m.bad} undecodable packets received")
    return lines


def _num(v: float | None) -> str:
    return "   ?" if v is None or math.isnan(v) else f"{v:4.2f}"


def summary_line(m: StatusModel, now_s: float) -> str:
    """One line for a non-terminal output (logs, pipes)."""
    if m.src is None:
        return "waiting for the service"
    parts = [f"sys {m.src[0]}/{m.src[1]}"]
    if m.heartbeat is not None:
        parts.append(MAV_STATE.get(m.heartbeat.system_status, "?"))
    if m.sys_status is not None:
        parts.append(f"link_errors {m.sys_status.errors_comm}")
    for k in m.imus:
        parts.append(f"IMU{k} {_state(m.named.get(f'IMU{k}_ST'))} w={_num(m.named.get(f'IMU{k}_W')).strip()}")
    if m.attitude is not None:
        a = m.attitude
        parts.append(f"rpy {math.degrees(a.roll):.1f} {math.degrees(a.pitch):.1f} {math.degrees(a.yaw):.1f}°")
    r = m.rates_hz(now_s)
    if "ATTITUDE" in r:
        parts.append(f"ATTITUDE {r['ATTITUDE']:.1f} Hz")
    return "  ".join(parts)


def main_status(args: Any, out: TextIO | None = None) -> int:
    """``vimu-mav status [--connect URL] [--once] [--timeout S]``."""
    from pymavlink import mavutil
    out = out or sys.stdout
    url = args.connect
    try:
        conn = mavutil.mavlink_connection(url, source_system=255, source_component=190)
    except OSError as exc:
        print(f"error: cannot listen on {url}: {exc}", file=sys.stderr)
        return 2
    model = StatusModel()
    tty = out.isatty() and not args.once
    refresh_s = 0.5 if tty else 1.0
    start = time.monotonic()
    next_draw = start + refresh_s
    try:
        while True:
            msg = conn.recv_match(blocking=True, timeout=0.1)
            now = time.monotonic()
            if msg is not None:
                model.feed(msg, now)
            if args.once:
                if model.ready(now):
                    break
                if now - start > args.timeout:
                    if model.src is None:
                        print(f"error: nothing from the service on {url} within {args.timeout:g} s "
                              "(is it running, with an endpoint udpout:127.0.0.1:14551?)", file=sys.stderr)
                        return 1
                    break
                continue
            if now >= next_draw:
                next_draw = now + refresh_s
                if tty:
                    out.write("\x1b[H\x1b[J" + "\n".join(render(model, url, now)) + "\n")
                else:
                    out.write(summary_line(model, now) + "\n")
                out.flush()
    except KeyboardInterrupt:
        return 0
    finally:
        conn.close()
    out.write("\n".join(render(model, url, time.monotonic())) + "\n")
    out.flush()
    return 0
