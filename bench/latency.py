"""End-to-end latency and CPU use of the live service: board frame on a pty → ATTITUDE datagram on UDP.

    python bench/latency.py [--rates 100,200,400] [--seconds 10] [--warmup 2] [--default-rates]
                            [--stream-rate odometry_hz=50 ...] [--json]

For each rate R (Hz per IMU, two IMUs):

1. The bench makes the frames first (``vimu_mav.sim.BoardSim`` bodies of a ``flight`` at R Hz, chip ODR R,
   framed with ``vimu_mav.protocol.frame``), so that streaming costs it next to nothing.
2. It opens a pseudo-terminal (raw), binds a UDP socket on 127.0.0.1 (free port, kernel receive
   timestamps ``SO_TIMESTAMPNS``), writes a small TOML in a temporary directory (the simulator's mounts,
   ATTITUDE at ``min(400, 2R)`` Hz so that every epoch is due, no watchdog, state in the temporary
   directory) and starts ``vimu-mav run --config T --source /dev/pts/N --endpoint udpout:127.0.0.1:PORT
   --duration D`` (bounded by D, and stopped with SIGTERM at the end).
3. Once the service has the pty open (``/proc/PID/fd``), the bench writes each frame at its simulated
   time (the time its last byte leaves the board's UART) and records ``time.time_ns()`` right after the
   ``write`` of the frame returned; between frames it waits in ``select`` on the UDP socket.
4. The latency of an epoch is the kernel receive time of the ATTITUDE whose ``time_boot_ms`` equals the
   epoch time (``(t_IMU0 + t_IMU1) // 2``, board µs → ms, unique at ≤ 400 Hz) minus the send time of the
   frame that closed it (the later of the two). Epochs closed during the warm-up are not counted.

``--default-rates``: the service's default stream rates (ATTITUDE 50 Hz) instead of ATTITUDE at every
epoch; the latency is then that of the epochs that carried an ATTITUDE (the others send nothing).
``--stream-rate NAME=HZ`` (repeatable): one more ``[mavlink.rates]`` entry in the TOML (e.g.
``odometry_hz=50``: every due epoch on the 50 Hz grid of the other streams).

``loop``: the service's loop counters from its exit log (service.py: passes, sleeps on the endpoints,
waits on the board, re-reads, probes, due epochs on time / late / not due, the learnt arrival margin) and
``clock_skew_ppm``, the skew of its board → host clock model at exit.

CPU: utime + stime of the service (``/proc/PID/stat``) over the measured window / wall time of the
window, in % of one core (``cpu_sys_percent``: the stime part); ``wakeups_per_s``: its voluntary context
switches per second (each wait that ended: a frame, a datagram or a timeout woke it). ``attitude_coverage`` is the share of measured epochs whose ATTITUDE arrived;
``write_blocked`` counts frames the pty refused (the service not reading fast enough).
"""
from __future__ import annotations

import argparse
import json
import os
import select
import shutil
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
import tty
from pathlib import Path
from typing import Any

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from vimu_mav.align import EpochAligner  # noqa: E402
from vimu_mav.fusion import FusionParams  # noqa: E402
from vimu_mav.protocol import HEADER, MSG_IMU_FULL, MSG_IMU_RAW, StreamDecoder, frame  # noqa: E402
from vimu_mav.samples import ImuSample  # noqa: E402
from vimu_mav.sim import DEFAULT_LEVERS_M, DEFAULT_MOUNTS, BoardSim, SimConfig  # noqa: E402

ATTITUDE_ID = 30
SYS_STATUS_ID = 1
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
CLK_TCK = os.sysconf("SC_CLK_TCK")


