"""The pure core: decoded board events in, fused epochs out.

    ImuSample ─ calibration (sensor axes) ─┬─ VirtualImu (align → health → eqs. (9)–(10)) ─ estimator ─ nav ─→ Epoch
                                           └─ per-IMU estimators (output level, Figs. 6 and 8; optional)

:meth:`Pipeline.step` reads no clock and touches no socket: all time comes from the samples' board time
``t_us``. The live service and ``vimu-mav replay`` call the same object, so a replay of a recorded session
reproduces its outputs exactly.
"""
from __future__ import annotations

import dataclasses
import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Sequence

from .ahrs import make_estimator, quat_rotate
from .align import MountConfig
from .calib import ImuCalibration
from .fusion import FusionParams, VirtualImu
from .imustate import R_GYRO_IN_DOUBT
from .weighting import fuse_attitudes, fuse_vectors
from .nav import Navigator, NavParams
from .rotations import quat_conj, quat_from_matrix
from .resume import ResumeState, mounts_crc
from .samples import (AttitudeEstimate, BoardEvent, BoardStatus, BodyImuSample, Epoch, FaultReason, Health,
                      ImuSample, NavState, Quat, Vec3, VirtualImuSample)

log = logging.getLogger(__name__)

#: Sample periods outside [DT_MIN_S, PipelineConfig.max_dt_s] are a gap, not a long integration step.
DT_MIN_S = 1e-4


@dataclass(frozen=True)
class PipelineConfig:
    """Everything the core needs; built from the TOML config by the shell (service.py / replay.py).

    ``mounts``: one :class:`MountConfig` per IMU index 0..N-1; ``estimator`` / ``estimator_params``: the
    attitude filter (ahrs.make_estimator); ``per_imu_attitude``: also run one estimator per physical IMU
    on its body-frame samples (always on at output level); ``calibrations``: per-IMU sensor-frame
    corrections, by index.
    """

    mounts: tuple[MountConfig, ...] = (MountConfig(), MountConfig())
    estimator: str = "quaternion"
    estimator_params: Any = None
    fusion: FusionParams = field(default_factory=FusionParams)
    nav: NavParams = field(default_factory=NavParams)
    calibrations: dict[int, ImuCalibration] = field(default_factory=dict)
    per_imu_attitude: bool = False
    use_mag: bool = True
    max_dt_s: float = 0.1
    #: a silence of every IMU longer than this (s; at least ``max_dt_s``), or a board reset, leaves the
    #: attitude stale: the estimators restart from their next samples, in which the stale attitude counts
    #: as (restart_gap_s / silence)² s of samples, 1 s at most (its error grows with the turn over the
    #: silence; a board reset's silence is the host clock's between the samples either side, where the
    #: samples carry it, else unknown and the stale attitude counts nothing: the decoder carries board time
    #: on across a reset). Pipeline._restart_estimates; bench/link_gap.py
    restart_gap_s: float = 0.25
    #: a silence of every IMU longer than ``max_dt_s`` (no integration step across it) and up to this long
    #: (s; 0: none) is bridged: the attitude turns through it by the trapezoid of the virtual IMU's rates
    #: either side (GapBridge, QuatFilter.bridge, its error in att_var), and a restart after it starts from
    #: the bridged attitude. Beyond 0.5 s the trapezoid of real motion is no better than no bridge
    #: (bench/bridge.py on BROAD); bench/link_gap.py
    bridge_max_s: float = 0.5
    #: LaneRecovery after an exclusion (a switch to a healthy lane; the look-back length in s where it
    #: rebuilds instead); 0 disables it (and the per-IMU lanes it needs)
    lane_recovery_s: float = 3.0
    #: the lanes LaneRecovery needs update at about this rate (Hz) on the mean of their samples since the
    #: previous update (0: every sample); per-IMU attitudes asked for (output level, chip) run every sample
    lane_rate_hz: float = 50.0
    #: the estimator on the virtual IMU runs its inclination low-pass with τ_acc·√N_eff, N_eff = 1 / Σ w_k²
    #: of the health weights (the number of equal IMUs it averages); the lanes and one IMU alone keep τ_acc
    tau_acc_scaling: bool = True
    #: with it, N_eff counts only as far as the vehicle manoeuvres: 1 + (N_eff − 1)·A / (A + a0²), A the mean
    #: square over τ_acc of the horizontal linear acceleration (NED, 0.25 s means), a0 this (m/s²); 0: all of
    #: N_eff at all times (Pipeline._scale_tau)
    tau_acc_manoeuvre_mps2: float = 0.3
    #: with it, τ_acc rises (an IMU re-admitted) by at most this fraction per second (0: at once);
    #: it falls at once (Pipeline._scale_tau)
    tau_acc_rise_per_s: float = 0.005
    #: board IMU index (protocol ``src``) of each slot 0..N-1; empty: slot k is board IMU k
    board_index: tuple[int, ...] = ()

    @property
    def output_level(self) -> bool:
        return self.fusion.level == "output"


class _PeriodTracker:
    """The integration step between consecutive epochs (or one IMU's samples): the time that passed.

    Every step is the actual time between the two timestamps, so the steps add up to the elapsed time
    whatever the epochs are: a read late by more than half a period splits a round into three epochs
    (one IMU alone, a pair, the other alone) in two periods, and a smoothed period given to each of them
    turned the estimator by a period of rotation too far at once (0.3° in a 30 °/s yaw turn; simulator
    seed 14, hover: yaw RMSE 0.58° instead of 0.42°). The estimators keep their coefficients on their own
    smoothed period (ahrs.QuatFilter) or derive them per step (ahrs.PaperFilter), so I²C jitter in the
    steps does not change them every sample. (A chip's reading holds its own sample, so a read late by
    the bus weights that sample by the read interval; over 20 simulated flights one IMU alone is the same
    on average, 1.081° against 1.080° with the smoothed period, ±0.05° per board.)
    """

    __slots__ = ("_last", "_max")

    def __init__(self, max_dt_s: float) -> None:
        self._last: int | None = None
        self._max = max_dt_s

    @property
    def last_us(self) -> int | None:
        """The time of the last call (µs), None before it."""
        return self._last

    def silent_for(self, t_us: int) -> bool:
        """Whether a sample at ``t_us`` ends a silence longer than ``max_dt_s`` (before :meth:`step`)."""
        return self._last is not None and (t_us - self._last) * 1e-6 > self._max

    def silence_s(self, t_us: int) -> float:
        """Seconds from the previous call to ``t_us`` (0 before the first call)."""
        return 0.0 if self._last is None else (t_us - self._last) * 1e-6

    def step(self, t_us: int) -> float | None:
        """Seconds since the previous call, None for the first call and for a gap (a step outside
        [``DT_MIN_S``, ``max_dt_s``]: the caller skips the integration step)."""
        last, self._last = self._last, t_us
        if last is None:
            return None
        d = (t_us - last) * 1e-6
        return d if DT_MIN_S <= d <= self._max else None


#: exclusion reasons that leave an IMU's gyro in doubt (imustate.R_GYRO_IN_DOUBT): a fallback on such an
#: IMU (every IMU in use silent) integrated its gyro, and the virtual IMU's attitude is then no reference
#: for a lane back from a silence
GYRO_IN_DOUBT = FaultReason(R_GYRO_IN_DOUBT)
#: exclusion reasons whose samples reached the virtual IMU before the exclusion (a timeout, an I²C error
#: or a saturated reading never does: nothing for a look-back to undo; a switch happens for any reason)
CONTAMINATING = (FaultReason.STUCK | FaultReason.NOISE | FaultReason.DISAGREE_GYR | FaultReason.DISAGREE_ACC
                 | FaultReason.REFERENCE | FaultReason.UNRESOLVED | FaultReason.CHIP_ERROR)


