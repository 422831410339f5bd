"""Monte-Carlo fusion gain of the virtual IMU on the board simulator, against ground truth.

For each seed: simulate a board (``flight`` profile by default, each BNO055 with its own noise, turn-on
biases, bias random walk, scale errors, mounting and lever arm), decode the wire bytes, run them through
the service's pure core (``pipeline.Pipeline``: virtual IMU, estimator, lane recovery), and run the same
attitude estimator (``ahrs.make_estimator``) on each body-frame IMU alone. Prints per seed the attitude
RMSE (total rotation angle, degrees, whole run after a settling time) of the fused and single-IMU
solutions, and the white noise of the virtual IMU's gyro and accel against one IMU's, measured at rest
(static scenario: the error against truth is the noise).

    python bench/fusion_gain.py                 # 100 boards x 40 s flight, 2 IMUs, one process per core
    python bench/fusion_gain.py --scenario hover    # position hold: the flight profile without translations
    python bench/fusion_gain.py --seeds 5 --duration 30 --imus 3
    python bench/fusion_gain.py --seeds 20 --jobs 1     # the first 20 boards, one by one (same rows)
    python bench/fusion_gain.py --library-defaults   # the estimator's own defaults (tau_acc_s 3 s)
    python bench/fusion_gain.py --uncalibrated       # mounts without magnetometer calibration (RMSE: inclination)
    python bench/fusion_gain.py --no-bias            # no biases or scale errors: near the estimator's own floor
    python bench/fusion_gain.py --tau-acc 20         # another tau_acc_s, for the fused and single runs alike
    python bench/fusion_gain.py --fusion weight_cap_factor=1   # equal weights (no weight above 1/n)
    python bench/fusion_gain.py --tau-manoeuvre 0    # the virtual IMU's tau_acc x sqrt(N_eff) also in hover

The estimator runs with the service's settings (config/sim.toml: ``tau_acc_s = 10`` for a flying
vehicle) unless ``--library-defaults``.

Targets (issue 6): mean fused RMSE <= 0.8 x mean single-IMU RMSE, no seed worse than the worse single
IMU, virtual white noise <= 0.75 x one IMU's. The ratio is printed with its 95 % interval over boards
(paired bootstrap, ``ratio_interval``): boards differ much more from each other than a board's fused and
single errors do, and 20 boards leave it uncertain by about ±0.1.
"""
from __future__ import annotations

import argparse
import bisect
import contextlib
import dataclasses
import functools
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

# the tree this script is in, not whichever vimu_mav is installed (another worktree)
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from vimu_mav.ahrs import make_estimator
from vimu_mav.align import MountConfig
from vimu_mav.fusion import FusionParams, VirtualImu
from vimu_mav.pipeline import Pipeline, PipelineConfig, _PeriodTracker
from vimu_mav.protocol import STATUS_HEAD, StreamDecoder, cobs_decode, decode_all
from vimu_mav.samples import BoardStatus, Health, ImuSample
from vimu_mav.bno055 import NoiseSpec
from vimu_mav.sim import BoardSim, SimConfig

SETTLE_S = 5.0


@dataclass
class Run:
    """One simulated session pushed through the virtual IMU, with per-epoch outputs and truth."""

    cfg: SimConfig
    truth: dict
    t_s: np.ndarray                  # epoch times (board time, s; after a board reset carried on from boot 0's)
    q_true: np.ndarray               # truth q_nb at the epochs
    q_fused: np.ndarray              # estimator on the virtual IMU
    q_single: list[np.ndarray]       # estimator on each IMU alone (NaN rows where it gave nothing)
    q_output: np.ndarray             # output-level fusion of the single-IMU attitudes (paper Figs. 6, 8)
    gyr_fused: np.ndarray
    acc_fused: np.ndarray
    weights: np.ndarray              # (N_epochs, n_imu)
    states: np.ndarray               # (N_epochs, n_imu) Health values
    events: list
    push_cpu_s: float               # CPU of the pipeline core (Pipeline.step_sample), whole session
    n_samples: int
    use_mag: bool = True
    #: largest ratio of one IMU's spectral noise floor to the others' median seen (gyro, accel); the
    #: fusion's noise test fires above FusionParams.noise_floor_ratio (10)
    floor_peak: tuple[float, float] = (math.nan, math.nan)
    #: largest consistency statistic (residual / threshold) of any IMU seen: gyro, slow gyro, accel
    #: (VirtualImu.gate_statistics; a gate fires once the excess over 1 persists)
    gate_peak: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    #: the truth row (poll round) of each epoch
    i_truth: np.ndarray | None = None


