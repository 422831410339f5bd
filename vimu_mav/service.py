"""The live service: ``vimu-mav run``. The I/O shell around :class:`~vimu_mav.session.Session`.

One thread, one loop: read the board source (short timeout) → record the raw events in the tlog → the
session (pure core + MAVLink component) → the router (endpoints and the tlog sink); then poll the
endpoints for incoming MAVLink → the session → replies.

systemd: READY once the links are set up, STATUS lines, and the watchdog petted by the loop itself, so that
a stalled pipeline is restarted by systemd while a missing board is only retried by its source (never a
restart loop). SIGTERM / SIGINT stop the loop; the tlog is closed and the parameters saved on the way out.
"""
from __future__ import annotations

import logging
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import sdnotify
from .config import Config, ConfigError, apply_overrides, load_config
from .endpoints import Router, Signing, load_signing_key, open_endpoint
from .params import ParamRegistry
from .samples import ImuSample
from .session import Session, param_specs
from .sources import Source, SourceError, open_source
from .tlog import TlogWriter

log = logging.getLogger(__name__)

#: how long the loop waits for the board per iteration (bounds the MAVLink receive latency)
READ_TIMEOUT_S = 0.005
#: with no sample for this long, HEARTBEAT/SYS_STATUS continue from the loop (reported unhealthy)
SILENT_TICK_S = 0.5


@dataclass
class LoopStats:
    iterations: int = 0
    events: int = 0
    samples: int = 0
    sent: int = 0
    received: int = 0
    source_errors: int = 0


def tlog_path(cfg: Config) -> Path | None:
    """The tlog file to write: ``[tlog].path`` as a file, or a timestamped file in it as a directory."""
    p = cfg.tlog.path
    if not p:
        return None
    path = cfg.state_path(p)
    if path.suffix == ".tlog":
        return path
    return path / time.strftime("vimu-%Y%m%d-%H%M%S.tlog", time.gmtime())