class LaneRecovery:
    """Hand the output over to a healthy IMU's lane when an IMU is excluded, as an autopilot switches lanes.

    Every IMU also runs its own estimator on its own body-frame samples (a *lane*; the pipeline has them
    for output-level fusion). The fused estimator's state was built on all IMUs; until the evidence
    against one is conclusive (0.1–0.5 s for a bias step, seconds for a slow ramp) it also carries part of
    its error. On an acc/gyro exclusion, with ``k`` the healthy lane of largest weight:

    * **switch** (default, ``switch_after_s`` = 0): the fused estimator takes over the lane's whole state
      (``est.adopt(lane)`` where the estimator has it, else its attitude, q ← q_lane(t)), as ArduPilot's
      EKF3 and PX4's EKF2 selector switch to the lane of a healthy IMU. From then on the output is what
      that IMU alone gives, whatever the fused history was: on a board whose healthy IMU alone beats the
      fusion of both (seeds 3–5 of bench/faults.py) keeping that history cost up to 1.7 × its error.
      With two or more healthy IMUs left, the attitude is their lanes' attitudes fused
      (:func:`fusion.fuse_attitudes`, health weights) rather than one lane's: three IMUs, one stuck,
      2 × 100 Hz, largest fused / healthy-IMU RMSE ratio over 6 boards 1.36 with one lane, 1.19 with the fused lanes;
    * **look-back** (``switch_after_s`` > 0, for a fault that built up quickly: the excluded IMU agreed
      with the others until less than ``switch_after_s`` before, and its samples reached the virtual IMU):
      the fused attitude is rebuilt from its value ``lookback_s`` ago propagated by the lane's own rotation
      since then, q ← q_fused(t−L) ⊗ q_lane(t−L)* ⊗ q_lane(t), keeping the fused attitude from before the
      fault. Lower error on average over many boards, but not on every board; slowly built faults switch.

    Either way the lane's gyro bias estimate, less the relative offset the fusion removes from that IMU
    (its input to the virtual IMU), replaces the one the fault contaminated (``bias_handover``); with
    several healthy lanes left, the health-weighted mean of theirs: one lane's alone put its own bias
    error (0.05 °/s) into the fused estimator, which then tilted further than either lane in the next
    manoeuvre (three IMUs, 2 × 100 Hz, largest fused / healthy-IMU RMSE ratio over 6 boards and every
    fault kind 1.18–1.21 with one lane's, 1.11–1.18 with the mean; ``python bench/faults.py --imus 3``).
    Every recovery is an estimate reset (``recoveries``, counted in ODOMETRY's ``reset_counter``).
    """

    def __init__(self, lookback_s: float = 3.0, period_s: float = 0.05, bias_handover: bool = True,
                 switch_after_s: float = 0.0) -> None:
        self.lookback_us = int(lookback_s * 1e6)
        self.period_us = int(period_s * 1e6)
        self.bias_handover = bias_handover
        self.switch_after_us = switch_after_s * 1e6
        self._hist: deque[tuple[int, Quat, tuple[Quat | None, ...]]] = deque()
        self.recoveries = 0
        self.switches = 0                        # of them, switches to the lane
        self.last_t_us = -(1 << 62)             # time of the newest history entry
        self._switched: set[int] = set()         # IMUs whose exclusion the output was handed to the lanes for

    def observe(self, t_us: int, q_fused: Sequence[float], lanes: Sequence[Sequence[float] | None]) -> None:
        h = self._hist
        if h and t_us - h[-1][0] < self.period_us:
            return
        h.append((t_us, tuple(q_fused), tuple(tuple(q) if q is not None else None for q in lanes)))
        self.last_t_us = t_us
        while len(h) > 2 and t_us - h[1][0] >= self.lookback_us:
            h.popleft()

    def forget(self) -> None:
        """Drop the history (the estimators restarted: a look-back across it would mix two attitudes)."""
        self._hist.clear()
        self.last_t_us = -(1 << 62)
        self._switched.clear()

    def off_lanes(self) -> None:
        """The output ran on what no lane has (a fallback on an excluded IMU): the next relabelling of an
        exclusion hands it to the lanes again."""
        self._switched.clear()

    def on_events(self, est: Any, events: Sequence[Any], lanes: Sequence[Sequence[float] | None],
                  weights: Sequence[float], t_us: int, lane_biases: Sequence[Sequence[float] | None] = (),
                  offsets: Sequence[Sequence[float]] = (), agreed_us: Sequence[int] = (),
                  lane_estimators: Sequence[Any] = ()) -> bool:
        """Switch ``est`` to a healthy lane (or rebuild its attitude) when ``events`` (fusion.FusionEvent)
        hold an acc/gyro exclusion.

        ``lanes[k]``: lane k's attitude (body -> NED); ``lane_estimators[k]``: its estimator, whose whole
        state a switch adopts when ``est`` has ``adopt``; ``lane_biases[k]`` and ``offsets[k]`` (body FRD,
        rad/s): each lane's gyro bias estimate and the fusion's relative offset of that IMU, for the bias
        handover; ``agreed_us[k]``: when IMU k last agreed with the others (fusion.VirtualImu.agreed_us),
        for the choice between look-back and switch."""
        # an event EXCLUDED -> EXCLUDED relabels an exclusion ("fault attributed" after "unresolved"): where
        # the output was handed to the lanes for it and has run on them since, switching again only
        # counted a second estimate reset; after a fallback it is the way back to the lanes
        sw = self._switched
        excl = [e for e in events if e.new == Health.EXCLUDED and not (e.old == Health.EXCLUDED and e.imu in sw)]
        for e in events:
            if e.new != Health.EXCLUDED:
                sw.discard(e.imu)
        out = {e.imu for e in excl}
        if not out or not hasattr(est, "set_attitude"):
            return False
        donors = [k for k, q in enumerate(lanes) if k not in out and q is not None and weights[k] > 0.0]
        if not donors:
            return False
        k = max(donors, key=lambda i: weights[i])
        # (t_us is the virtual sample's time, which can precede the epoch time agreed_us is stamped with)
        built = max((max(0, t_us - agreed_us[j]) for j in out if j < len(agreed_us)), default=0)
        adopted = False
        if built >= self.switch_after_us:
            if len(lane_estimators) > k and type(lane_estimators[k]) is type(est) and hasattr(est, "adopt"):
                est.adopt(lane_estimators[k])
                adopted = True
            else:
                est.set_attitude(lanes[k])
            self.switches += 1
            how = "switched to IMU%d's lane (the fault had built up for %.1f s)" % (k + 1, built * 1e-6)
            if len(donors) >= 2:
                # several healthy IMUs left: their lanes' attitudes fused (output level, the health
                # weights), not one IMU's alone; the rest of the state is lane k's
                est.set_attitude(fuse_attitudes([lanes[j] if j in donors else None for j in range(len(lanes))],
                                                None, weights)[0])
                how = "switched to the fused lanes of %s (IMU%d's state; the fault had built up for %.1f s)" % (
                    ", ".join("IMU%d" % (j + 1) for j in donors), k + 1, built * 1e-6)
        else:
            if not any(e.reasons & CONTAMINATING for e in excl):
                return False                 # nothing reached the virtual IMU: nothing to undo
            if not self._hist:
                return False
            t0, q0, lanes0 = self._hist[0]
            if lanes0[k] is None or t_us - t0 < self.period_us:
                return False
            l0 = lanes0[k]
            rel = _qmul((l0[0], -l0[1], -l0[2], -l0[3]), lanes[k])        # the lane's rotation since t0
            est.set_attitude(_qmul(q0, rel))
            how = "rebuilt from IMU%d's lane over the last %.1f s" % (k + 1, (t_us - t0) * 1e-6)
        if self.bias_handover and len(lane_biases) > k and lane_biases[k] is not None and len(offsets) > k \
                and hasattr(est, "set_gyr_bias"):
            b = lane_biases[k]
            # the virtual IMU's bias as the healthy lanes see it: each lane's estimate less its offset,
            # health-weighted over the donors (several: their independent errors average, as the attitude)
            js = [j for j in donors if j < len(lane_biases) and lane_biases[j] is not None and j < len(offsets)]
            W = sum(weights[j] for j in js)
            v = tuple(sum(weights[j] * (lane_biases[j][c] - offsets[j][c]) for j in js) / W for c in range(3))
            if adopted and hasattr(est, "shift_gyr_bias"):
                # the lane's whole state, its bias moved to v (the input moved: bias filter states too)
                est.shift_gyr_bias((v[0] - b[0], v[1] - b[1], v[2] - b[2]))
            else:
                est.set_gyr_bias(v)
        self._hist.clear()                                            # the history before is superseded
        self.last_t_us = -(1 << 62)
        sw.update(out)
        self.recoveries += 1
        log.info("t=%.3f s: fused attitude %s after an exclusion", t_us * 1e-6, how)
        return True


