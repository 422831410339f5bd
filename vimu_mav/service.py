"""The live service: ``vimu-mav run``. The I/O shell around :class:`~vimu_mav.session.Session`.

One thread, one loop: read the board source → record the raw events in the tlog → the session (pure core
+ MAVLink component) → the router (endpoints and the tlog sink); incoming MAVLink → the session → replies.

Batching (a board with a descriptor, i.e. a tty): outputs are scheduled on sample time, so between two
due outputs nothing leaves the service and the board's frames can wait in the kernel. After each pass the
loop predicts when the frame closing the next epoch with an output can arrive: that epoch is a whole
number of epoch periods after the last one (:meth:`MavComponent.next_due_us`, rounded so that jitter only
makes it early), its closing sample lies a learnt offset after the epoch time, and board time maps to
host time on the line of the latest sample's clock-mapped time (the clock model's lower envelope of the
receive times: the frame cannot arrive earlier, and usually arrives just after). The loop sleeps in
select on the MAVLink endpoints only (a GCS command still wakes it at once), at most ``[service]
max_sleep_s``, until a learnt margin AFTER that arrival less the time to process the epochs that will be
waiting before it; then it reads everything buffered, processes it, and reads again without waiting
(after a ``sched_yield``: a tty's input reaches the line discipline from a kernel worker) until the due
epoch is complete. One wake-up per due epoch, when the frame came in time; when it did not (late, or the
predicted epoch was not the due one) the loop waits on the board and reads the frame as it arrives. The
due epochs at least ``PROBE_INTERVAL_US`` apart are probes: the loop wakes BEFORE their frames and waits
on the board, so that some frames are read as they arrive: they keep the clock model's envelope on the
true arrivals (after a sleep past the arrival every read is late: with no prompt read the envelope, the
prediction and the wake-ups would climb together). The margin is learnt from the sleeps past the
arrival, so that about ``ARRIVAL_LATE_SHARE`` of them find the due epoch incomplete. Sources without a
descriptor (simulator, capture files, CAN, pyserial URLs) and a port that is down (reopen with backoff)
use the plain loop: a read with a short timeout, then a non-blocking poll of the endpoints.

systemd: READY once the links are set up, STATUS lines, and the watchdog petted by the loop itself, so that
a stalled pipeline is restarted by systemd while a missing board is only retried by its source (never a
restart loop). SIGTERM / SIGINT stop the loop; the tlog is closed and the parameters saved on the way out.
The estimators' gyro biases are saved every ``[service] resume_period_s`` and on the way out, and taken over
at the start when the board's boot is the one they were learned under (resume.py): a process restarted in
flight then starts with them.
"""
from __future__ import annotations

import gc
import logging
import math
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import sdnotify
from .config import Config, ConfigError, apply_overrides, load_config
from .endpoints import Router, Signing, load_signing_key, open_endpoint
from .fsutil import write_atomic
from .params import ParamRegistry
from .resume import ResumeState
from .samples import ImuSample
from .session import Session, param_specs
from .sources import Source, SourceError, open_source
from .tlog import TUNNEL_PAYLOAD_RESUME, TlogWriter, tunnel_message

log = logging.getLogger(__name__)

