"""``vimu-mav replay INPUT --out OUT.tlog``: the whole pipeline on a recording, as fast as it can.

INPUT is one of:

* **our tlog** (recorded by ``vimu-mav run``): the raw board bodies it holds are re-decoded and fed to a
  fresh :class:`~vimu_mav.session.Session` in recording order, interleaved with the MAVLink messages the
  service received (commands, parameter sets), exactly as the live loop did — so the outputs equal the
  live session's;
* **a raw capture** of the board link (bytes as they came off the wire, e.g. ``vimu-mav sim --out``);
* **a third-party autopilot tlog** whose IMUs arrive as RAW_IMU(id), SCALED_IMU, SCALED_IMU2,
  SCALED_IMU3 or HIGHRES_IMU(id), already in the body frame: they become the virtual IMU's inputs with
  identity mountings.

OUT.tlog is timestamped from the input (the recorded timestamps, or board time for a capture), never
from the wall clock: two replays of one input give byte-identical files.
"""
from __future__ import annotations

import dataclasses
import logging
import os
import sys
from pathlib import Path
from typing import Any

from .config import Config, ConfigError, ImuConfig, load_config
from .protocol import StreamDecoder, frame
from .samples import BodyImuSample, ImuSample, RawCounts, SampleFlags
from .params import ParamRegistry, f32
from .session import Session, param_specs
from .resume import ResumeState
from .tlog import (TUNNEL_PAYLOAD_BOARD, TUNNEL_PAYLOAD_RESUME, TlogReader, TlogWriter, read_autopilot_tlog,
                   tunnel_payload, unpack_records)

log = logging.getLogger(__name__)

TLOG_TS_MIN_US = 10**15          # a tlog prefix is Unix µs: after 2001 it is above 1e15
CAPTURE_CHUNK = 4096
#: longest sample period accepted from third-party telemetry (public tlogs carry IMUs at 1-5 Hz)
AUTOPILOT_MAX_DT_S = 2.0


@dataclasses.dataclass
class ReplayStats:
    kind: str = ""
    events: int = 0
    samples: int = 0
    epochs: int = 0
    inputs: int = 0            # MAVLink messages re-injected (commands, parameter sets)
    outputs: int = 0
    decode_errors: int = 0
    reader_bad: int = 0


def detect(path: str | os.PathLike[str]) -> str:
    """'vimu' (our tlog), 'autopilot' (a third-party tlog) or 'capture' (raw board bytes)."""
    p = Path(path)
    with open(p, "rb") as f:
        head = f.read(1 << 16)
    if len(head) >= 9 and int.from_bytes(head[:8], "big") > TLOG_TS_MIN_US and head[8] in (0xFE, 0xFD):
        for _, msg in TlogReader(p):
            if msg.get_type() == "TUNNEL" and msg.payload_type == TUNNEL_PAYLOAD_BOARD:
                return "vimu"
            if msg.get_type() in ("RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "HIGHRES_IMU",
                                  "ATTITUDE"):
                return "autopilot"
        return "autopilot"
    return "capture"