def mounts_from_sim(sim: BoardSim, truth: dict, mag_calibrated: bool = True) -> list[MountConfig]:
    """Mounting, lever arm and the (truth) magnetometer calibration of every simulated chip; without
    ``mag_calibrated`` no magnetometer calibration (raw fields with their hard- and soft-iron errors, as
    the service runs when no calibration is configured)."""
    out = []
    for k, (R, lever) in enumerate(sim.mounts):
        if not mag_calibrated:
            out.append(MountConfig(rotation=R.tolist(), lever_arm_m=tuple(lever.tolist())))
            continue
        A = np.asarray(truth["soft_iron"][k])
        out.append(MountConfig(rotation=R.tolist(), lever_arm_m=tuple(lever.tolist()),
                               mag_offset_ut=tuple(np.asarray(truth["hard_iron_ut"][k]).tolist()),
                               mag_matrix=np.linalg.inv(A).tolist()))
    return out


def decode(sim: BoardSim) -> list[ImuSample]:
    wire = b"".join(w for _, w in sim.wire())
    events, _ = decode_all(wire)
    return [e for e in events if isinstance(e, ImuSample)]


#: run_session's samples carry the time their frame was on the wire as host time (``t_host_s``), as the
#: live service's do; the core uses it only for a board reset's silence (PipelineConfig.restart_gap_s)
HOST_TIME = True


def decode_with_boots(sim: BoardSim) -> tuple[list[ImuSample], list[tuple[int, int, int]]]:
    """:func:`decode`, and the board resets as the decoder took them: (decoded µs of the STATUS that
    re-based it, its boot_id, its board-time offset in µs: decoded − board ``t_us``). After a reset the
    decoder continues the time 1 µs after the last it saw (``protocol.TimeUnwrapper``), so the truth is
    looked up at decoded − offset within that boot's rows. The events are those of :func:`decode` (the
    decoder's output does not depend on how the byte stream is cut), with ``t_host_s`` the true time
    their frame was sent where ``HOST_TIME``."""
    dec = StreamDecoder()
    samples: list[ImuSample] = []
    boots: list[tuple[int, int, int]] = []
    boot_id: int | None = None
    for t, w in sim.wire():                      # one frame sent per item (link faults applied)
        for e in dec.feed(w, t if HOST_TIME else None):
            if isinstance(e, ImuSample):
                samples.append(e)
            elif isinstance(e, BoardStatus):
                if boot_id is not None and e.boot_id != boot_id:
                    raw = STATUS_HEAD.unpack_from(cobs_decode(w[:w.index(0)]))[3]
                    boots.append((e.t_us, e.boot_id, e.t_us - raw))
                boot_id = e.boot_id
    return samples, boots