def config_toml(rate_hz: float, port: int, state: Path, attitude_hz: float | None = None,
                stream_rates: dict[str, float] | None = None) -> str:
    """The service configuration of one run (two IMUs mounted as the simulator mounts them).

    ``attitude_hz`` None: ``min(400, 2 R)`` so that every epoch is due; 0: the default rates untouched.
    ``stream_rates``: more ``[mavlink.rates]`` entries (``{"odometry_hz": 50.0}``)."""
    att = min(400.0, 2.0 * rate_hz) if attitude_hz is None else attitude_hz
    entries = ({"attitude_hz": att} if att else {}) | dict(stream_rates or {})
    rates = ("[mavlink.rates]\n" + "".join(f"{k} = {v:g}\n" for k, v in entries.items()) + "\n"
             if entries else "")
    imus = "".join(f'[[imu]]\nindex = {k}\nrotation = "{DEFAULT_MOUNTS[k]}"\n'
                   f"lever_arm_m = [{', '.join(repr(float(x)) for x in DEFAULT_LEVERS_M[k])}]\n\n"
                   for k in range(2))
    return (f'[source]\nurl = "/dev/null"\n\n{imus}'
            f'[mavlink]\nmode = "standalone"\nsysid = 1\nendpoints = ["udpout:127.0.0.1:{port}"]\n\n'
            f"{rates}"
            f'[service]\nwatchdog = false\nstatus_interval_s = 600.0\nparam_file = "{state / "params.json"}"\n')


def make_frames(rate_hz: float, duration_s: float, seed: int = 1) -> list[tuple[float, bytes, int, int]]:
    """(due s, wire frame, imu or -1, board t_us) for every frame the simulated board sends."""
    cfg = SimConfig(scenario="flight", duration_s=max(20.0, duration_s), seed=seed, rate_hz=rate_hz,
                    odr_hz=rate_hz)
    out = []
    for t, body in BoardSim(cfg).bodies():
        if t > duration_s:
            break
        mtype, src, _seq, t_us = HEADER.unpack_from(body)
        imu = src if mtype in (MSG_IMU_RAW, MSG_IMU_FULL) else -1
        out.append((t, frame(body), imu, t_us))
    return out