class HeadingRewind:
    """Undo the heading corrections a magnetometer made before the fusion set it aside.

    The fusion excludes a disturbed magnetometer (``MAG_DISTURBED``, fusion.VirtualImu) once its
    disagreement with the others' field has persisted for ``mag_persist_s`` (0.3 s); until then its field
    reached the estimator on the virtual IMU with its weight, and its own lane wholly. The heading gain
    of τ_mag = 20 s turns a 45° heading disagreement into 2.3 °/s, which the estimator then keeps for
    τ_mag: 30 µT on one of two IMUs, hover, 6 boards, tilted the virtual IMU's heading by up to 0.77° (its
    error 4.6 × the undisturbed IMU's alone over the next 15 s, bench/faults.py --kinds mag_disturbance).
    Only the magnetometer moves the heading offset δ of ahrs.QuatFilter (the output is Rz(δ) ⊗ q6), so the
    estimators' δ are kept every ``period_s`` and, on the exclusion, the virtual IMU's estimator and the
    excluded IMUs' lanes take the δ they had ``margin_s`` before that magnetometer last agreed
    (fusion.VirtualImu.mag_agreed_us; the margin covers the gate's low-pass, which lets a first disturbed
    reading through). The healthy magnetometers' corrections over those tenths of a second are undone
    with it, about (0.4 s / τ_mag) of their small disagreement. An estimator whose state was replaced in
    between (a reset, a lane switch) or that has no δ, and a disturbance older than ``keep_s``, are left
    alone. Each rewind of the virtual IMU's estimator counts as an estimate reset (ODOMETRY reset_counter).
    """

    def __init__(self, period_s: float = 0.05, keep_s: float = 2.0, margin_s: float = 0.1) -> None:
        self.period_us = int(period_s * 1e6)
        self.keep_us = int(keep_s * 1e6)
        self.margin_us = int(margin_s * 1e6)
        # (t_us, δ of the estimator on the virtual IMU and of each lane (None: none), their state stamps)
        self._hist: deque[tuple[int, tuple[float | None, ...], tuple[int, ...]]] = deque()
        self.rewinds = 0                          # of the estimator on the virtual IMU
        self.last_t_us = -(1 << 62)

    @staticmethod
    def _delta(est: Any) -> float | None:
        return est.heading_offset_rad if est is not None and hasattr(est, "heading_offset_rad") else None

    def observe(self, t_us: int, ests: Sequence[Any], stamps: Sequence[int]) -> None:
        """Keep the δ of ``ests`` (the virtual IMU's estimator first, then the lanes) at ``t_us``; ``stamps``
        change whenever an estimator's state is replaced."""
        h = self._hist
        h.append((t_us, tuple(self._delta(e) for e in ests), tuple(stamps)))
        self.last_t_us = t_us
        while len(h) > 2 and t_us - h[1][0] >= self.keep_us:
            h.popleft()

    def on_mag_exclusions(self, t_us: int, new: Sequence[int], agreed_us: Sequence[int],
                          ests: Sequence[Any], stamps: Sequence[int]) -> bool:
        """Rewind for the magnetometers of the IMUs ``new`` just excluded; ``agreed_us[k]``: when IMU k's
        magnetometer last agreed; ``ests``/``stamps`` as for :meth:`observe`. True when the virtual IMU's
        estimator was rewound."""
        if not new:
            return False
        t_r = min(agreed_us[k] for k in new) - self.margin_us
        h = self._hist
        if not h or h[0][0] > t_r:
            return False                         # no history that old: a slow build-up, nothing to rewind
        then = next(e for e in reversed(h) if e[0] <= t_r)
        _, deltas, stamps0 = then
        fused = False
        for j in [0] + [k + 1 for k in new]:     # the virtual IMU's estimator, the excluded IMUs' lanes
            est = ests[j] if j < len(ests) else None
            d0 = deltas[j] if j < len(deltas) else None
            if d0 is None or stamps0[j] != stamps[j] or self._delta(est) is None:
                continue
            turn = (est.heading_offset_rad - d0 + math.pi) % (2.0 * math.pi) - math.pi
            est.set_heading_offset(d0)
            if j == 0:
                fused = True
                self.rewinds += 1
                log.info("t=%.3f s: heading %+.2f° undone, the corrections of the magnetometer(s) of %s since "
                         "%.2f s", t_us * 1e-6, -math.degrees(turn), ", ".join("IMU%d" % (k + 1) for k in new),
                         then[0] * 1e-6)
        return fused


def follow_bias_shift(est: Any, old: Sequence[float], new: Sequence[float]) -> None:
    """An offset release moved the virtual IMU's gyro bias from ``old`` to ``new``
    (fusion.VirtualImu.gyr_bias_shift_rads, body FRD, rad/s): move ``est``'s bias estimate with it."""
    est.shift_gyr_bias((new[0] - old[0], new[1] - old[1], new[2] - old[2]))


class _LaneBlock:
    """Body-frame samples of one lane since its last update; taken as their mean rate and force.

    The samples are kept and summed when the lane updates (lane_rate_hz), in arrival order from 0.0 as a
    running sum would be, so the means are the same to the bit.
    """

    __slots__ = ("samples", "dt_s", "live")

    def __init__(self) -> None:
        self.samples: list[BodyImuSample] = []
        self.dt_s = 0.0
        self.live = False          # the lane has integrated at least one sample

    def clear(self) -> None:
        self.samples = []
        self.dt_s = 0.0

    def add(self, b: BodyImuSample, dt_s: float) -> float:
        """Add one sample of period ``dt_s``; returns the block's length (s)."""
        self.samples.append(b)
        self.dt_s += dt_s
        return self.dt_s

    def mean_rate(self) -> Vec3:
        """The block's mean rate so far (rad/s; the samples stay)."""
        k = 1.0 / len(self.samples)
        gx, gy, gz = _column_sums([b.gyr_rads for b in self.samples])
        return (gx * k, gy * k, gz * k)

    def take(self, use_mag: bool) -> tuple[Vec3, Vec3, Sequence[float] | None, float]:
        """(mean rate rad/s, mean specific force m/s², newest field µT or None, block length s); then empty."""
        samples = self.samples
        k = 1.0 / len(samples)
        gx, gy, gz = _column_sums([b.gyr_rads for b in samples])
        ax, ay, az = _column_sums([b.acc_mps2 for b in samples])
        mag = None
        if use_mag:
            for b in reversed(samples):
                if b.mag_ut is not None:
                    mag = b.mag_ut
                    break
        out = ((gx * k, gy * k, gz * k), (ax * k, ay * k, az * k), mag, self.dt_s)
        self.clear()
        return out


class GapBridge:
    """The virtual IMU's rates either side of a silence of every IMU, for the estimator's bridge over it
    (``QuatFilter.bridge``: the trapezoid of the two means), made at the second epoch after it, before
    anything else in that epoch (and so before a restart, and before the lanes take the attitude up).

    Each side is the mean of a pair of epochs: at 100 Hz the vibration the BNO055s alias near their 50 Hz
    Nyquist frequency alternates in sign from one sample to the next (simulated flight, 0.2 s gaps: the
    trapezoid's error 0.74° RMS from single samples, 0.22° from pairs; on BROAD, without such vibration,
    pairs cost up to 12 %: bench/bridge.py).
    """

    __slots__ = ("before", "after", "gap_s")

    def __init__(self) -> None:
        self.before: deque[Vec3] = deque(maxlen=2)
        self.after: list[Vec3] = []
        self.gap_s = 0.0                         # > 0: a bridge pending

    def begin(self, gyr_rads: Vec3, gap_s: float) -> None:
        """The first epoch after a silence of ``gap_s`` (since the epoch before it)."""
        self.after = [gyr_rads]
        self.gap_s = gap_s

    def take(self) -> tuple[Vec3, Vec3, float]:
        """(mean rate over the silence, the change of rate across it (rad/s), its length s); the epochs
        after it become the side before the next one."""
        b, a = self.before, self.after
        bx, by, bz = _column_sums(b)
        ax, ay, az = _column_sums(a)
        kb, ka = 1.0 / len(b), 1.0 / len(a)
        bx, by, bz, ax, ay, az = bx * kb, by * kb, bz * kb, ax * ka, ay * ka, az * ka
        gap_s = self.gap_s
        b.clear()
        b.extend(a)
        self.after = []
        self.gap_s = 0.0
        return (0.5 * (bx + ax), 0.5 * (by + ay), 0.5 * (bz + az)), (ax - bx, ay - by, az - bz), gap_s