#: plain loop: how long it waits for the board per iteration (bounds the MAVLink receive latency)
READ_TIMEOUT_S = 0.005
#: batched loop (module docstring) on a board with a descriptor; False: the plain loop everywhere
#: (``[service] batch = false`` does the same from the configuration)
BATCH = True
# The longest sleep of the batched loop is ``[service] max_sleep_s`` (20 ms): housekeeping, the watchdog
# and host-timed heartbeats keep their timing, and the kernel never holds much: 20 ms is 1.8 kB at 921600
# baud (the line's maximum; 2 × 400 raw frames of 34 bytes are 0.55 kB in 20 ms), under half of the 4 KiB
# n_tty buffer behind a tty.
#: the batched loop wakes this long after the predicted arrival of the frame that closes the next epoch
#: with an output (the prediction is the clock model's lower envelope: the frame is usually there by
#: then), so that one wake-up reads that frame with the ones before it: it covers the arrival jitter
#: above the envelope. The value at start (bench/latency.py prints the learnt one and the share of due
#: epochs read on time)
ARRIVAL_MARGIN_S = 0.0003
#: ... then learnt from the sleeps past the arrival: each that found the due epoch incomplete ("late")
#: raises the margin by ``ARRIVAL_STEP_S`` × (1 − ``ARRIVAL_LATE_SHARE``), each that found it complete
#: lowers it by ``ARRIVAL_STEP_S`` × ``ARRIVAL_LATE_SHARE``: about that share of them is late (each costs
#: one more wake-up, on the board, and no latency), within [``MIN_ARRIVAL_MARGIN_S``,
#: ``MAX_ARRIVAL_MARGIN_S``] (the upper bound keeps the latency it adds well inside the 2 ms budget)
ARRIVAL_LATE_SHARE = 0.1
ARRIVAL_STEP_S = 0.00002
MIN_ARRIVAL_MARGIN_S = 0.0
MAX_ARRIVAL_MARGIN_S = 0.0006
#: probes and epochs off the grid: the loop stops sleeping this long before the predicted arrival and
#: then waits on the board (covers its own wake-up delay and the jitter of the I²C bursts)
COAST_MARGIN_S = 0.0005
#: a probe's sleep shorter than this is not worth a wake-up of its own (about one frame interval at
#: 2 × 400 Hz): it waits on the board instead
MIN_COAST_S = 0.0008
#: a sleep until after the arrival shorter than this is not taken (select's timer slack is 50 µs): the
#: frame is about to arrive, waiting on the board reads it as it does
MIN_ARRIVAL_WAIT_S = 0.0002
#: a due epoch at least this long (board time) after the last probe is a probe: the loop wakes before its
#: frames and reads them as they arrive. After a sleep past the arrival every frame is read late, and the
#: clock model's lower envelope (the prediction) would climb with those receive times and the wake-ups
#: with it; the probes' prompt reads keep it on the true arrivals (at least one per 0.25 s clock bin)
PROBE_INTERVAL_US = 200_000
#: after a wake-up's batch, at most this many reads without waiting for what arrived while it was processed
MAX_REREADS = 8
#: an epoch's measured processing time counts at most this much (a long preemption is not the norm)
MAX_EPOCH_COST_S = 0.002
#: the predicted epoch may fall this share of an epoch period before the due time (rounds down, never past it)
EPOCH_TOLERANCE = 0.3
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
    coasts: int = 0              # batched loop: sleeps on the endpoints only (the board's frames wait)
    board_waits: int = 0         # batched loop: waits on the board (and the endpoints)
    rereads: int = 0             # batched loop: reads without waiting after a batch that found frames
    probes: int = 0              # batched loop: due epochs whose frames were waited for (clock envelope)
    on_time: int = 0             # sleeps past the predicted arrival after which the due epoch was complete
    late: int = 0                # ... after which its closing frame had not come: the loop waited on the board
    not_due: int = 0             # ... after which the predicted epoch was complete but the next one was due


def save_resume(path: Path, state: ResumeState) -> None:
    """Write the resume state (resume.py) to ``path`` atomically (:func:`vimu_mav.fsutil.write_atomic`)."""
    write_atomic(path, state.to_bytes())