class _Progress:
    """A one-line progress indicator on a terminal (stderr), silent otherwise."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total = max(total, 1)
        self.enabled = enabled and sys.stderr.isatty()
        self._shown = -1

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        pct = min(100, done * 100 // self.total)
        if pct != self._shown:
            self._shown = pct
            bar = "#" * (pct // 4)
            sys.stderr.write(f"\rreplay [{bar:<25}] {pct:3d}%")
            sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def _own(msg: Any, session: Session) -> bool:
    """A packet the service itself sent (or its tlog's board records): not an input."""
    return msg.get_srcSystem() == session.component.sysid and msg.get_srcComponent() == session.component.compid


class Replayer:
    """Drive a session from a recording into a :class:`TlogWriter` (sample-time timestamps)."""

    def __init__(self, cfg: Config, out: TlogWriter, progress: _Progress | None = None) -> None:
        self.cfg = cfg
        self.out = out
        self.stats = ReplayStats()
        self.progress = progress
        self.session: Session | None = None

    def _emit(self, msgs: list[Any], t_us: int) -> None:
        for m in msgs:
            self.out.write(m, t_us)
        self.stats.outputs += len(msgs)

    # -- our tlog ---------------------------------------------------------------------------------------
    def _recorded_parameters(self, path: Path) -> ParamRegistry:
        """The parameters the live session ran with: the PARAM_VALUE snapshot the service writes at the
        head of its tlog (values differing from this configuration's only beyond float32 rounding are
        the configuration's own and are kept exactly)."""
        from .config import mavlink_identity
        params = ParamRegistry(param_specs(self.cfg))
        ident = mavlink_identity(self.cfg)
        for _, msg in TlogReader(path):
            mtype = msg.get_type()
            if mtype == "TUNNEL":
                break
            if mtype == "PARAM_VALUE" and msg.get_srcComponent() == ident.compid:
                name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
                name = name.rstrip("\0")
                if name in params and f32(params.get(name)) != msg.param_value:
                    params.set(name, msg.param_value, persist=False)
        return params

    def our_tlog(self, path: Path) -> None:
        self.stats.kind = "vimu"
        session = self.session = Session(self.cfg, self._recorded_parameters(path))
        dec = StreamDecoder()
        reader = TlogReader(path)
        n = 0
        for ts, msg in reader:
            n += 1
            if msg.get_type() == "TUNNEL" and msg.payload_type == TUNNEL_PAYLOAD_BOARD:
                wire = b"".join(frame(b) for b in unpack_records(tunnel_payload(msg)))
                events = dec.feed(wire, ts * 1e-6)
                self.stats.events += len(events)
                for ev in events:
                    if isinstance(ev, ImuSample):
                        self.stats.samples += 1
                    self._emit(session.on_event(ev, dec.counters.errors), ts)
            elif msg.get_type() == "TUNNEL" and msg.payload_type == TUNNEL_PAYLOAD_RESUME:
                # the gyro biases the live session took over from the process before it
                try:
                    session.pipeline.resume(ResumeState.from_bytes(tunnel_payload(msg)))
                except ValueError as e:
                    log.warning("%s: the recorded resume state is unreadable (%s): replayed without it", path, e)
            elif not _own(msg, session):
                self.stats.inputs += 1
                self._emit(session.on_message(msg, None), ts)
            if self.progress is not None and n % 2048 == 0:
                self.progress.update(n)
        self._emit(session.finish(), ts if n else 0)
        self.stats.decode_errors = dec.counters.errors
        self.stats.reader_bad = reader.counters.bad

    # -- a raw capture --------------------------------------------------------------------------------
    def capture(self, path: Path) -> None:
        self.stats.kind = "capture"
        session = self.session = Session(self.cfg)
        dec = StreamDecoder()
        done = 0
        t_last = 0
        with open(path, "rb") as f:
            while True:
                chunk = f.read(CAPTURE_CHUNK)
                if not chunk:
                    break
                done += len(chunk)
                for ev in dec.feed(chunk):
                    self.stats.events += 1
                    if isinstance(ev, ImuSample):
                        self.stats.samples += 1
                    t_last = max(t_last, ev.t_us)
                    self._emit(session.on_event(ev, dec.counters.errors), ev.t_us)
                if self.progress is not None:
                    self.progress.update(done)
        self._emit(session.finish(), t_last)
        self.stats.decode_errors = dec.counters.errors

    # -- a third-party autopilot tlog -------------------------------------------------------------------
    def autopilot(self, path: Path) -> None:
        self.stats.kind = "autopilot"
        items = list(read_autopilot_tlog(path))
        imus = sorted({it.imu for _, it in items if isinstance(it, BodyImuSample)})
        n = max(imus) + 1 if imus else 1
        # the samples are already in the body frame: identity mountings, no lever arms
        cfg = dataclasses.replace(self.cfg, imu=tuple(ImuConfig(index=k) for k in range(max(n, 1))))
        cfg = autopilot_estimator(cfg)
        # autopilot telemetry carries IMU snapshots at a few Hz: accept their long sample periods
        session = self.session = Session(cfg, max_dt_s=AUTOPILOT_MAX_DT_S)
        seq = [0] * n
        for i, (ts, it) in enumerate(items):
            if not isinstance(it, BodyImuSample):
                continue
            s = _imu_sample(it, seq[it.imu])
            seq[it.imu] = (seq[it.imu] + 1) & 0xFFFF
            self.stats.events += 1
            self.stats.samples += 1
            self._emit(session.on_event(s), ts)
            if self.progress is not None and i % 512 == 0:
                self.progress.update(i)
        self._emit(session.finish(), items[-1][0] if items else 0)

    def run(self, path: Path) -> ReplayStats:
        kind = detect(path)
        getattr(self, {"vimu": "our_tlog", "capture": "capture", "autopilot": "autopilot"}[kind])(path)
        if self.session is not None:
            self.stats.epochs = self.session.epochs
        return self.stats


def autopilot_estimator(cfg: Config) -> Config:
    """``cfg`` with the estimator settings for autopilot telemetry (``[replay] autopilot_tau_acc_s``).

    An autopilot's RAW_IMU / SCALED_IMU messages are snapshots of the rate at a few Hz, not its mean over
    the period, so integrating them loses the motion in between; the inclination reference must correct
    faster than on the board's 100 Hz stream. Measured on dronekit_flight.tlog (2.9 Hz, tilt against the
    autopilot's EKF where |a| is within 5 % of g, p90 |roll| / |pitch|): tau_acc_s 1 s 2.4° / 2.3°,
    3 s 2.4° / 2.2°, 5 s 2.9° / 2.5°, 10 s 5.9° / 3.4°, 20 s 10.1° / 8.2°. That error is the sampling's,
    the same for every IMU of the autopilot, so the virtual IMU's τ_acc is not scaled with their number
    (``[estimator] tau_acc_scaling``) either."""
    tau = cfg.replay.autopilot_tau_acc_s
    params = cfg.estimator.params
    if tau <= 0.0 or not hasattr(params, "tau_acc_s"):
        return cfg
    if params.tau_acc_s != tau:
        log.info("autopilot tlog: estimator tau_acc_s %g s instead of %g s ([replay] autopilot_tau_acc_s)",
                 tau, params.tau_acc_s)
    return dataclasses.replace(cfg, estimator=dataclasses.replace(
        cfg.estimator, params=dataclasses.replace(params, tau_acc_s=tau), tau_acc_scaling=False))


def _imu_sample(b: BodyImuSample, seq: int) -> ImuSample:
    """A body-frame autopilot sample as an :class:`ImuSample` (identity mounting downstream).

    Register counts are those the BNO055 would have sent for the same values (m/s² ×100, µT ×16,
    °/s ×16), so a recording of the replay is still lossless to that resolution.
    """
    mag = b.mag_ut if b.mag_ut is not None else (0.0, 0.0, 0.0)
    flags = SampleFlags.MAG_NEW if b.mag_ut is not None else 0
    clip = lambda v: max(-32768, min(32767, int(round(v))))  # noqa: E731
    raw = RawCounts(tuple(clip(a * 100.0) for a in b.acc_mps2), tuple(clip(m * 16.0) for m in mag),
                    tuple(clip(g * 916.7324722093172) for g in b.gyr_rads), 0, 0xFF, 0, int(flags))
    return ImuSample(imu=b.imu, seq=seq, t_us=b.t_us, acc_mps2=b.acc_mps2, gyr_rads=b.gyr_rads, mag_ut=mag,
                     temp_c=float("nan"), calib_stat=0xFF, sys_status=5, sys_err=0, flags=int(flags),
                     raw=raw)  # type: ignore[arg-type]


def replay(input_path: str | os.PathLike[str], out_path: str | os.PathLike[str], cfg: Config | None = None,
           progress: bool = False) -> ReplayStats:
    """Replay ``input_path`` into ``out_path`` (a tlog); returns the statistics."""
    cfg = cfg or load_config(None)
    cfg = dataclasses.replace(cfg, tlog=dataclasses.replace(cfg.tlog, path=""))
    path = Path(input_path)
    size = path.stat().st_size
    bar = _Progress(size // 40 if detect(path) != "capture" else size, progress)
    tmp = Path(str(out_path) + ".part")
    # timestamps come from the input; no wall-clock flushing needed beyond the writer's own
    with TlogWriter(tmp, flush_interval_s=1e9, fsync_interval_s=None, clock_us=lambda: 0) as w:
        stats = Replayer(cfg, w, bar).run(path)
    os.replace(tmp, out_path)            # never a truncated OUT.tlog: it appears whole or not at all
    bar.close()
    return stats


def main_replay(args: Any) -> int:
    try:
        cfg = load_config(args.config) if args.config else None
        stats = replay(args.input, args.out, cfg, progress=not args.no_progress)
    except (ConfigError, ValueError, OSError) as e:
        print(f"vimu-mav replay: {e}", file=sys.stderr)
        return 2
    print(f"{args.input}: {stats.kind}, {stats.samples} samples, {stats.epochs} epochs, "
          f"{stats.outputs} messages out, {stats.inputs} inputs re-injected, "
          f"{stats.decode_errors} link errors -> {args.out}")
    return 0