def _column_sums(vs: Sequence[Sequence[float]]) -> tuple[float, float, float]:
    """Per-axis sums of 3-vectors, left to right from 0.0."""
    x = y = z = 0.0
    for vx, vy, vz in vs:
        x += vx
        y += vy
        z += vz
    return x, y, z


def _qmul(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _with_calibrated_field(cfg: PipelineConfig) -> FusionParams:
    """The fusion parameters, with ``mag_field_ut`` from the calibration files when every IMU has one
    (they are applied here, before fusion, which therefore cannot see them in the mounts): the field
    strength and direction are then references from the start instead of after an online validation."""
    p = cfg.fusion
    if p.mag_field_ut is not None or not cfg.calibrations:
        return p
    boards = cfg.board_index or tuple(range(len(cfg.mounts)))
    cals = [cfg.calibrations.get(b) for b in boards]
    fields = [c.field_ut for c in cals if c is not None and math.isfinite(c.field_ut) and c.field_ut > 0.0]
    if len(fields) != len(boards):
        return p
    return dataclasses.replace(p, mag_field_ut=sum(fields) / len(fields))


def _calibrated(s: ImuSample, cal: ImuCalibration) -> ImuSample:
    g = s.gyr_rads
    b = cal.gyr_bias_rads
    return dataclasses.replace(s, gyr_rads=(g[0] - b[0], g[1] - b[1], g[2] - b[2]),
                               mag_ut=cal.apply_mag(s.mag_ut))


class Pipeline:
    """Board events → :class:`Epoch` s. One instance per session; :meth:`step` per decoded event."""

    def __init__(self, config: PipelineConfig | None = None) -> None:
        self.config = cfg = config or PipelineConfig()
        self.n_imu = len(cfg.mounts)
        self.fusion = VirtualImu(cfg.mounts, _with_calibrated_field(cfg))
        self.estimator = make_estimator(cfg.estimator, cfg.estimator_params)
        self.nav = Navigator(cfg.nav)
        self._chip = cfg.estimator == "chip"
        self.recovery = (LaneRecovery(cfg.lane_recovery_s)
                         if cfg.lane_recovery_s > 0 and len(cfg.mounts) >= 2 and not self._chip
                         and cfg.fusion.level == "sensor" else None)
        # per-IMU attitudes in the Epoch (output level, chip, on request); the lanes need only the estimators
        self._per_imu = cfg.per_imu_attitude or cfg.output_level or self._chip
        self._lanes = self.recovery is not None
        self._lane_acc = [_LaneBlock() for _ in cfg.mounts]
        self._lane_dt_s = 1.0 / cfg.lane_rate_hz if cfg.lane_rate_hz > 0.0 else 0.0
        self.imu_estimators = [make_estimator(cfg.estimator, cfg.estimator_params)
                               if self._per_imu or self._lanes else None for _ in range(self.n_imu)]
        # body -> sensor rotation of each mount (the chip method turns q_ns into q_nb)
        self._q_sb = [tuple(float(x) for x in quat_conj(quat_from_matrix(m.R_bs))) for m in cfg.mounts]
        self.imu_navs = [Navigator(cfg.nav) if cfg.output_level and not self._chip else None
                         for _ in range(self.n_imu)]
        # the magnetometers the fusion has set aside: their lanes take the virtual IMU's field instead
        # (_lane_mag); their corrections undone (HeadingRewind)
        self._mag_out = [False] * self.n_imu
        self._v_mag: Vec3 | None = None                 # the virtual IMU's field this epoch (µT, body FRD)
        self.heading_rewind = (HeadingRewind() if cfg.use_mag and self.n_imu >= 2
                               and hasattr(self.estimator, "heading_offset_rad") else None)
        self._imu_period = [_PeriodTracker(cfg.max_dt_s) for _ in range(self.n_imu)]
        self._period = _PeriodTracker(cfg.max_dt_s)
        self._restart_gap_s = max(cfg.restart_gap_s, cfg.max_dt_s)
        self._stale = ""                                 # why the estimators restart at the next epoch
        self._stale_prior_s = 0.0
        self._bridge = (GapBridge() if cfg.bridge_max_s > cfg.max_dt_s and hasattr(self.estimator, "bridge")
                        else None)
        self._bridge_max_s = cfg.bridge_max_s
        self._boot_id: int | None = None
        self._resume: ResumeState | None = None          # biases to take over once the boot_id is known
        self._note = ""                                  # a text for the next epoch's events (STATUSTEXT)
        #: set to a list to keep the fusion's events (FusionEvent) as the epochs drain them into their texts
        self.fusion_log: list[Any] | None = None
        self._host_s: float | None = None                # host time of the last sample (a reset's silence)
        self.restarts = 0
        # lanes silent while the output ran on a fallback IMU whose gyro is in doubt (GYRO_IN_DOUBT)
        self._lane_doubt = [False] * self.n_imu
        self._imu_att: list[AttitudeEstimate | None] = [None] * self.n_imu
        # the per-IMU step of each epoch, chosen once: none (the chip method runs its own per sample), the
        # recovery lanes alone in blocks at lane_rate_hz, or an estimator per IMU on every sample
        if self._chip or not (self._per_imu or self._lanes):
            self._imu_step = None
        elif not self._per_imu and self._lane_dt_s:
            self._imu_step = self._lane_block_step
        else:
            self._imu_step = self._per_imu_step
        # per-epoch constants, looked up once (bench/README.md: the core's own share of an epoch)
        self._cals = cfg.calibrations
        self._use_mag = cfg.use_mag
        self._out_level = cfg.output_level
        self._has_reset_count = hasattr(self.estimator, "reset_count")
        self._gyr_shift = self.fusion.gyr_bias_shift_rads
        self._follow_bias = hasattr(self.estimator, "shift_gyr_bias") and not self._chip
        # τ_acc of the estimator on the virtual IMU, from the weights (PipelineConfig.tau_acc_scaling)
        self._tau_base = 0.0
        self._tau_hold_us = -(1 << 62)
        self._man_a = [0.0, 0.0]                         # horizontal linear acceleration, 0.25 s mean, m/s²
        # its mean square over τ_acc, m²/s⁴; it starts at (1 m/s²)², as if the vehicle had been manoeuvring,
        # so that a start in flight keeps the long time constant; at rest it falls below a0² in about 2.4 τ_acc
        self._man_ms = 1.0
        self._track_man = cfg.tau_acc_manoeuvre_mps2 > 0.0   # (0: the mean square is not used)
        if cfg.tau_acc_scaling and self.n_imu >= 2 and hasattr(self.estimator, "set_tau_acc"):
            self._tau_base = self.estimator.params.tau_acc_s
            n0 = self._manoeuvre_n(float(self.n_imu))
            self.estimator.set_tau_acc(self._tau_base * math.sqrt(n0), 1.0 / self.n_imu)
        self._tau_lim = self.estimator.params.tau_acc_s if self._tau_base else 0.0   # the rising τ, s
        self._tau_limited = False                        # rises are limited from the first exclusion on
        # board IMU index -> slot, only the slots that exist (samples from any other board IMU are ignored)
        boards = cfg.board_index or tuple(range(self.n_imu))
        self._slot = {b: k for k, b in enumerate(boards) if k < self.n_imu}
        self._remap = any(b != k for b, k in self._slot.items())
        # a sample goes to the fusion as decoded unless it is renumbered, calibrated or feeds the chip method
        self._prepare = self._remap or bool(self._cals) or self._chip
        self.last_status: BoardStatus | None = None
        self.epochs = 0
        self.ignored_samples = 0

    # ------------------------------------------------------------------------------------------ API
    def step(self, event: BoardEvent) -> list[Epoch]:
        """Feed one decoded event; returns the epochs it closed (usually zero or one)."""
        if isinstance(event, ImuSample):
            return self.step_sample(event)
        if isinstance(event, BoardStatus):
            self.last_status = event
        return []

    def step_sample(self, s: ImuSample) -> list[Epoch]:
        """:meth:`step` for an :class:`ImuSample` (the caller knows the type)."""
        slot = self._slot.get(s.imu)
        if slot is None:
            self.ignored_samples += 1
            if self.ignored_samples == 1:
                log.warning("samples from board IMU %d, which is not configured or is disabled: ignored", s.imu)
            return []
        b = s.boot_id
        if b != self._boot_id and b is not None:
            if self._boot_id is not None:                # a board reset: the body turned meanwhile
                h0, h1 = self._host_s, s.t_host_s
                gap = h1 - h0 if h0 is not None and h1 is not None else 0.0
                self._stale = "a board reset (boot_id %d -> %d%s)" % (
                    self._boot_id, b, ", %.2f s by the host clock" % gap if gap > 0.0 else "")
                self._stale_prior_s = min(1.0, (self._restart_gap_s / gap) ** 2) if gap > 0.0 else 0.0
            self._boot_id = b
            if self._resume is not None:
                self._apply_resume(b, s.t_us)
        self._host_s = s.t_host_s
        if self._prepare:
            s = self._prepared(s, slot)
        closed = self.fusion.push_detailed(s)
        if not closed:
            return []                                    # the epoch is still open (the common case)
        out = []
        for v, bodies in closed:
            e = self._epoch(v, bodies)
            if e is not None:
                out.append(e)
        return out

    def resume(self, state: ResumeState | None) -> None:
        """Take over the gyro biases a previous process learned (resume.py), once the samples name the
        board's boot: only if it is the boot they were learned under and the mountings are the same."""
        self._resume = state
        if state is not None and self._boot_id is not None:
            self._apply_resume(self._boot_id, None)

    def _apply_resume(self, boot_id: int, t_us: int | None) -> None:
        """Apply or drop the pending resume state; the outcome is logged and goes out with the next epoch's
        events (STATUSTEXT)."""
        st, self._resume = self._resume, None
        assert st is not None
        at = "t=%.3f s " % (t_us * 1e-6) if t_us is not None else ""
        if st.boot_id != boot_id:
            self._note = at + "gyro biases not resumed: the board was reset since they were saved"
            log.info("%s (boot_id %d, now %d)", self._note, st.boot_id, boot_id)
            return
        if st.mounts_crc != mounts_crc(self.config.mounts) or len(st.lane_bias_rads) != self.n_imu \
                or not hasattr(self.estimator, "resume_gyr_bias"):
            self._note = at + "gyro biases not resumed: saved for other mountings or another estimator"
            log.info(self._note)
            return
        self.estimator.resume_gyr_bias(st.estimator_bias_rads, st.bias_var_rad2s2)
        for est, b in zip(self.imu_estimators, st.lane_bias_rads):
            if est is not None and b is not None:
                est.resume_gyr_bias(b, st.bias_var_rad2s2)
        self._note = at + "gyro biases resumed from the previous process"
        log.info("%s (boot_id %d): %s °/s", self._note, boot_id,
                 [round(math.degrees(x), 3) for x in st.estimator_bias_rads])

    def resume_state(self) -> ResumeState | None:
        """What a process restarted on this board would take over (resume.py): the estimators' gyro biases
        and the variance of the one on the virtual IMU; None before the board's boot is known or the
        estimator has started, or with an estimator without a bias filter. The virtual IMU's is without the
        offset releases' shift (:func:`follow_bias_shift`): a new process's fusion starts without them."""
        est = self.estimator
        if self._boot_id is None or not hasattr(est, "resume_gyr_bias") or not est.s.init:
            return None
        p = est.s.p
        b, sh = est.gyr_bias_rads, self._gyr_shift
        lanes = tuple(e.gyr_bias_rads if e is not None and e.s.init else None for e in self.imu_estimators)
        try:
            return ResumeState(self._boot_id, mounts_crc(self.config.mounts),
                               (b[0] - sh[0], b[1] - sh[1], b[2] - sh[2]), (p[0], p[3], p[5]), lanes)
        except ValueError:                               # (a non-finite estimate: nothing worth resuming)
            return None

    def flush(self) -> list[Epoch]:
        """End of a recording: close the epoch still open."""
        out = []
        for v in self.fusion.flush():
            e = self._epoch(v, self.fusion.last_bodies)
            if e is not None:
                out.append(e)
        return out

    # ------------------------------------------------------------------------------------------ internals
    def _prepared(self, s: ImuSample, slot: int) -> ImuSample:
        """The sample as the fusion takes it: numbered by its slot, calibrated (sensor axes); the chip
        method also runs that IMU's own attitude on it."""
        board = s.imu
        if self._remap:
            s = dataclasses.replace(s, imu=slot)
        if self._cals:
            cal = self._cals.get(board)
            if cal is not None and s.valid:
                s = _calibrated(s, cal)
        if self._chip and s.valid:
            self._chip_sample(s)
        return s

    def _chip_sample(self, s: ImuSample) -> None:
        """The chip method: each IMU's own NDOF quaternion (IMU_FULL), propagated with its gyro between chip
        outputs (ahrs.ChipAttitude, sensor axes), rotated into the body frame: q_nb = q_ns ⊗ q_sb."""
        k = s.imu
        est = self.imu_estimators[k]
        dt = self._imu_period[k].step(s.t_us)
        if s.quat is not None:
            est.update_quat(s.quat, s.gyr_rads, s.acc_mps2, dt or 0.0)
        elif dt is not None:
            est.update(s.gyr_rads, s.acc_mps2, None, dt)
        else:
            return
        q = _qmul(est.quat, self._q_sb[k])
        self._imu_att[k] = AttitudeEstimate(s.t_us, q, est.gyr_bias_rads, est.rest, est.att_var)

    def _fill(self, k: int, v: VirtualImuSample) -> BodyImuSample | None:
        """What lane ``k`` integrates for an epoch without its sample (lost in transit, an I²C error, a
        read late into the next epoch): the virtual IMU's rate and force with IMU ``k``'s relative offsets
        added back (its reading less its own noise), while ``k`` is in use (an excluded IMU's lane stays
        its own, to be switched to if the others fail) and silent by its own samples for less than its
        timeout, and the virtual IMU was made of healthy IMUs with readings in range
        (:meth:`VirtualImu.stands_in_for`; not a fallback). None: no step. (A first
        version measured the silence from the lane's last step, which a fill had made: a dropout was
        filled to its end, and the lane came back without its resync; bench/timeout_challenge.py hover,
        a fault on the last IMU after the other's dropout: 0.81° RMS against 0.64° before fills.)

        The lane skipped such an epoch, and its next step held the next reading over the missing
        period, which loses the vibration's rotation over it: random from sample to sample, so it adds
        up. 10 % of the frames lost from 10 s on (hover seed 1): IMU1's lane 0.82° RMS off truth over
        10–30 s, 0.50° now, 0.34° on a sound link (tests/test_lossy_link.py). A lane that drifts so is a
        poor lane to switch to."""
        est = self.imu_estimators[k]
        last = self._imu_period[k].last_us
        # (silent by its own samples: the lane's last step may be a fill)
        if est is None or last is None or not self._lane_acc[k].live or v.t_us <= last \
                or self.fusion.silent_us(k, v.t_us) > self.fusion.timeout_us(k):
            return None
        if v.health[k].state == Health.EXCLUDED:
            return None                              # its lane stays its own: a challenger's, a switch's
        if not self.fusion.stands_in_for(k):
            return None                              # made of an IMU in doubt (a fallback among them)
        go, ao = self.fusion.gyr_offset_rads(k), self.fusion.acc_offset_mps2(k)
        g, a = v.gyr_rads, v.acc_mps2
        return BodyImuSample(k, v.t_us, (a[0] + ao[0], a[1] + ao[1], a[2] + ao[2]),
                             (g[0] + go[0], g[1] + go[1], g[2] + go[2]), None)

    def _lane_block_step(self, bodies: Sequence[BodyImuSample | None], v: VirtualImuSample) -> None:
        """The recovery lanes alone: their attitude is all the recovery needs, and a lower rate on block means
        changes it far less than the fault it undoes (lane_rate_hz; measured in the commit that added it)."""
        block_s = self._lane_dt_s
        for k, (b, est, period, blk) in enumerate(zip(bodies, self.imu_estimators, self._imu_period,
                                                       self._lane_acc)):
            if b is None:
                b = self._fill(k, v)
                if b is None:
                    continue
            if blk.live and period.silent_for(b.t_us):
                self._resync_lane(est, k, period.silence_s(b.t_us))
            dt = period.step(b.t_us)
            if dt is None:
                blk.clear()                              # a gap: no integration step across it
            elif blk.add(b, dt) >= block_s - 0.5 * dt:
                gyr, acc, mag, dt = blk.take(self._use_mag)
                est.update(gyr, acc, self._lane_mag(k, mag), dt)
                blk.live = True

    def _lane_mag(self, k: int, own: Sequence[float] | None) -> Sequence[float] | None:
        """The field lane ``k`` takes (µT, body FRD): its own magnetometer's, or while the fusion has that
        magnetometer out (MAG_DISTURBED), the virtual IMU's, the magnetometers in use (None: none is). A
        lane that ran without a field kept its heading error from before the exclusion and drifted from
        there, and a later switch to it handed that to the output (bench/fault_combos.py --seed 6, case
        38: a board reset, IMU1's magnetometer disturbed from its first samples, so not rewound, then IMU2
        timed out: the output went from 1.6° to 4.5°, 4.04° RMS over 5-30 s; 3.27° with the field). The
        lane's gyro and accelerometer stay its own. (``_mag_out`` is set only with ``use_mag``.)"""
        return self._v_mag if self._mag_out[k] else own

    def _resync_lane(self, lane: Any, k: int, silence_s: float) -> None:
        """An IMU back from a silence: its lane starts again from the virtual IMU's attitude. The lane stood
        still over the silence while the body turned; the virtual IMU's estimator went on where another IMU
        delivered meanwhile (a fallback included), and is no staler where none did. A switch to the stale
        lane had put the staleness back (bench/double_faults.py --duration 30, an accelerometer step on one
        IMU, then the other silent for 2 s in a manoeuvre, the attribution after its return: RMSE 16.2°
        with the fallback before this, 1.0° after; 20.6° without the fallback).

        Where the virtual IMU ran meanwhile on a fallback whose gyro is in doubt (``GYRO_IN_DOUBT``), its
        attitude is no better than a stale one: the lane also restarts, the virtual IMU's attitude counting
        as after an outage of the silence's length (``restart_gap_s``); a switch to the lane then hands the
        output a fresh attitude. (A 17.6 °/s gyro step on the IMU left while the other was silent for 5.5 s
        in a hover, bench/fault_combos.py --seed 4 case 32: the lane took the 100°-off attitude, the
        attribution after its return switched to it, and the output stayed 56–100° off for 12 s. Restarting
        the virtual IMU's estimator too, without a switch, was worse where the fallback's fault was small:
        bench/double_faults.py --duration 30, a gyro step then a dropout 4.61° → 13.95° RMS.)"""
        if hasattr(lane, "set_attitude") and self.epochs:
            lane.set_attitude(self.estimator.quat)
        if self._lane_doubt[k]:
            self._lane_doubt[k] = False
            if hasattr(lane, "restart") and silence_s > self._restart_gap_s:
                lane.restart((self._restart_gap_s / silence_s) ** 2)

    def _resync_readmitted(self, events: Sequence[Any]) -> None:
        """An IMU re-admitted (EXCLUDED → READMITTING): its lane starts again from the virtual IMU's attitude,
        as after a silence (:meth:`_resync_lane`). Its own estimator ran through the fault and still carries
        what the fault did to it; at output level its attitude is weighed back in with its weight (fusion
        level "output", flight seed 5, a 1.09 m/s² accelerometer step on IMU1 over 3.62–10.86 s, re-admitted
        at 21.6 s: bench/fault_combos.py --seed 8, case 32, 1.58° RMS over 5–30 s, 0.56° with the resync,
        IMU2 alone 0.62°; case 10, a ramp on one of four static IMUs, 0.79° → 0.30°), and a switch to it
        later would hand the output that tilt. Its gyro bias estimate stays its own."""
        for e in events:
            if e.new == Health.READMITTING and e.old == Health.EXCLUDED:
                lane = self.imu_estimators[e.imu]
                if lane is not None and hasattr(lane, "set_attitude") and self.epochs:
                    lane.set_attitude(self.estimator.quat)

    def _per_imu_step(self, bodies: Sequence[BodyImuSample | None], v: VirtualImuSample) -> None:
        """An estimator per IMU on every body-frame sample (and its navigator at output level); an epoch
        without IMU k's sample steps it on :meth:`_fill`."""
        lane_only = not self._per_imu
        for k, b in enumerate(bodies):
            est = self.imu_estimators[k]
            if est is None:
                continue
            if b is None:
                b = self._fill(k, v)
                if b is None:
                    continue
            if self._lane_acc[k].live and self._imu_period[k].silent_for(b.t_us):
                self._resync_lane(est, k, self._imu_period[k].silence_s(b.t_us))
            dt = self._imu_period[k].step(b.t_us)
            if dt is None:
                continue
            est.update(b.gyr_rads, b.acc_mps2, self._lane_mag(k, b.mag_ut) if self._use_mag else None, dt)
            self._lane_acc[k].live = True
            if lane_only:
                continue
            q, att_var = est.quat, est.att_var
            self._imu_att[k] = AttitudeEstimate(b.t_us, q, est.gyr_bias_rads, est.rest, att_var)
            nav = self.imu_navs[k]
            if nav is not None:
                nav.update(b.t_us, q, b.acc_mps2, dt, b.gyr_rads, att_var)

    def _epoch(self, v: VirtualImuSample, bodies: Sequence[BodyImuSample | None]) -> Epoch | None:
        t_us = v.t_us
        gap = self._period.silence_s(t_us)
        if gap > self._restart_gap_s:
            self._stale = "no IMU sample for %.2f s" % gap
            self._stale_prior_s = (self._restart_gap_s / gap) ** 2
        dt = self._period.step(t_us)
        br = self._bridge
        if br is not None:
            # a silence of every IMU: the attitude turns through it by the trapezoid of the rates either
            # side, once the side after it is there (GapBridge; bench/link_gap.py)
            pending = br.gap_s > 0.0
            if pending:                                  # the second epoch after a silence
                if dt is not None:                       # (else a silence again: the one epoch after it)
                    br.after.append(v.gyr_rads)
                self._bridge_now()                       # (a restart below starts from the bridged attitude)
            if dt is None:
                if DT_MIN_S < gap <= self._bridge_max_s and br.before:
                    br.begin(v.gyr_rads, gap)
                else:
                    br.before.clear()                    # (no bridge: the rates before are no side of one)
            elif not pending:
                br.before.append(v.gyr_rads)
        if dt is None:
            return None                                  # the first epoch only sets the clock
        restarted = ""
        if self._stale:
            restarted = self._restart_estimates(t_us, self._stale)
        if v.degraded:
            if self.recovery is not None and any(h.state == Health.EXCLUDED and h.weight > 0.0 for h in v.health):
                self.recovery.off_lanes()                # a fallback: the output is off the lanes
            for h in v.health:
                if h.state == Health.EXCLUDED and h.weight > 0.0 and h.reasons & GYRO_IN_DOUBT:
                    for k, b in enumerate(bodies):      # a fallback on a gyro in doubt: the lanes silent now
                        if b is None:
                            self._lane_doubt[k] = True
                    break
        fusion = self.fusion
        mag_new: list[int] = []
        if fusion.events and self._use_mag:
            for k in range(self.n_imu):
                out = fusion.mag_excluded(k)
                if out and not self._mag_out[k]:
                    mag_new.append(k)
                self._mag_out[k] = out
        self._v_mag = v.mag_ut
        if self._imu_step is not None:
            # (the lanes see the epochs the caller sees: a single-IMU baseline fed from Epoch.per_imu is
            # then the lane itself; one sample's head start left a lane's bias 0.002 °/s and its
            # attitude 0.08° away from such a baseline for the whole session, simulator seed 2 hover)
            self._imu_step(bodies, v)
            if fusion.events:
                self._resync_readmitted(fusion.events)
        est = self.estimator
        rec = self.recovery
        recovered = False
        if rec is not None and fusion.events:
            n = self.n_imu
            # the lanes have this epoch's samples already, and so has the attitude recovered from them
            recovered = rec.on_events(est, fusion.events, self._lane_quats(), fusion.output_weights(), t_us,
                                      self._lane_biases(), [fusion.gyr_offset_rads(k) for k in range(n)],
                                      [fusion.agreed_us(k) for k in range(n)], self.imu_estimators)
        rw = self.heading_rewind
        if mag_new and rw is not None:
            ests, stamps = self._rewind_targets()
            rw.on_mag_exclusions(t_us, mag_new, [fusion.mag_agreed_us(k) for k in range(self.n_imu)], ests, stamps)
        shift = fusion.gyr_bias_shift_rads
        if shift is not self._gyr_shift:
            # an offset release moved the virtual IMU's gyro bias: the estimator's estimate moves with it
            old = self._gyr_shift
            self._gyr_shift = shift
            if self._follow_bias and not (recovered and rec.bias_handover):
                # (a handover has set the bias for the offset after this epoch's release step already)
                follow_bias_shift(est, old, shift)
        if self._tau_base:
            if recovered:
                # the estimator's state is now a lane's, made at τ_acc: that τ_acc for 2 τ_acc, until the
                # low-pass has forgotten it (raised at once, three IMUs, one stuck, 2 × 100 Hz: largest fused /
                # healthy RMSE ratio 1.26 against 1.00 over 6 boards, bench/faults.py --imus 3)
                self._tau_hold_us = t_us + int(2e6 * self._tau_base)
                self._tau_lim = est.params.tau_acc_s             # (and from it, rising as below)
                self._tau_limited = True
            if self._track_man:
                self._track_manoeuvre(est.quat, v.acc_mps2, dt)
            if t_us >= self._tau_hold_us:
                self._scale_tau(est, v.health, bodies, dt)
        chip = self._chip_attitude() if self._chip else None
        if chip is None:
            if not recovered:                            # (recovered: this epoch is integrated already)
                est.update(v.gyr_rads, v.acc_mps2, v.mag_ut if self._use_mag else None, dt)
            q, att_var = est.quat, est.att_var
        else:
            q, att_var = chip
        if rec is not None and t_us - rec.last_t_us >= rec.period_us:
            rec.observe(t_us, q, self._lane_quats_now())
        if rw is not None and t_us - rw.last_t_us >= rw.period_us:
            rw.observe(t_us, *self._rewind_targets())
        resets = (est.reset_count if self._has_reset_count else 0) + (rec.recoveries if rec is not None else 0) \
            + (rw.rewinds if rw is not None else 0)
        nav = self.nav.update(t_us, q, v.acc_mps2, dt, v.gyr_rads, att_var, resets)
        if self._out_level:
            nav = self._output_level(nav)
        # at rest by the estimator's detector (gyro and specific force near their low-passes): a bias step
        # of one accelerometer breaks the ZUPT's moving standard deviation for a window, and the at-rest
        # attribution (|f| ≈ g) then waited for the ZUPT (static board, 0.58 m/s² per axis: 1.47 s)
        fusion.set_attitude_reference(nav.q_nb, est.rest if chip is None else nav.rest)
        if fusion.events:
            drained = fusion.drain_events()
            if self.fusion_log is not None:
                self.fusion_log.extend(drained)
            events = tuple(e.text for e in drained)
        else:
            events = ()
        if restarted or self._note:
            events += tuple(x for x in (restarted, self._note) if x)
            self._note = ""
        self.epochs += 1
        for b in bodies:
            if b is None:
                bodies = tuple(b for b in bodies if b is not None)
                break
        return Epoch(t_us, v, nav, tuple(bodies), tuple(self._imu_att) if self._per_imu else (),
                     v.t_host_s, events)

    def _bridge_now(self) -> None:
        """The bridge over the last silence of every IMU (QuatFilter.bridge), made at the silence; the
        navigators go on across it (Navigator.bridge)."""
        gyr, spread, gap_s = self._bridge.take()  # type: ignore[union-attr]
        self.estimator.bridge(gyr, gap_s, spread)
        for nav in (self.nav, *self.imu_navs):
            if nav is not None:
                nav.bridge(gap_s)

    def _restart_estimates(self, t_us: int, why: str) -> str:
        """Every IMU was silent for longer than ``restart_gap_s`` (or the board reset): the attitude and the
        dead reckoning went stale while the body moved. The estimator on the virtual IMU and every lane
        restart (``restart()``: re-levelled from their next samples, the heading's fast start again, the
        gyro bias kept; ``reset()`` for an estimator without it), the navigators start again, and the
        recovery's history is forgotten; each counts in ODOMETRY's ``reset_counter``. A lane is not
        resynchronised to the virtual IMU's attitude, which is no fresher. Returns the event's text (the
        epoch's events: a STATUSTEXT)."""
        self._stale = ""
        self.restarts += 1
        prior = self._stale_prior_s
        for est in (self.estimator, *self.imu_estimators):
            if est is None:
                continue
            if hasattr(est, "restart"):
                est.restart(prior)
            else:
                est.reset()
        for blk in self._lane_acc:
            blk.clear()
            blk.live = False
        self._lane_doubt = [False] * self.n_imu          # (every lane restarts now)
        for nav in (self.nav, *self.imu_navs):
            if nav is not None:
                nav.reset()
        self._imu_att = [None] * self.n_imu
        if self.recovery is not None:
            self.recovery.forget()
        text = "t=%.3f s attitude and dead reckoning restarted: %s" % (t_us * 1e-6, why)
        log.warning(text)
        return text

    def _rewind_targets(self) -> tuple[list[Any], list[int]]:
        """The estimators HeadingRewind keeps δ of (the virtual IMU's, then each lane, None where there is
        none) and a stamp of each that changes when its state is replaced (resets, lane switches)."""
        est, rec = self.estimator, self.recovery
        ests = [est] + list(self.imu_estimators)
        stamps = [getattr(e, "reset_count", 0) if e is not None else 0 for e in ests]
        if rec is not None:
            stamps[0] += rec.recoveries
        return ests, stamps

    def _track_manoeuvre(self, q_nb: Quat | None, acc_mps2: Vec3, dt_s: float) -> None:
        """The horizontal linear acceleration of the estimator's last attitude: the specific force turned
        into NED (at rest its horizontal part is zero), a 0.25 s mean (the motors' vibration out), and the
        mean square of that over τ_acc (``_man_ms``, for :meth:`_manoeuvre_n`)."""
        if q_nb is None or dt_s <= 0.0:
            return
        f = quat_rotate(q_nb, acc_mps2)
        a = self._man_a
        k = dt_s / (0.25 + dt_s)
        a[0] += k * (f[0] - a[0])
        a[1] += k * (f[1] - a[1])
        self._man_ms += dt_s / (self._tau_base + dt_s) * (a[0] * a[0] + a[1] * a[1] - self._man_ms)

    def _manoeuvre_n(self, n_eff: float) -> float:
        """N_eff as far as the vehicle manoeuvres (``tau_acc_manoeuvre_mps2`` a0): 1 + (N_eff − 1)·A/(A + a0²)."""
        a0 = self.config.tau_acc_manoeuvre_mps2
        if a0 <= 0.0:
            return n_eff
        A = self._man_ms
        return 1.0 + (n_eff - 1.0) * A / (A + a0 * a0)

    def _scale_tau(self, est: Any, health: Sequence[Any], bodies: Sequence[BodyImuSample | None],
                   dt_s: float) -> None:
        """τ_acc·√N_eff for the estimator on the virtual IMU, N_eff = (Σ w)² / Σ w² of the health weights,
        changed when it has moved by more than 5 %, on the epochs every IMU not excluded delivered to (a
        sample late by more than half a period splits a round into epochs of one IMU each, which leave it).

        A gyro averaged over N equal IMUs has 1/N of one's noise and bias variance, and the steady-state
        time constant of a Kalman filter weighing the integrated gyro against a disturbed reference scales
        as 1 / √(its process noise): the virtual IMU can hold the inclination √N times longer than one IMU
        through the linear accelerations of a manoeuvre (the term the low-pass leaves, about L / τ² for a
        displacement L). Simulated flight, 20 boards, 2 × 100 Hz, τ_acc 10 s (bench/fusion_gain.py --seeds 20): fused
        attitude RMSE 0.917° -> 0.804° (one IMU alone 1.081°); hover 0.646° -> 0.674° (one IMU 0.844°),
        where 10 s is already longer than the inclination needs and the residual gyro bias, which the
        low-pass turns into a tilt of about b·τ, dominates. (A fixed τ on the virtual IMU, flight / hover:
        11.2 s 0.865° / 0.655°, 12.6 s 0.827° / 0.664°, 14.1 s 0.804° / 0.674°; no real multi-IMU flight
        data at the board's rate exists to choose between them, √N is the Kalman filter's scaling.)
        N_eff counts only as far as the vehicle manoeuvres (``tau_acc_manoeuvre_mps2`` a0, 0.3 m/s²):
        1 + (N_eff − 1)·A / (A + a0²), A the mean square over τ_acc of the horizontal linear acceleration
        (:meth:`_track_manoeuvre`). The linear accelerations the longer low-pass averages are the same for
        every IMU on the board, while the gyro bias it turns into tilt is averaged: b/√N·τ√N = b·τ, no gain,
        where nothing needs averaging. 100 boards each (bench/fusion_gain.py, seeds 0–99), ratio to one
        IMU, boards worse than their worse IMU: the whole √N_eff flight 0.697 / 0, hover 0.725 / 2 (seeds 7
        and 90); τ_acc alone (--no-tau-scaling) 0.791 / 2, 0.698 / 0; with a0 0.704 / 0, 0.717 / 0. A starts
        at (1 m/s²)², as if manoeuvring, and the 40 s hover runs end at τ ≈ 11.3 s: started from 0, τ rose
        within the first translation of every flight, where a rise leaves a tilt (below), and flight lost
        more than hover gained. Every rise with a manoeuvre costs some of that: flight 0.697 → 0.704.
        After an exclusion N_eff is 1, and the switch hands the output to a lane at τ_acc (QuatFilter.adopt
        takes its τ too). The attitude variance the estimator reports (att_var: bias variance × τ_acc²) is
        unchanged by the whole √N_eff: the bias variance is 1 / N_eff. Counted by the manoeuvres it is
        N_eff' / N_eff of one IMU's (the averaged bias over the shorter low-pass: lower in hover).

        τ_acc rises (an IMU re-admitted, its weight ramped in over 2 s) by at most ``tau_acc_rise_per_s``
        (0.5 %/s: from τ to τ·√2 in 70 s). The low-pass holds the linear acceleration of the manoeuvre under
        way, low-passed at the old τ, and the rest of that manoeuvre then undoes only its share at the new
        one: raised within the ramp, the estimator on the virtual IMU was left tilted for tens of seconds,
        worse than either IMU alone. bench/readmit.py (3 boards, each IMU, 45–100 s, the fault 15–25 s):
        fused RMSE 1.244° → 0.996° on average over stuck, noise, gyro and accelerometer steps, against
        0.905° on the same boards without a fault; per kind the mean ratio to that 1.07–1.75 → 1.05–1.12,
        the largest 1.25–2.05 → 1.26–1.35 (stuck 1.25 → 1.35, the others lower). It falls at once (an
        exclusion: the switch adopts a lane anyway). The limit applies from the first exclusion on: until
        then τ follows the weights as they settle."""
        sw = sw2 = 0.0
        out = False
        for h, b in zip(health, bodies):
            if h.state == Health.EXCLUDED:
                out = True
            elif b is None:
                return
            w = h.weight
            sw += w
            sw2 += w * w
        n_eff = sw * sw / sw2 if sw2 > 0.0 else 1.0
        tau = self._tau_base * math.sqrt(self._manoeuvre_n(n_eff))
        cur = est.params.tau_acc_s
        if out and not self._tau_limited:
            self._tau_limited = True                     # from the first exclusion on
            self._tau_lim = min(cur, tau)
        if self._tau_limited:
            rise = self.config.tau_acc_rise_per_s
            lim = self._tau_lim
            if rise > 0.0 and tau > lim:
                tau = self._tau_lim = min(tau, lim * (1.0 + rise * dt_s))
            else:
                self._tau_lim = tau
        if abs(tau - cur) > 0.05 * cur:
            est.set_tau_acc(tau, 1.0 / n_eff)

    def _lane_quats(self) -> list[Quat | None]:
        """Each lane's attitude (body -> NED) up to the newest sample, None before its first, for a switch:
        a partial block is integrated first, so the lane handed over does not lag by up to one block."""
        out: list[Quat | None] = []
        for k, (est, blk) in enumerate(zip(self.imu_estimators, self._lane_acc)):
            if est is not None and blk.samples:
                gyr, acc, mag, dt = blk.take(self._use_mag)
                est.update(gyr, acc, self._lane_mag(k, mag), dt)
                blk.live = True
            out.append(est.quat if est is not None and blk.live else None)
        return out

    def _lane_quats_now(self) -> list[Quat | None]:
        """As :meth:`_lane_quats` for the recovery's history, without touching the lanes: a partial block
        is applied to a copy of the attitude as a rotation by its mean rate less the lane's bias. (Integrated
        into the lanes at every history entry, the partial blocks gave them steps of 10 and 20 ms on
        coefficients for the mean period, which biased their bias filters: lane attitude RMSE 1.10° instead
        of 0.76°, seed 0 flight at 100 Hz; the fused attitude after a switch inherited it.)"""
        out: list[Quat | None] = []
        for est, blk in zip(self.imu_estimators, self._lane_acc):
            if est is None or not blk.live:
                out.append(None)
                continue
            q = est.quat
            if blk.samples:
                w = blk.mean_rate()
                b = getattr(est, "gyr_bias_rads", (0.0, 0.0, 0.0))
                tx, ty, tz = (w[0] - b[0]) * blk.dt_s, (w[1] - b[1]) * blk.dt_s, (w[2] - b[2]) * blk.dt_s
                n = math.sqrt(tx * tx + ty * ty + tz * tz)
                if n > 1e-15:
                    sk = math.sin(0.5 * n) / n
                    q = _qmul(q, (math.cos(0.5 * n), tx * sk, ty * sk, tz * sk))
            out.append(q)
        return out

    def _lane_biases(self) -> list[Vec3 | None]:
        """Each lane's gyro bias estimate (body FRD, rad/s), None before its first update (after
        :meth:`_lane_quats`, which integrates a partial block)."""
        return [est.gyr_bias_rads if est is not None and blk.live and hasattr(est, "gyr_bias_rads") else None
                for est, blk in zip(self.imu_estimators, self._lane_acc)]

    def _chip_attitude(self) -> tuple[Any, Any] | None:
        """The chip method's attitude: the IMUs' own (body-frame) NDOF attitudes fused by their health
        weights (output level, eqs. (9)-(10)); None before any IMU_FULL quaternion arrived."""
        quats = [a.q if a is not None else None for a in self._imu_att]
        w = self.fusion.output_weights()
        if not any(q is not None and w[k] > 0.0 for k, q in enumerate(quats)):
            return None
        return self.fusion.fuse_outputs(quats, None)

    def _output_level(self, nav: NavState) -> NavState:
        """Paper Figs. 6 and 8: each IMU's own attitude and position, fused by the health weights."""
        quats = [a.q if a is not None else None for a in self._imu_att]
        # (the health weights are the fusion's now, after the last epoch of the push, which can have had
        # no IMU in use: then this epoch keeps the virtual IMU's own estimate)
        w = self.fusion.output_weights()
        if not any(q is not None and w[k] > 0.0 for k, q in enumerate(quats)):
            return nav
        vars_ = [a.att_var if a is not None else None for a in self._imu_att]
        q, var = self.fusion.fuse_outputs(quats, vars_)
        navs = [n if (n is not None and w[k] > 0.0) else None for k, n in enumerate(self.imu_navs)]
        if not any(n is not None for n in navs):
            return NavState(nav.t_us, tuple(q), nav.rate_body_rads, nav.vel_ned_mps, nav.pos_ned_m, tuple(var),
                            nav.vel_var, nav.pos_var, nav.rest, nav.reset_counter, nav.zupt_count)
        cov = [n.covariance() if n else None for n in navs]             # (vel_var, pos_var) of each
        pos, pos_var = fuse_vectors([n.pos if n else None for n in navs], [c[1] if c else None for c in cov])
        vel, vel_var = fuse_vectors([n.vel if n else None for n in navs], [c[0] if c else None for c in cov])
        # the fused attitude, position and velocity with their variances; the rest of the virtual IMU's own
        return NavState(nav.t_us, tuple(q), nav.rate_body_rads, vel, pos, tuple(var), vel_var, pos_var, nav.rest,
                        nav.reset_counter, nav.zupt_count)


def pipeline_epochs(events: Sequence[BoardEvent] | Any, config: PipelineConfig | None = None) -> list[Epoch]:
    """Run a whole recording through a fresh pipeline (tests, benchmarks, tools)."""
    p = Pipeline(config)
    out: list[Epoch] = []
    for ev in events:
        out.extend(p.step(ev))
    out.extend(p.flush())
    return out