def load_resume(path: Path, max_age_s: float, now_s: float | None = None) -> ResumeState | None:
    """The resume state saved at ``path`` if it is there, readable and written within ``max_age_s`` (wall
    clock, the file's modification time); else None, with a warning when the file is there but unusable."""
    try:
        data = path.read_bytes()
        age_s = (time.time() if now_s is None else now_s) - path.stat().st_mtime
    except FileNotFoundError:
        return None
    except OSError as e:
        log.warning("resume file %s: %s: not resumed", path, e)
        return None
    if age_s > max_age_s:
        log.info("resume file %s is %.0f s old (resume_max_age_s %.0f): not resumed", path, age_s, max_age_s)
        return None
    try:
        return ResumeState.from_bytes(data)
    except ValueError as e:
        log.warning("resume file %s: %s: not resumed (it is rewritten while the service runs)", path, e)
        return None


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
        # the gyro biases of the process before, if it ran on this board boot (resume.py)
        self._resume_path = cfg.state_path(cfg.service.resume_file) if cfg.service.resume_file else None
        self._last_resume_mono = time.monotonic()
        if self._resume_path is not None:
            state = load_resume(self._resume_path, cfg.service.resume_max_age_s)
            if state is not None:
                log.info("resume file %s: gyro biases of board boot %d (taken over if the board's is the same)",
                         self._resume_path, state.boot_id)
                self.session.pipeline.resume(state)
                if self.tlog is not None:            # a replay starts from them too
                    self._record_resume(state)
        self.source: Source | None = None
        self._last_sample_mono = time.monotonic()
        self._last_status_mono = 0.0
        self._last_pet_mono = 0.0
        self._start_mono = time.monotonic()
        self._host_ticks = False
        self.batch = BATCH and cfg.service.batch
        self.max_sleep_s = cfg.service.max_sleep_s
        self.coast_margin_s = COAST_MARGIN_S
        self.arrival_margin_s = ARRIVAL_MARGIN_S
        # batching state, all from the samples processed: the last epoch's board time, the latest sample's
        # (board µs, clock-mapped host monotonic s), the smoothed epoch period and closing-sample offset
        self._epoch_t_us: int | None = None
        self._sample_ref: tuple[int, float] | None = None
        self._epoch_period_us = 0.0     # board time between epochs (0: not known yet)
        self._close_off_us = 0.0        # board time from an epoch to the sample that closes it
        self._epoch_regular = False     # the last epoch came one period after the one before
        self._period_rejects = 0
        self._epoch_cost_s = 0.0        # smoothed wall time to process one epoch (the batch's lead)
        # the due time the loop is sleeping towards, whether it is a probe, the board time of the last
        # probe, and the host time a sleep past the arrival ends (None: the sleep ends before it)
        self._due_us: int | None = None
        self._probe = False
        self._probe_us: int | None = None
        self._after_s: float | None = None
        self._target_us: float | None = None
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

    def _record_resume(self, state: ResumeState) -> None:
        """The resume state, as a TUNNEL after the parameters at the head of the tlog (replay.py)."""
        from pymavlink.dialects.v20 import ardupilotmega as mav2
        assert self.tlog is not None
        comp = self.session.component
        packer = mav2.MAVLink(None, comp.sysid, comp.compid)
        self.tlog.write(tunnel_message(TUNNEL_PAYLOAD_RESUME, state.to_bytes()).pack(packer))

    def _save_resume(self) -> None:
        """Save what a process restarted on this board boot would take over (nothing before it is known)."""
        if self._resume_path is None:
            return
        state = self.session.pipeline.resume_state()
        if state is None:
            return
        try:
            save_resume(self._resume_path, state)
        except OSError as e:
            log.warning("cannot save the resume file %s: %s", self._resume_path, e)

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
            # the start-up objects (modules, the MAVLink dialect's classes, the session) leave the cyclic
            # collector's view: its full collections then scan only what the run creates (~1 ms instead
            # of ~10 ms, a pause that would land on one epoch's latency)
            gc.collect()
            gc.freeze()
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
        """One pass; returns the number of samples processed (see the module docstring)."""
        assert self.source is not None
        self.stats.iterations += 1
        fd = self.source.fileno() if self.batch else None
        if fd is None:
            # the plain loop: the board (short timeout), then the endpoints without waiting
            n = self._process(self._read_source(READ_TIMEOUT_S))
            self._poll(0.0)
            return n
        wait_s = self._coast_s()
        after_s = self._after_s
        if wait_s > 0.0:
            # nothing is due before then: sleep on the endpoints only, then take what the board buffered
            self.stats.coasts += 1
            self._poll(min(wait_s, self.max_sleep_s))
        else:
            # the next frame may close a due epoch: wait for it (or a GCS message), read it at once
            after_s = None
            self.stats.board_waits += 1
            self._poll(self.max_sleep_s, (fd,))
        epoch_us = self._epoch_t_us
        n = self._process(self._read_source(0.0))
        due = self._due_us
        if due is None:
            return n
        comp = self.session.component
        # the frames that arrived while the batch was processed (the due epoch's closing frame, when the
        # wake-up was timed for it): read without waiting, until the due epoch is complete or none came
        m = n
        for _ in range(MAX_REREADS):
            if not m or comp.next_due_us() != due:
                break
            # a tty's input reaches the line discipline from a kernel worker (the flip buffer push), which
            # on a busy CPU waits until this loop lets it run: give it the CPU before looking
            os.sched_yield()
            m = self._process(self._read_source(0.0))
            if m:
                n += m
                self.stats.rereads += 1
        target_us = self._target_us
        if target_us is None or self._epoch_t_us == epoch_us:
            if after_s is not None and time.monotonic() >= after_s:
                self._late()             # a sleep past the predicted arrival, and no frame had come
            return n
        reached = self._epoch_t_us is not None and self._epoch_t_us > target_us - 0.5 * self._epoch_period_us
        if after_s is not None and time.monotonic() >= after_s:
            # a sleep past the predicted arrival that ran its course: was the due epoch complete?
            if comp.next_due_us() != due:
                self.stats.on_time += 1
                self._arrival_outcome(False)
            elif reached:
                self.stats.not_due += 1  # the predicted epoch came but the next one is due (jitter)
            else:
                self._late()
        return n

    def _late(self) -> None:
        self.stats.late += 1
        self._arrival_outcome(True)

    def _arrival_outcome(self, late: bool) -> None:
        """The margin past the predicted arrival, stepped towards ``ARRIVAL_LATE_SHARE`` late sleeps."""
        m = self.arrival_margin_s + (ARRIVAL_STEP_S * (1.0 - ARRIVAL_LATE_SHARE) if late
                                     else -ARRIVAL_STEP_S * ARRIVAL_LATE_SHARE)
        self.arrival_margin_s = min(max(m, MIN_ARRIVAL_MARGIN_S), MAX_ARRIVAL_MARGIN_S)

    def _coast_s(self) -> float:
        """Host seconds the loop may sleep on the endpoints before it reads the board; 0 when it should
        wait on the board (the frame closing a due epoch may come any time, or nothing is known yet).

        The due epoch is the first at or after the component's next due time: a whole number of epoch
        periods after the last epoch, rounded so that jitter only makes the prediction early. Its closing
        sample's board time maps to host time on the line of the latest sample (board time ≈ host time
        over a few ms); the mapped time is the clock model's lower envelope of the receive times, so the
        frame cannot arrive before it and usually arrives just after. The loop wakes ``arrival_margin_s``
        after that arrival, less the time to process the epochs that will be waiting before it, so that
        one wake-up reads and processes them and then the due epoch (a probe, or an epoch off the grid:
        ``coast_margin_s`` before it, then it waits on the board). Sets ``_after_s`` (the end of a sleep
        past the arrival, else None) and ``_target_us`` (the predicted due epoch's board time, None off the
        grid)."""
        self._after_s = None
        self._target_us = None
        t_epoch_us, ref = self._epoch_t_us, self._sample_ref
        if t_epoch_us is None or ref is None:
            return 0.0
        due_us = self.session.component.next_due_us()
        if due_us is None:
            self._due_us = None
            return self.max_sleep_s              # no output scheduled: housekeeping only
        if due_us != self._due_us:
            self._due_us = due_us
            self._probe = self._probe_us is None or due_us - self._probe_us >= PROBE_INTERVAL_US
            if self._probe:
                self._probe_us = due_us
                self.stats.probes += 1
        ahead_us = float(due_us - t_epoch_us)
        period = self._epoch_period_us
        t_s_us, host_s = ref
        if not (period > 0.0 and self._epoch_regular):
            # after an irregular epoch (split by a long I²C clock stretch, closed by a timeout) the grid is
            # not trusted: the due time itself is the earliest the due epoch can be; wait on the board for it
            if ahead_us <= period:
                return 0.0
            wait_s = host_s + (due_us - t_s_us) * 1e-6 - self.coast_margin_s - time.monotonic()
            return wait_s if wait_s > MIN_COAST_S else 0.0
        k = max(1, math.ceil(ahead_us / period - EPOCH_TOLERANCE))
        self._target_us = t_epoch_us + k * period
        arrival_s = host_s + (self._target_us + self._close_off_us - t_s_us) * 1e-6
        # the k - 1 epochs before it will be waiting when we wake: they are processed first
        lead_s = (k - 1) * self._epoch_cost_s
        now = time.monotonic()
        if self._probe:
            if k == 1:
                return 0.0      # the next epoch: waiting on the board reads its frames as they arrive
            wait_s = arrival_s - self.coast_margin_s - lead_s - now
            return wait_s if wait_s > MIN_COAST_S else 0.0
        wait_s = arrival_s + self.arrival_margin_s - lead_s - now
        if wait_s <= MIN_ARRIVAL_WAIT_S:
            return 0.0
        self._after_s = now + wait_s
        return wait_s

    def _read_source(self, timeout_s: float) -> list:
        assert self.source is not None
        try:
            return self.source.read(timeout_s)
        except OSError as e:        # a backend that gave up: log once per failure, keep the loop alive
            self.stats.source_errors += 1
            log.warning("source read failed: %s", e)
            time.sleep(0.2)
            return []

    def _process(self, events: list) -> int:
        """Board events → session → router; returns the number of samples."""
        if not events:
            return 0
        t_start = time.perf_counter()
        st = self.stats
        session = self.session
        epochs0 = session.epochs
        errors = self.source.counters.errors if self.source is not None else None
        tlog = self.tlog if self.cfg.tlog.record_raw else None
        samples = 0
        for ev in events:
            if tlog is not None:
                tlog.write_board_event(ev)
            n_epochs = session.epochs
            out = session.on_event(ev, errors)
            if out:
                st.sent += self.router.send(out)
            if isinstance(ev, ImuSample):
                samples += 1
                if ev.t_host_s is not None:
                    self._sample_ref = (ev.t_us, ev.t_host_s)
                if session.epochs != n_epochs and session.last_epoch is not None:
                    self._epoch_closed(session.last_epoch.t_us, ev.t_us)
        st.events += len(events)
        st.samples += samples
        if samples:
            self._last_sample_mono = time.monotonic()
        n = session.epochs - epochs0
        if n:
            # wall time per epoch of this batch (preemption included: it makes the loop wake earlier)
            cost = min((time.perf_counter() - t_start) / n, MAX_EPOCH_COST_S)
            # weighted by the epochs: the lead is for batches, where the per-epoch cost is lower than
            # for the single epochs read as their frames arrive
            self._epoch_cost_s += (cost - self._epoch_cost_s) * min(0.5, n / 32.0)
        return samples

    def _epoch_closed(self, t_us: int, t_sample_us: int) -> None:
        """An epoch at board time ``t_us`` closed with the sample stamped ``t_sample_us``: learn the epoch
        period and the closing offset from the regular epochs (a gap, a split epoch or one closed by a
        timeout does not count)."""
        prev = self._epoch_t_us
        self._epoch_t_us = t_us
        self._epoch_regular = False
        if prev is None:
            return
        dt = float(t_us - prev)
        p = self._epoch_period_us
        if p <= 0.0:
            if 0.0 < dt <= 100_000.0:
                self._epoch_period_us = dt
            return
        if abs(dt - p) < 0.1 * p:
            self._epoch_regular = True
            self._epoch_period_us = p + (dt - p) / 16.0
            self._period_rejects = 0
            off = float(t_sample_us - t_us)
            if 0.0 <= off < 0.5 * p:
                self._close_off_us += (off - self._close_off_us) / 8.0
        else:
            self._period_rejects += 1
            if self._period_rejects >= 8 and 0.0 < dt <= 100_000.0:
                self._epoch_period_us = dt                       # the board's rate changed: start again
                self._period_rejects = 0

    def _poll(self, timeout_s: float, wake_fds: tuple[int, ...] = ()) -> None:
        """Incoming MAVLink (waiting up to ``timeout_s``, or until a ``wake_fds`` is readable) → replies."""
        st = self.stats
        for msg, ep in self.router.poll(timeout_s, wake_fds):
            st.received += 1
            replies = self.session.on_message(msg, ep)
            if replies:
                st.sent += self.router.reply(replies, ep)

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
        if now - self._last_resume_mono >= self.cfg.service.resume_period_s:
            self._last_resume_mono = now
            self._save_resume()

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
        st = self.stats
        clock = self.source.clock if self.source is not None else None
        log.info("clock: board -> host skew %.1f ppm, %d restarts", clock.skew_ppm if clock else 0.0,
                 clock.resets if clock else 0)
        log.info("loop: %d passes (%d sleeps on the endpoints, %d waits on the board, %d re-reads; %d probes, "
                 "%d due epochs on time, %d late, %d not due; margin %.0f µs), %d samples, %d epochs",
                 st.iterations, st.coasts, st.board_waits, st.rereads, st.probes, st.on_time, st.late,
                 st.not_due, self.arrival_margin_s * 1e6, st.samples, self.session.epochs)
        try:
            out = self.session.finish()
            if out:
                self.router.send(out)
        except Exception:       # never lose the tlog or the parameters to a late error
            log.exception("finishing the session failed")
        try:
            self._save_resume()
        except Exception:       # (as above)
            log.exception("saving the resume file failed")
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