class Service:
    """The live loop. Construct, then :meth:`run`; :meth:`stop` (or a signal) ends it cleanly."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.stats = LoopStats()
        self._stop = False
        self.notifier = sdnotify.notifier()
        param_file = cfg.state_path(cfg.service.param_file)
        param_file.parent.mkdir(parents=True, exist_ok=True)
        self.params = ParamRegistry(param_specs(cfg), path=param_file)
        self.session = Session(cfg, self.params)
        signing = None
        if cfg.mavlink.signing_key:
            signing = Signing(load_signing_key(cfg.mavlink.signing_key))
        self.router = Router()
        for url in cfg.mavlink.endpoints:
            try:
                self.router.add(open_endpoint(url, signing=signing))
            except (OSError, ValueError) as e:
                raise ConfigError(cfg.file, "mavlink.endpoints", f"cannot open {url!r}: {e}") from e
        self.tlog: TlogWriter | None = None
        path = tlog_path(cfg)
        if path is not None:
            rot_b = int(cfg.tlog.rotate_mb * 1e6) or None
            self.tlog = TlogWriter(path, rotate_bytes=rot_b, rotate_s=cfg.tlog.rotate_s or None)
            self.router.add_sink(lambda data, _src: self.tlog.write(data))  # type: ignore[union-attr]
            self._record_parameters()
        self.source: Source | None = None
        self._last_sample_mono = time.monotonic()
        self._last_status_mono = 0.0
        self._last_pet_mono = 0.0
        self._start_mono = time.monotonic()
        self._host_ticks = False
        wd = self.notifier.watchdog_interval_s()
        # sd_watchdog_enabled(3): pet at least twice per interval; a quarter leaves margin for a slow loop
        self._pet_interval_s = min(wd / 4.0, 1.0) if wd else 1.0

    def _record_parameters(self) -> None:
        """The parameter values in force, as PARAM_VALUE at the head of the tlog (never sent on a link):
        a replay starts from them, so a session run with persisted changes replays exactly."""
        from pymavlink.dialects.v20 import ardupilotmega as mav2
        assert self.tlog is not None
        comp = self.session.component
        packer = mav2.MAVLink(None, comp.sysid, comp.compid)
        for name in self.params.names():
            self.tlog.write(self.params.param_value(name).pack(packer))

    # -- lifecycle --------------------------------------------------------------------------------------
    def stop(self, *_: Any) -> None:
        if not self._stop:
            log.info("stopping")
        self._stop = True

    def _open_source(self) -> Source:
        s = self.cfg.source
        url = s.url
        opts: dict[str, Any] = {}
        if not url.startswith(("sim://", "can://", "file:")) and not url.endswith(".bin"):
            opts = {"baudrate": s.baud, "backoff_s": s.reopen_backoff_s, "backoff_max_s": s.reopen_backoff_max_s,
                    "wait": True}
        return open_source(url, **opts)

    def run(self, duration_s: float = 0.0) -> int:
        """Run until stopped (or for ``duration_s`` > 0 seconds); returns the process exit code."""
        prev = {sig: signal.signal(sig, self.stop) for sig in (signal.SIGTERM, signal.SIGINT)}
        t_end = time.monotonic() + duration_s if duration_s > 0 else None
        try:
            self.source = self._open_source()
            log.info("source %s; endpoints %s; tlog %s", self.cfg.source.url,
                     ", ".join(self.cfg.mavlink.endpoints) or "none",
                     self.tlog.path if self.tlog else "off")
            # READY once the links are set up: a board that is missing or unplugged is retried by the source
            # and reported, never turned into a start timeout and a restart loop
            self.notifier.ready(f"waiting for the board on {self.cfg.source.url}")
            first = True
            while not self._stop:
                if t_end is not None and time.monotonic() >= t_end:
                    break
                n = self._iteration()
                if n and first:
                    first = False
                    self.notifier.status(f"running: {self.cfg.source.url}")
                    log.info("first sample received: running")
                if self.source.eof:
                    log.info("source ended")
                    break
                self._housekeeping()
        except (SourceError, ValueError) as e:
            log.error("source %s: %s", self.cfg.source.url, e)
            return 1
        finally:
            self._shutdown()
            for sig, h in prev.items():
                signal.signal(sig, h)
        return 0

    def _iteration(self) -> int:
        """One pass: board events → session → router; incoming MAVLink → session → router."""
        assert self.source is not None
        st = self.stats
        st.iterations += 1
        try:
            events = self.source.read(READ_TIMEOUT_S)
        except OSError as e:        # a backend that gave up: log once per failure, keep the loop alive
            st.source_errors += 1
            log.warning("source read failed: %s", e)
            time.sleep(0.2)
            events = []
        samples = 0
        if events:
            errors = self.source.counters.errors
            tlog = self.tlog if self.cfg.tlog.record_raw else None
            for ev in events:
                if tlog is not None:
                    tlog.write_board_event(ev)
                out = self.session.on_event(ev, errors)
                if out:
                    st.sent += self.router.send(out)
                if isinstance(ev, ImuSample):
                    samples += 1
            st.events += len(events)
            st.samples += samples
            if samples:
                self._last_sample_mono = time.monotonic()
        for msg, ep in self.router.poll(0.0):
            st.received += 1
            replies = self.session.on_message(msg, ep)
            if replies:
                st.sent += self.router.reply(replies, ep)
        return samples

    def _housekeeping(self) -> None:
        now = time.monotonic()
        if self.session.last_epoch is None:
            if now - self._start_mono > SILENT_TICK_S:
                # no board yet: HEARTBEAT / SYS_STATUS (sensors unhealthy) on host time since start, so a
                # GCS sees the component and why it has no attitude
                out = self.session.on_tick(int((now - self._start_mono) * 1e6))
                self._host_ticks = True
                if out:
                    self.stats.sent += self.router.send(out)
        elif self._host_ticks:
            # the board's time takes over: restart the schedules that ran on host time
            sched = self.session.component.sched
            for name in ("HEARTBEAT", "SYS_STATUS"):
                sched.set_interval(name, sched.interval_us(name))
            self._host_ticks = False
        elif now - self._last_sample_mono > SILENT_TICK_S:
            # board silent: continue HEARTBEAT on an extrapolated board time so the GCS sees us unhealthy
            t = self.session.last_epoch.t_us + int((now - self._last_sample_mono) * 1e6)
            out = self.session.on_tick(t)
            if out:
                self.stats.sent += self.router.send(out)
        if self.cfg.service.watchdog and now - self._last_pet_mono >= self._pet_interval_s:
            # petted from the loop itself: a loop that hangs (a stalled pipeline, a blocked write) stops
            # petting and systemd restarts the service; a silent board only makes the source reconnect
            self._last_pet_mono = now
            self.notifier.watchdog()
        if now - self._last_status_mono >= self.cfg.service.status_interval_s:
            self._last_status_mono = now
            self._status_line()

    def _status_line(self) -> None:
        st = self.stats
        c = self.source.counters if self.source is not None else None
        health = ""
        e = self.session.last_epoch
        if e is not None:
            health = " ".join(f"IMU{h.imu}:{h.state.name}/{h.weight:.2f}" for h in e.virtual.health)
        text = (f"samples {st.samples}, epochs {self.session.epochs}, link errors "
                f"{c.errors if c else 0}, sent {st.sent}, received {st.received}; {health}")
        self.notifier.status(text)
        log.info("%s", text)

    def _shutdown(self) -> None:
        self.notifier.stopping()
        try:
            out = self.session.finish()
            if out:
                self.router.send(out)
        except Exception:       # never lose the tlog or the parameters to a late error
            log.exception("finishing the session failed")
        if self.tlog is not None:
            self.tlog.close()
            log.info("tlog closed: %s (%d packets)", self.tlog.path, self.tlog.packets)
        try:
            self.params.save()
        except OSError as e:
            log.error("cannot save parameters to %s: %s", self.params.path, e)
        if self.source is not None:
            self.source.close()
        self.router.close()


def main_run(args: Any) -> int:
    """``vimu-mav run [--config FILE] [--source URL] [--endpoint URL ...] [--tlog PATH]``."""
    try:
        cfg = load_config(args.config)
        cfg = apply_overrides(cfg, source=args.source, endpoints=args.endpoint, tlog=args.tlog)
        svc = Service(cfg)
    except (ConfigError, ValueError, OSError) as e:
        log.error("%s", e)
        print(f"vimu-mav: {e}")
        return 2
    return svc.run(duration_s=getattr(args, "duration", 0.0) or 0.0)