def quat_angle_deg(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Rotation angle between unit quaternions (rows), degrees."""
    d = np.abs(np.sum(qa * qb, axis=1))
    return np.degrees(2.0 * np.arccos(np.clip(d, 0.0, 1.0)))


#: --tau-acc: the estimator's tau_acc_s for every run (fused and single alike), None: as configured
TAU_ACC_S: float | None = None


def service_estimator_params(method: str):
    """The estimator tunables of the service's embedded configuration (config/sim.toml) when it uses
    ``method``, else the library defaults: the benchmark measures what the service runs (``TAU_ACC_S``
    replaces its tau_acc_s)."""
    from vimu_mav.config import load_config
    est = load_config(None).estimator
    p = est.params if est.method == method else None
    if TAU_ACC_S is not None and p is not None and hasattr(p, "tau_acc_s"):
        p = dataclasses.replace(p, tau_acc_s=TAU_ACC_S)
    return p


def fusion_overrides(items: list[str]) -> FusionParams:
    """``FusionParams`` with ``NAME=VALUE`` items (TOML values) replacing defaults, validated as a
    ``[fusion]`` table of the service's configuration is (a wrong key or value names the key and the fix)."""
    if not items:
        return FusionParams()
    from vimu_mav.config import ConfigError, parse_config
    text = '[source]\nurl = "sim://"\n[fusion]\n' + "\n".join(it.replace("=", " = ", 1) for it in items)
    try:
        return parse_config(text, "--fusion").fusion
    except ConfigError as exc:
        raise SystemExit(str(exc)) from None


def add_fusion_option(ap: argparse.ArgumentParser) -> None:
    """The ``--fusion NAME=VALUE`` option (repeatable) of the benches that run the virtual IMU."""
    ap.add_argument("--fusion", action="append", default=[], metavar="NAME=VALUE",
                    help="a [fusion] key for the virtual IMU (repeatable), e.g. weight_cap_factor=1 for equal "
                         "weights")


def _settings_text(method: str) -> str:
    p = service_estimator_params(method) if ESTIMATOR_SETTINGS == "service" else None
    return f"tau_acc_s {p.tau_acc_s}" if p is not None and hasattr(p, "tau_acc_s") else "library defaults"


#: run the pipeline's LaneRecovery, as the service does (--no-recovery: PipelineConfig.lane_recovery_s 0)
RECOVERY = True

#: the recovery hands the donor lane's gyro bias over (LaneRecovery.bias_handover), as the service does
BIAS_HANDOVER = True

#: give run_session's virtual IMU the truth magnetometer calibration (False: --uncalibrated)
MAG_CALIBRATED = True

#: estimator tunables for run_session: "service" (config/sim.toml, the default) or "library" (Params())
ESTIMATOR_SETTINGS = "service"

#: --no-tau-scaling: the estimator on the virtual IMU at the one-IMU tau_acc_s (PipelineConfig.tau_acc_scaling)
TAU_SCALING = True

#: --tau-manoeuvre: PipelineConfig.tau_acc_manoeuvre_mps2 (None: the service's; 0: the whole √N_eff always)
TAU_MANOEUVRE: float | None = None

#: --no-bias: no turn-on bias, bias random walk, temperature drift or scale error (white noise kept)
NO_BIAS = NoiseSpec(gyr_bias_dps=0.0, acc_bias_mps2=0.0, gyr_rw_dps_rts=0.0, acc_rw_mps2_rts=0.0,
                    gyr_scale_sigma=0.0, acc_scale_sigma=0.0, gyr_tempco_dps_k=0.0)


def run_session(cfg: SimConfig, params: FusionParams | None = None, method: str = "quaternion",
                use_mag: bool = True) -> Run:
    """One simulated session through the service's own pure core (:class:`vimu_mav.pipeline.Pipeline`:
    virtual IMU, estimator, offset-release follow, LaneRecovery with its 50 Hz lanes), and beside it the
    same estimator on each aligned IMU alone, on every sample (the single-IMU baselines)."""
    sim = BoardSim(cfg)
    events, boots = decode_with_boots(sim)
    truth = sim.truth()
    n = cfg.n_imu
    ep = service_estimator_params(method) if ESTIMATOR_SETTINGS == "service" else None
    pc = PipelineConfig(mounts=tuple(mounts_from_sim(sim, truth, MAG_CALIBRATED)), estimator=method,
                        estimator_params=ep, fusion=params or FusionParams(), use_mag=use_mag,
                        lane_recovery_s=PipelineConfig.lane_recovery_s if RECOVERY else 0.0,
                        tau_acc_scaling=TAU_SCALING,
                        tau_acc_manoeuvre_mps2=PipelineConfig.tau_acc_manoeuvre_mps2 if TAU_MANOEUVRE is None
                        else TAU_MANOEUVRE)
    pipe = Pipeline(pc)
    if pipe.recovery is not None:
        pipe.recovery.bias_handover = BIAS_HANDOVER
    vi = pipe.fusion
    fev: list = []
    pipe.fusion_log = fev                            # the fusion's events, as the epochs drain them
    est_k = [make_estimator(method, ep) for _ in range(n)]
    period_k = [_PeriodTracker(pc.max_dt_s) for _ in range(n)]        # the period as the service takes it
    q_k_last: list[tuple | None] = [None] * n
    truth_rows = _TruthRows(truth, boots)
    ts, it, qf, qt, gf, af, ws, st, qo = [], [], [], [], [], [], [], [], []
    qs: list[list] = [[] for _ in range(n)]
    cpu = 0.0
    fpeak = [0.0, 0.0]
    gpeak = [0.0, 0.0, 0.0]
    for s in events:
        c0 = time.process_time()
        out = pipe.step_sample(s)
        cpu += time.process_time() - c0
        if not out:
            continue
        floors = [vi.noise_floors(k) for k in range(n)]
        if n >= 2 and all(f[0] == f[0] for f in floors):     # (NaN before the first spectra)
            for g in (0, 1):
                for k in range(n):
                    r = floors[k][g] / float(np.median([floors[j][g] for j in range(n) if j != k]))
                    if r > fpeak[g]:
                        fpeak[g] = r
        for k in range(n):
            gs = vi.gate_statistics(k)
            for g in (0, 1, 2):
                if gs[g] > gpeak[g]:
                    gpeak[g] = gs[g]
        for e in out:
            v = e.virtual
            # single-IMU baselines: the same estimator on each aligned IMU alone, every sample, on the period
            # the service gives its estimators (smoothed read times; a gap is no step); Epoch.per_imu holds
            # the IMUs that delivered, each naming its slot
            for b in e.per_imu:
                k = b.imu
                dk = period_k[k].step(b.t_us)
                if dk is not None:
                    est_k[k].update(b.gyr_rads, b.acc_mps2, b.mag_ut if use_mag else None, dk)
                    q_k_last[k] = est_k[k].quat
            i, t_s = truth_rows.find(e.t_us)
            ts.append(t_s)
            it.append(i)
            qt.append(truth["q_nb"][i])
            qf.append(e.nav.q_nb)
            gf.append(v.gyr_rads)
            af.append(v.acc_mps2)
            ws.append([h.weight for h in v.health])
            st.append([int(h.state) for h in v.health])
            for k in range(n):
                qs[k].append(q_k_last[k] if q_k_last[k] is not None else (math.nan,) * 4)
            qo.append(vi.fuse_outputs(q_k_last)[0] if any(q is not None for q in q_k_last)
                      else (math.nan,) * 4)
    return Run(cfg, truth, np.array(ts), np.array(qt), np.array(qf), [np.array(q) for q in qs],
               np.array(qo), np.array(gf), np.array(af), np.array(ws), np.array(st), fev + list(vi.events),
               cpu, len(events), use_mag, (fpeak[0], fpeak[1]), (gpeak[0], gpeak[1], gpeak[2]), np.array(it, dtype=int))


class _TruthRows:
    """The truth row (poll round) of an epoch: the last round of its boot that started at or before its
    board time. Board time restarts at a board reset, and the decoder then carries it on
    (:func:`decode_with_boots`). The epoch's time is returned carried on from boot 0's, the true time
    between boot starts added, so that windows and the settling time keep their meaning across a reset;
    without a reset it is the board time."""

    def __init__(self, truth: dict, boots: list[tuple[int, int, int]]) -> None:
        self.t_us = np.asarray(truth["t_us"])
        self.rebase_us = [t for t, _, _ in boots]
        self.spans: list[tuple[int, int, int, float]] = []     # (offset µs, first row, end row, t_s offset)
        ids = np.asarray(truth["boot_id"])
        t_true = np.asarray(truth["t_s"])
        ref = t_true[0] - self.t_us[0] * 1e-6
        for off, bid in [(0, int(ids[0]))] + [(o, b) for _, b, o in boots]:
            rows = np.flatnonzero(ids == bid)
            lo, hi = (int(rows[0]), int(rows[-1]) + 1) if len(rows) else (0, 0)
            self.spans.append((off, lo, hi, float(t_true[lo] - self.t_us[lo] * 1e-6 - ref) if hi else 0.0))

    def find(self, t_us: int) -> tuple[int, float]:
        off, lo, hi, t_off = self.spans[bisect.bisect_right(self.rebase_us, t_us)]
        if hi == lo:                                 # a boot without rounds (not expected): the nearest row
            return int(np.clip(np.searchsorted(self.t_us, t_us - off, "right") - 1, 0, len(self.t_us) - 1)), \
                t_us * 1e-6
        raw = t_us - off
        i = lo + int(np.clip(np.searchsorted(self.t_us[lo:hi], raw, "right") - 1, 0, hi - lo - 1))
        return i, raw * 1e-6 + t_off


def rmse(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if len(x) else math.nan


def _decl_quat(truth: dict) -> np.ndarray:
    """Rotation about NED down by the magnetic declination: a 9D estimator's north is magnetic north,
    the truth's is true north; the bench compares in the true frame (q_true = q_decl ⊗ q_mag)."""
    m = np.asarray(truth["mag_earth_ned_ut"], dtype=float)
    d = math.atan2(m[1], m[0])
    return np.array([math.cos(d / 2), 0.0, 0.0, math.sin(d / 2)])


def _qmul_rows(a: np.ndarray, B: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = B[:, 0], B[:, 1], B[:, 2], B[:, 3]
    return np.stack((aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw), axis=1)


def calm_mask(run: Run, max_acc_mps2: float = 0.3, mean_s: float = 0.25) -> np.ndarray:
    """Epochs whose true linear acceleration (NED, 0.25 s mean, so without the motor vibration) stayed
    below ``max_acc_mps2`` over the last second: hover and rest, where the estimator's tilt is not disturbed by manoeuvres."""
    t_us = run.truth["t_us"]
    acc = np.asarray(run.truth["acc_ned_mps2"])
    k = int(round(mean_s * run.cfg.rate_hz))                # 0.25 s mean: motor vibration out
    if k > 1:
        acc = np.stack([np.convolve(acc[:, c], np.ones(k) / k, mode="same") for c in range(3)], axis=1)
    a = np.linalg.norm(acc, axis=1)
    # 1 s running max of |a| (the estimator remembers manoeuvres for a while)
    n = max(1, int(round(run.cfg.rate_hz)))
    pad = np.concatenate((np.full(n, a[0]), a))
    from numpy.lib.stride_tricks import sliding_window_view
    amax = sliding_window_view(pad, n + 1).max(axis=1)
    if run.i_truth is not None:
        i = run.i_truth
    else:
        i = np.clip(np.searchsorted(t_us, run.t_s * 1e6, "right") - 1, 0, len(t_us) - 1)
    return amax[i] < max_acc_mps2


def inclination_deg(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Angle between the NED down axes seen in the body by two attitudes (rows), degrees: the tilt error,
    without heading (which an uncalibrated magnetometer corrupts in a 9D estimator)."""
    def down(q: np.ndarray) -> np.ndarray:
        w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
        return np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), axis=1)
    return np.degrees(np.arccos(np.clip(np.sum(down(qa) * down(qb), axis=1), -1.0, 1.0)))


#: attitude_rmse measures the total rotation angle ("total") or the inclination only ("inclination")
ERROR_METRIC = "total"


def attitude_rmse(run: Run, settle_s: float = SETTLE_S, window: tuple[float, float] | None = None,
                  mask: np.ndarray | None = None, metric: str | None = None) -> tuple[float, list[float], float]:
    """(fused, [single k], output-level) attitude RMSE in degrees after ``settle_s`` (total rotation
    angle, or the inclination when ``metric`` (default ``ERROR_METRIC``) is "inclination")."""
    m = run.t_s >= settle_s
    if mask is not None:
        m &= mask
    if window is not None:
        m &= (run.t_s >= window[0]) & (run.t_s < window[1])
    qd = _decl_quat(run.truth) if run.use_mag else np.array([1.0, 0.0, 0.0, 0.0])
    qt = run.q_true[m]
    ang = inclination_deg if (metric or ERROR_METRIC) == "inclination" else quat_angle_deg
    fused = rmse(ang(_qmul_rows(qd, run.q_fused[m]), qt))
    singles = [rmse(ang(_qmul_rows(qd, q[m]), qt)) for q in run.q_single]
    out = rmse(ang(_qmul_rows(qd, run.q_output[m]), qt))
    return fused, singles, out


def white_noise(seed: int, n_imu: int, duration_s: float = 20.0,
                params: FusionParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis std of (virtual − truth) and of (each IMU alone − truth) at rest, gyro and accel,
    after removing each series' mean (biases are not white noise). Returns (gyr, acc) arrays of shape
    (n_imu + 1, 3): row 0 the virtual IMU, rows 1.. the single IMUs."""
    cfg = SimConfig(scenario="static", duration_s=duration_s, seed=seed, n_imu=n_imu)
    sim = BoardSim(cfg)
    samples = decode(sim)
    truth = sim.truth()
    vi = VirtualImu(mounts_from_sim(sim, truth), params or FusionParams())
    g = [[] for _ in range(n_imu + 1)]
    a = [[] for _ in range(n_imu + 1)]
    f_true = None
    for s in samples:
        for v, bodies in vi.push_detailed(s):
            if v.t_us * 1e-6 < 3.0:
                continue
            i = int(np.clip(np.searchsorted(truth["t_us"], v.t_us, "right") - 1, 0, len(truth["t_us"]) - 1))
            q = truth["q_nb"][i]
            w, x, y, z = q
            f_true = np.array([-9.80665 * 2 * (x * z - w * y), -9.80665 * 2 * (y * z + w * x),
                               -9.80665 * (1 - 2 * (x * x + y * y))])
            g[0].append(np.asarray(v.gyr_rads))
            a[0].append(np.asarray(v.acc_mps2) - f_true)
            for k, b in enumerate(bodies):
                if b is not None:
                    g[k + 1].append(np.asarray(b.gyr_rads))
                    a[k + 1].append(np.asarray(b.acc_mps2) - f_true)
    sg = np.array([np.std(np.array(x) - np.mean(x, axis=0), axis=0) for x in g])
    sa = np.array([np.std(np.array(x) - np.mean(x, axis=0), axis=0) for x in a])
    return sg, sa


#: the module settings main() sets from its options, handed to --jobs worker processes
_SETTINGS = ("ESTIMATOR_SETTINGS", "RECOVERY", "MAG_CALIBRATED", "ERROR_METRIC", "TAU_ACC_S", "TAU_SCALING",
             "TAU_MANOEUVRE")


def _set_settings(settings: dict) -> None:
    globals().update(settings)


def _board(seed: int, scenario: str, duration_s: float, n: int, noise: str, params: FusionParams,
           method: str, use_mag: bool) -> tuple[tuple, str]:
    """One board of the Monte-Carlo: its row of figures and its printed line (after the seed)."""
    cfg = SimConfig(scenario=scenario, duration_s=duration_s, seed=seed, n_imu=n,
                    **({"noise": NO_BIAS} if noise == "no-bias" else
                       {"noise": NoiseSpec(gyr_rw_dps_rts=0.0)} if noise == "no-gyro-walk" else {}))
    run = run_session(cfg, params, method=method, use_mag=use_mag)
    fused, singles, outl = attitude_rmse(run)
    cm = calm_mask(run)
    cf, cs, _ = attitude_rmse(run, mask=cm)
    rm = calm_mask(run, mean_s=0.0)                        # vibration included: on the ground
    rf, rs, _ = attitude_rmse(run, mask=rm)
    excl = sum(1 for e in run.events if e.new == Health.EXCLUDED)
    ratio = fused / float(np.mean(singles))
    us = run.push_cpu_s / max(1, len(run.t_s)) * 1e6
    fi, si, oi = attitude_rmse(run, metric="inclination")
    line = (f"{fused:7.3f} " + " ".join(f"{x:7.3f}" for x in singles) +
            f" {outl:7.3f} {ratio:6.3f} {excl:>4} {us:6.1f}   calm {cf:6.3f} " +
            " ".join(f"{x:6.3f}" for x in cs) + f" ({100 * cm.mean():.0f} %)")
    return (fused, singles, outl, excl, us, cf, cs, rf, rs, fi, si, oi), line


def ratio_interval(fused: np.ndarray, single: np.ndarray, n_boot: int = 4000, seed: int = 0
                   ) -> tuple[float, float]:
    """95 % interval of the fleet ratio mean(fused) / mean(single) by the paired bootstrap over boards
    (each resample draws whole boards, fused and single together; fixed RNG: the same rows give the same
    interval). Boards differ far more from each other than the fused and single errors of one board do,
    so 20 boards leave the ratio uncertain by about ±0.1."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(fused), (n_boot, len(fused)))
    r = fused[idx].mean(axis=1) / single[idx].mean(axis=1)
    lo, hi = np.percentile(r, [2.5, 97.5])
    return float(lo), float(hi)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=100,
                    help="boards (issue 6 asks at least 20; 20 leave the ratio uncertain by about ±0.1)")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--imus", type=int, default=2)
    ap.add_argument("--scenario", default="flight")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="N",
                    help="boards simulated in N processes at once (default: one per core; the figures do not "
                         "depend on it)")
    ap.add_argument("--method", default="quaternion", choices=("quaternion", "paper"))
    ap.add_argument("--no-mag", action="store_true")
    ap.add_argument("--library-defaults", action="store_true",
                    help="the estimator's library defaults instead of the service's config/sim.toml settings")
    ap.add_argument("--no-recovery", action="store_true", help="without the pipeline's LaneRecovery")
    ap.add_argument("--uncalibrated", action="store_true",
                    help="mounts without magnetometer calibration (raw hard/soft-iron errors in the fields)")
    ap.add_argument("--no-bias", action="store_true",
                    help="BNO055s without turn-on biases, bias drift, temperature drift or scale errors, white "
                         "noise (about one LSB) kept: what is left is mostly the estimator's own error on the "
                         "motion, common to all IMUs, which no fusion removes (without noise a chip at rest "
                         "repeats its bytes, which the board flags STALE)")
    ap.add_argument("--no-gyro-walk", action="store_true",
                    help="BNO055s without the gyro bias random walk (everything else as nominal)")
    ap.add_argument("--tau-acc", type=float, default=None, metavar="S",
                    help="the estimator's tau_acc_s for the fused and the single-IMU runs alike")
    ap.add_argument("--no-tau-scaling", action="store_true",
                    help="the estimator on the virtual IMU at one IMU's tau_acc_s, not tau_acc_s x sqrt(N_eff)")
    ap.add_argument("--tau-manoeuvre", type=float, default=None, metavar="A0",
                    help="the scaling's manoeuvre level a0 in m/s² (PipelineConfig.tau_acc_manoeuvre_mps2; 0: "
                         "the whole sqrt(N_eff) at all times, as before session 30)")
    add_fusion_option(ap)
    args = ap.parse_args(argv)
    global ESTIMATOR_SETTINGS, RECOVERY, MAG_CALIBRATED, ERROR_METRIC, TAU_ACC_S, TAU_SCALING, TAU_MANOEUVRE
    TAU_MANOEUVRE = args.tau_manoeuvre
    TAU_ACC_S = args.tau_acc
    TAU_SCALING = not args.no_tau_scaling
    if args.no_bias and args.no_gyro_walk:
        ap.error("--no-bias already has no gyro bias walk")
    fparams = fusion_overrides(args.fusion)
    MAG_CALIBRATED = not args.uncalibrated
    ERROR_METRIC = "inclination" if args.uncalibrated else "total"
    ESTIMATOR_SETTINGS = "library" if args.library_defaults else "service"
    RECOVERY = not args.no_recovery
    n = args.imus
    print(f"# fusion gain: {args.seeds} seeds, {args.scenario} {args.duration:g} s, {n} IMUs, "
          f"estimator {args.method}{' 6D' if args.no_mag else ' 9D'} ({ESTIMATOR_SETTINGS} settings: "
          f"{_settings_text(args.method)}), mags {'uncalibrated (inclination RMSE)' if args.uncalibrated else 'calibrated'}, "
          f"RMSE after {SETTLE_S:g} s (deg)" + (f"; fusion {', '.join(args.fusion)}" if args.fusion else ""))
    hdr = f"{'seed':>4} {'fused':>7} " + " ".join(f"{'imu' + str(k):>7}" for k in range(n)) + \
        f" {'output':>7} {'ratio':>6} {'excl':>4} {'us/ep':>6}   calm-phase fused / single (share)"
    print(hdr)
    settings = {name: globals()[name] for name in _SETTINGS}
    job = functools.partial(_board, scenario=args.scenario, duration_s=args.duration, n=n,
                            noise="no-bias" if args.no_bias else "no-gyro-walk" if args.no_gyro_walk else "",
                            params=fparams, method=args.method, use_mag=not args.no_mag)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    rows = []
    # each board is its own deterministic simulation: the rows do not depend on --jobs, and come in seed order
    with contextlib.ExitStack() as stack:
        if args.jobs > 1:
            pool = stack.enter_context(ProcessPoolExecutor(args.jobs, initializer=_set_settings,
                                                           initargs=(settings,)))
            results = pool.map(job, seeds)
        else:
            results = map(job, seeds)
        for seed, (row, line) in zip(seeds, results):
            rows.append(row)
            print(f"{seed:>4} {line}")
            sys.stdout.flush()
    F = np.array([r[0] for r in rows])
    S = np.array([r[1] for r in rows])
    O = np.array([r[2] for r in rows])
    worse = int(np.sum(F > S.max(axis=1)))
    Sm = S.mean(axis=1)
    lo, hi = ratio_interval(F, Sm)
    print(f"mean fused {F.mean():.3f} deg, mean single {S.mean():.3f} deg, ratio {F.mean() / S.mean():.3f} "
          f"(95 % interval over boards {lo:.3f}-{hi:.3f}; target <= 0.8); output level {O.mean():.3f} deg "
          f"({O.mean() / S.mean():.3f}); "
          f"seeds worse than the worse single IMU: {worse} (target 0); exclusions: "
          f"{sum(r[3] for r in rows)}; pipeline core CPU {np.mean([r[4] for r in rows]):.1f} us/epoch")
    if len(rows) >= 40:
        # the spread of 20-board runs (issue 6's minimum), each block's ratio as --seeds 20 would print it
        blocks = [f"{F[i:i + 20].mean() / Sm[i:i + 20].mean():.3f}" for i in range(0, len(rows) - 19, 20)]
        print(f"blocks of 20 boards from seed {args.first_seed}: ratios {', '.join(blocks)}; output level worse "
              f"than the worse single IMU on {int(np.sum(O > S.max(axis=1)))} boards")
    CF = np.array([r[5] for r in rows])
    CS = np.array([r[6] for r in rows])
    print(f"calm phases (true |a| (0.25 s mean) < 0.3 m/s² over the last second: hover, rest): mean fused {np.nanmean(CF):.3f} "
          f"deg, mean single {np.nanmean(CS):.3f} deg, ratio {np.nanmean(CF) / np.nanmean(CS):.3f}")
    RF = np.array([r[7] for r in rows])
    RS = np.array([r[8] for r in rows])
    print(f"rest phases (on the ground, no vibration): mean fused {np.nanmean(RF):.3f} deg, mean single "
          f"{np.nanmean(RS):.3f} deg, ratio {np.nanmean(RF) / np.nanmean(RS):.3f}")
    if ERROR_METRIC == "total":
        def rest(tot: np.ndarray, inc: np.ndarray) -> np.ndarray:
            return np.sqrt(np.maximum(tot * tot - inc * inc, 0.0))
        FI, SI, OI = (np.array([r[k] for r in rows]) for k in (9, 10, 11))
        FR, SR, OR = rest(F, FI), rest(S, SI), rest(O, OI)
        print(f"components (inclination / the rest of the angle, sqrt(total^2 - inclination^2) per board, "
              f"mean): fused {FI.mean():.3f} / {FR.mean():.3f} deg, single {SI.mean():.3f} / {SR.mean():.3f} "
              f"(ratios {FI.mean() / SI.mean():.3f} / {FR.mean() / SR.mean():.3f}); output level "
              f"{OI.mean():.3f} / {OR.mean():.3f}")
    g, a = white_noise(args.first_seed, n, params=fparams)
    rg = g[0].mean() / g[1:].mean()
    ra = a[0].mean() / a[1:].mean()
    print(f"white noise at rest (static, seed {args.first_seed}): gyro virtual {g[0].mean():.5f} rad/s vs "
          f"one IMU {g[1:].mean():.5f} -> {rg:.3f}; accel virtual {a[0].mean():.4f} m/s^2 vs "
          f"{a[1:].mean():.4f} -> {ra:.3f} (target <= 0.75, ideal {1 / math.sqrt(n):.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