def closing_frames(frames: list[tuple[float, bytes, int, int]]) -> dict[int, int]:
    """Frame index -> ATTITUDE time_boot_ms of the epoch that frame closes.

    The frames are decoded and grouped by the service's own :class:`~vimu_mav.align.EpochAligner`
    (default fusion parameters), so that an epoch split by a long I²C clock stretch is attributed to the
    frame that really closed it. Epochs whose ms collides with another's are left out (ambiguous).
    """
    fp = FusionParams()
    dec = StreamDecoder()
    aligner = EpochAligner(2, fp.max_skew_frac, fp.timeout_periods)
    out: dict[int, int] = {}
    seen: dict[int, int] = {}
    for i, (_, wire, imu, _) in enumerate(frames):
        if imu < 0:
            dec.feed(wire)
            continue
        for ev in dec.feed(wire):
            if isinstance(ev, ImuSample):
                for t, _, _ in aligner.push(ev, ()):
                    ms = (t // 1000) & 0xFFFFFFFF
                    seen[ms] = seen.get(ms, 0) + 1
                    out[i] = ms
    return {i: ms for i, ms in out.items() if seen[ms] == 1}


def cpu_s(pid: int) -> float:
    """utime + stime of a process, seconds."""
    return sum(cpu_split_s(pid))


def cpu_split_s(pid: int) -> tuple[float, float]:
    """(utime, stime) of a process, seconds."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[11]) / CLK_TCK, int(fields[12]) / CLK_TCK


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def ctxt_switches(pid: int) -> dict[str, int]:
    """Voluntary (waits) and involuntary (preempted) context switches of a process so far."""
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(("voluntary_ctxt_switches", "nonvoluntary_ctxt_switches")):
                k, v = line.split(":")
                out[k.split("_")[0]] = int(v)
    return out


def _has_open(pid: int, path: str) -> bool:
    try:
        for fd in os.listdir(f"/proc/{pid}/fd"):
            try:
                if os.readlink(f"/proc/{pid}/fd/{fd}") == path:
                    return True
            except OSError:
                continue
    except OSError:
        pass
    return False


def _attitudes(data: bytes, sys_status: list[int] | None = None) -> list[int]:
    """time_boot_ms of every ATTITUDE packet in a datagram (MAVLink 1 or 2; one or more packets);
    SYS_STATUS ``errors_comm`` (the board link's damaged frames) appended to ``sys_status``."""
    out = []
    i, n = 0, len(data)
    while i < n:
        stx = data[i]
        if stx == 0xFD and i + 10 <= n:
            ln, incompat = data[i + 1], data[i + 2]
            msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            pay = data[i + 10:i + 10 + ln]
            size = 10 + ln + 2 + (13 if incompat & 1 else 0)
        elif stx == 0xFE and i + 6 <= n:
            ln = data[i + 1]
            msgid = data[i + 5]
            pay = data[i + 6:i + 6 + ln]
            size = 6 + ln + 2
        else:
            break
        if msgid == ATTITUDE_ID:
            out.append(struct.unpack("<I", (pay + b"\x00" * 4)[:4])[0])
        elif msgid == SYS_STATUS_ID and sys_status is not None:
            sys_status.append(struct.unpack_from("<H", pay + b"\x00" * 32, 20)[0])
        i += size
    return out


def _command(profile: str | None = None) -> list[str]:
    """``vimu-mav`` (the console script), or the same under cProfile writing ``profile``."""
    if profile:
        # CPU time (user + system, syscalls included), not wall time: where the service's CPU goes
        code = ("import cProfile, sys, time; from vimu_mav.cli import main; "
                "p = cProfile.Profile(time.process_time); rc = p.runcall(main, sys.argv[1:]); "
                f"p.dump_stats({profile!r}); sys.exit(rc)")
        return [sys.executable, "-c", code]
    exe = shutil.which("vimu-mav")
    return [exe] if exe else [sys.executable, "-m", "vimu_mav"]


def live_run(rate_hz: float, seconds: float, warmup_s: float, profile: str | None = None,
             keep_series: bool = False, nice: int | None = None, attitude_hz: float | None = None,
             fifo: int | None = None, stream_rates: dict[str, float] | None = None) -> dict[str, Any]:
    """One live run at 2 × ``rate_hz``; see the module docstring. ``profile``: run the service under
    cProfile and write its statistics there (latency and CPU figures are then not representative).
    ``nice``: a diagnostic, the service's scheduling priority (negative needs root): shows how much of the
    tail is the machine's CPU contention rather than the service. ``keep_series``: also return
    ``series``, the (epoch ms, latency ms) pairs. ``attitude_hz``: see :func:`config_toml` (0: the
    default stream rates, for the CPU use of an ordinary configuration). ``fifo``: a diagnostic, run the
    service under SCHED_FIFO at this priority (root), as a systemd unit can with CPUSchedulingPolicy=fifo:
    separates the scheduler's share of the tail from the service's."""
    total = warmup_s + seconds
    frames = make_frames(rate_hz, total + 0.5)
    closing = closing_frames(frames)
    tmp = Path(tempfile.mkdtemp(prefix="vimu-lat-"))
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    pts = os.ttyname(slave)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    port = sock.getsockname()[1]
    (tmp / "bench.toml").write_text(config_toml(rate_hz, port, tmp, attitude_hz, stream_rates))
    env = dict(os.environ, STATE_DIRECTORY=str(tmp))
    log = open(tmp / "service.log", "wb")
    proc = subprocess.Popen(_command(profile) + ["-v", "run", "--config", str(tmp / "bench.toml"), "--source", pts,
                                          "--endpoint", f"udpout:127.0.0.1:{port}",
                                          "--duration", f"{total + 30.0:g}"],
                            stdout=log, stderr=subprocess.STDOUT, env=env, cwd=tmp)
    recv: dict[int, int] = {}               # epoch ms -> receive ns (first ATTITUDE with it)
    sent: dict[int, int] = {}               # epoch ms -> send ns of the closing frame (before its write)
    sent_after: dict[int, int] = {}         # epoch ms -> the time its write returned
    n_att = 0
    blocked = 0
    write_ns = 0
    ctxt0: dict[str, int] = {}
    link_errors: list[int] = []             # SYS_STATUS errors_comm as the service reported it

    def drain() -> None:
        nonlocal n_att
        while True:
            try:
                data, anc, _, _ = sock.recvmsg(2048, 64)
            except BlockingIOError:
                return
            t_rx = time.time_ns()
            for level, kind, val in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                    sec, nsec = struct.unpack("qq", val[:16])
                    t_rx = sec * 1_000_000_000 + nsec
            for ms in _attitudes(data, link_errors):
                n_att += 1
                recv.setdefault(ms, t_rx)

    if nice is not None:
        os.setpriority(os.PRIO_PROCESS, proc.pid, nice)
    fifo_error = None
    if fifo is not None:
        try:
            os.sched_setscheduler(proc.pid, os.SCHED_FIFO, os.sched_param(fifo))
        except OSError as e:                # not root: the run goes on with normal scheduling
            fifo_error = str(e)
    try:
        t_wait = time.monotonic() + 30.0
        while not _has_open(proc.pid, pts):
            if proc.poll() is not None or time.monotonic() > t_wait:
                raise RuntimeError(f"service did not open {pts}: see {tmp / 'service.log'}:\n"
                                   + (tmp / "service.log").read_text()[-2000:])
            time.sleep(0.02)
        t0 = time.monotonic()
        cpu0 = wall0 = None
        sys0 = sys1 = 0.0
        first_measured = None
        for i, (t_due, wire, _imu, _t_us) in enumerate(frames):
            if cpu0 is None and t_due >= warmup_s:
                cpu0, wall0 = cpu_s(proc.pid), time.monotonic()
                sys0 = cpu_split_s(proc.pid)[1]
                ctxt0 = ctxt_switches(proc.pid)
                first_measured = i
            while True:
                left = t0 + t_due - time.monotonic()
                if left <= 0:
                    break
                r, _, _ = select.select([sock], [], [], left)
                if r:
                    drain()
            t_tx = time.time_ns()
            try:
                os.write(master, wire)
            except BlockingIOError:
                blocked += 1
                continue
            if i in closing:
                # the time just before the write: the service, woken by it, may run before we return;
                # the time after it bounds the latency from below (the frame was readable by then)
                t_after = time.time_ns()
                sent[closing[i]] = t_tx
                sent_after[closing[i]] = t_after
                write_ns = max(write_ns, t_after - t_tx)
        cpu1, wall1 = cpu_s(proc.pid), time.monotonic()
        sys1 = cpu_split_s(proc.pid)[1]
        rss = rss_mb(proc.pid)
        ctxt = ctxt_switches(proc.pid)
        if ctxt0:
            ctxt = {k: v - ctxt0.get(k, 0) for k, v in ctxt.items()}
        t_end = time.monotonic() + 0.3
        while time.monotonic() < t_end:
            r, _, _ = select.select([sock], [], [], 0.05)
            if r:
                drain()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)
        log.close()
        sock.close()
        os.close(master)
        os.close(slave)
    measured = [ms for i, ms in closing.items() if first_measured is not None and i >= first_measured
                and ms in sent]
    series = [(ms, (recv[ms] - sent[ms]) / 1e6) for ms in measured if ms in recv]
    lat_ms = sorted(x for _, x in series)
    low_ms = sorted((recv[ms] - sent_after[ms]) / 1e6 for ms in measured if ms in recv)
    wall = wall1 - wall0 if wall0 is not None else 0.0
    cpu = 100.0 * (cpu1 - cpu0) / wall if cpu0 is not None and wall > 0 else None
    res: dict[str, Any] = {"rate_hz": rate_hz, "attitude_hz": attitude_hz, "fifo": fifo, "fifo_error": fifo_error,
                           "epochs": len(measured), "matched": len(lat_ms),
                           "attitude_coverage": len(lat_ms) / len(measured) if measured else 0.0,
                           "attitudes_received": n_att, "write_blocked": blocked,
                           "write_max_ms": write_ns / 1e6, "ctxt_switches": ctxt,
                           # damaged frames the service's decoder counted (last SYS_STATUS): a host that
                           # lost bytes would show them here; with write_blocked 0 no frame was refused
                           "link_errors": link_errors[-1] if link_errors else None,
                           "cpu_percent": cpu,
                           # of which in the kernel (stime: syscalls, wake-ups, the pty and UDP paths)
                           "cpu_sys_percent": 100.0 * (sys1 - sys0) / wall if cpu0 is not None and wall > 0
                           else None,
                           # the service's waits that ended (voluntary context switches) per second:
                           # its wake-ups, whether a frame, a datagram or a timeout woke it
                           "wakeups_per_s": ctxt.get("voluntary", 0) / wall if ctxt0 and wall > 0 else None,
                           # CPU per epoch: the service's CPU time over the epochs the board sent
                           "cpu_us_per_epoch": cpu / 100.0 / rate_hz * 1e6 if cpu is not None else None,
                           "window_s": wall, "service_rss_mb": rss,
                           "exit_code": proc.returncode}
    res["loop"] = loop_counts((tmp / "service.log").read_text(errors="replace"))
    if keep_series:
        res["series"] = series
    if lat_ms:
        res.update(p50_ms=statistics.median(lat_ms), p99_ms=lat_ms[min(len(lat_ms) - 1,
                                                                    int(round(0.99 * (len(lat_ms) - 1))))],
                   max_ms=lat_ms[-1], min_ms=lat_ms[0],
                   # the same from the end of the write: a lower bound when the bench itself was
                   # preempted around its write (the figures above are the conservative ones)
                   p99_ms_lower=low_ms[min(len(low_ms) - 1, int(round(0.99 * (len(low_ms) - 1))))],
                   slow_writes=sum(1 for ms in measured if ms in sent_after
                                   and sent_after[ms] - sent[ms] > 100_000))
    if proc.returncode != 0 or not lat_ms:
        # keep the service's log of a failed run (and say where it is)
        res["service_log"] = str(tmp / "service.log")
    else:
        shutil.rmtree(tmp, ignore_errors=True)
    return res


LOOP_FIELDS = ("passes", "sleeps on the endpoints", "waits on the board", "re-reads", "probes",
               "due epochs on time", "late", "not due", "samples", "epochs")


def loop_counts(log_text: str) -> dict[str, int]:
    """The service's loop counters from its last ``loop:`` log line (service.py ``_shutdown``): passes,
    sleeps on the endpoints, waits on the board, re-reads, probes, due epochs on time / late, samples,
    epochs; {} when the line is missing."""
    import re
    lines = [ln for ln in log_text.splitlines() if "loop: " in ln]
    if not lines:
        return {}
    line = lines[-1].split("loop: ", 1)[1]
    out: dict[str, Any] = {}
    m = re.search(r"margin (\d+) µs", line)
    if m:
        out["margin_us"] = int(m.group(1))
    m = re.search(r"clock: board -> host skew (-?[\d.]+) ppm", log_text)
    if m:
        out["clock_skew_ppm"] = float(m.group(1))
    for name in LOOP_FIELDS:
        m = re.search(r"(\d+) " + re.escape(name) + r"\b", line)
        if m:
            out[name] = int(m.group(1))
    return out


def run_all(rates: list[float], seconds: float, warmup_s: float, nice: int | None = None,
            fifo: int | None = None, attitude_hz: float | None = None,
            stream_rates: dict[str, float] | None = None) -> list[dict[str, Any]]:
    """One :func:`live_run` per rate; a run that fails is reported (``error``), the others still run."""
    out = []
    for r in rates:
        try:
            out.append(live_run(r, seconds, warmup_s, nice=nice, fifo=fifo, attitude_hz=attitude_hz,
                                stream_rates=stream_rates))
        except (OSError, RuntimeError, subprocess.SubprocessError) as e:
            out.append({"rate_hz": r, "error": str(e), "epochs": 0, "matched": 0, "write_blocked": 0,
                        "window_s": 0.0})
    return out


def print_profile(path: str, top: int = 30) -> None:
    import pstats
    pstats.Stats(path).sort_stats("tottime").print_stats(top)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", default="100,200,400", help="Hz per IMU, comma-separated")
    ap.add_argument("--seconds", type=float, default=10.0, help="measured seconds per rate")
    ap.add_argument("--warmup", type=float, default=2.0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--nice", type=int, default=None,
                    help="diagnostic: run the service at this priority (e.g. -10, needs root)")
    ap.add_argument("--fifo", type=int, default=None, metavar="PRIO",
                    help="diagnostic: run the service under SCHED_FIFO at PRIO (e.g. 10, needs root)")
    ap.add_argument("--default-rates", action="store_true",
                    help="the service's default stream rates (ATTITUDE 50 Hz) instead of ATTITUDE at every "
                         "epoch; latency over the epochs that carried an ATTITUDE")
    ap.add_argument("--profile", metavar="OUT.prof", help="one run (the first rate) with the service under "
                                                          "cProfile; prints the top functions")
    ap.add_argument("--stream-rate", action="append", default=[], metavar="NAME=HZ",
                    help="one more [mavlink.rates] entry, e.g. odometry_hz=50 (repeatable)")
    args = ap.parse_args()
    att = 0.0 if args.default_rates else None
    streams = {k.strip(): float(v) for k, v in (a.split("=", 1) for a in args.stream_rate)}
    if args.profile:
        r = live_run(float(args.rates.split(",")[0]), args.seconds, args.warmup, os.path.abspath(args.profile),
                     attitude_hz=att, stream_rates=streams)
        print(f"profiled run: CPU {r['cpu_percent']:.1f} % (inflated by the profiler), {r['matched']} epochs")
        print_profile(os.path.abspath(args.profile))
        return 0
    res = run_all([float(x) for x in args.rates.split(",")], args.seconds, args.warmup, args.nice, args.fifo,
                  attitude_hz=att, stream_rates=streams)
    if args.json:
        print(json.dumps(res))
        return 0
    for r in res:
        if "error" in r:
            print(f"2 x {r['rate_hz']:g} Hz: failed: {r['error']}")
            continue
        w = r.get("wakeups_per_s")
        label = " (default rates)" if args.default_rates else ""
        label += "".join(f" {k}={v:g}" for k, v in streams.items())
        print(f"2 x {r['rate_hz']:g} Hz{label}: latency p50 "
              f"{r.get('p50_ms', float('nan')):.3f} ms, p99 "
              f"{r.get('p99_ms', float('nan')):.3f} ms, max {r.get('max_ms', float('nan')):.3f} ms over "
              f"{r['matched']}/{r['epochs']} epochs; CPU {r['cpu_percent']:.1f} % of a core "
              f"({r['cpu_us_per_epoch']:.0f} µs/epoch, kernel {r['cpu_sys_percent']:.1f} %); wake-ups {w if w is None else round(w)}/s; "
              f"RSS {r['service_rss_mb']:.1f} MB; blocked writes {r['write_blocked']}; "
              f"link errors {r['link_errors']}")
        lp = r.get("loop") or {}
        if lp:
            print("    loop: " + ", ".join(f"{lp[k]} {k}" for k in LOOP_FIELDS if k in lp)
                  + (f"; arrival margin {lp['margin_us']} µs" if "margin_us" in lp else "")
                  + (f"; clock skew {lp['clock_skew_ppm']:g} ppm" if "clock_skew_ppm" in lp else ""))
        if "service_log" in r:
            print(f"    service log kept: {r['service_log']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
