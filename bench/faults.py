"""Fault detection and exclusion of the virtual IMU on the board simulator, against ground truth.

For every single-IMU fault kind of the simulator, on each IMU in turn and over several seeds of the
``flight`` profile (fault injected while airborne), measure:

* detection latency: fault onset → the faulty IMU is excluded and its weight is zero for the rest of
  the window (an unresolved two-IMU split that holds the healthy IMU counts; one that holds the
  faulty IMU does not); for the timeout (dropout) also in sample periods after the onset; for the
  bias ramp also from the moment the injected bias reaches the gyro gate (2 °/s); targets: the timeout
  within 5 sample periods, every other kind within 1 s of the onset (a line after the table names the
  kinds whose largest latency misses it);
* wrong exclusions: the healthy IMU excluded as the culprit, or any IMU excluded outside a fault
  window; wrong holds: an unresolved two-IMU split that set the healthy IMU aside for a while (the
  faulty one held alone until the attribution succeeded);
* a magnetic disturbance near one IMU (``mag_disturbance``: 30 µT fixed in its body frame) excludes
  that IMU's magnetometer alone (issue 6): its latency is the onset → that magnetometer excluded; a
  wrong exclusion is any whole IMU excluded, or a healthy magnetometer excluded without the disturbed
  one; a wrong hold is an unresolved split that set every magnetometer aside (no heading reference
  until the disturbed one is told apart; never the wrong one alone);
* attitude RMSE during the fault window of the estimator on the virtual IMU against the same estimator
  on the healthy IMU alone (target ratio <= 1.2); beside the largest ratio, "no fault": that board's
  ratio over the same window without the fault (the simulator's random streams are per IMU and per
  fault, so up to the onset it is the same run). Where one IMU is much better than the other, the
  virtual IMU is worse than the better one without any fault, and the exclusion, which hands the
  output to that IMU, lowers the ratio. (The virtual IMU's RMSE with the fault against its own without
  it says little: one IMU left loses what the average of two biased IMUs cancels.)

Then a long nominal run (default 30 simulated minutes of the flight profile: vibration, yaw turns,
translations with 30° tilts, lever arms): the number of exclusions (target 0).

    python bench/faults.py                       # full table + 1800 s nominal run
    python bench/faults.py --seeds 1 --nominal 120
    python bench/faults.py --rate 400            # the same at 2 x 400 Hz (AMG, ODR 400 Hz)
    python bench/faults.py --rate 400 --odr 100  # polled at 400 Hz, chips at 100 Hz (3 of 4 reads STALE)
    python bench/faults.py --uncalibrated        # mounts without magnetometer calibration
    python bench/faults.py --scenario static --kinds noise --nominal 0   # without vibration
    python bench/faults.py --fusion weight_cap_factor=1 --nominal 0      # equal weights (FusionParams overrides)
    python bench/faults.py --kinds gyro_bias_ramp --value gyro_bias_ramp=0.35 --nominal 0   # a faster ramp
    python bench/faults.py --kinds acc_bias_step --onset 34 --nominal 0   # during the landing (33-37 s)
"""
from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

# the tree this script is in, not whichever vimu_mav is installed (another worktree)
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import fusion_gain
from fusion_gain import attitude_rmse, fusion_overrides, run_session
from vimu_mav.samples import FaultReason, Health
from vimu_mav.sim import SimConfig

# (label, sim kind, VALUE): magnitudes as issue 6 states them, as vector norms over the three axes
KINDS = (
    ("stuck", "stuck", None),
    ("dropout", "dropout", None),
    ("noise x10", "noise", 10.0),
    ("gyro bias 5 dps", "gyro_bias_step", 5.0 / math.sqrt(3.0)),
    ("acc bias 1 mps2", "acc_bias_step", 1.0 / math.sqrt(3.0)),
    ("gyro ramp 0.35 dps/s", "gyro_bias_ramp", 0.2),
    ("i2c errors", "i2c_error", 1.0),
    ("saturation", "saturation", None),
    ("mag disturbance 30 uT", "mag_disturbance", 30.0),
)
#: kinds that set a magnetometer aside, not the whole IMU
MAG_KINDS = frozenset({"mag_disturbance"})
MAG_EXCLUDED = ": magnetometer excluded ("      # FusionEvent.text of a magnetometer's exclusion
T0, T1 = 15.0, 30.0
GATE_DPS = 2.0
LAT_TIMEOUT_PERIODS = 5.0   # issue 6: timeout within 5 sample periods ...
LAT_MAX_S = 1.0             # ... the other faults within 1 s


def latency(run, imu: int, t0: float, t1: float) -> float | None:
    """Fault onset → the faulty IMU is EXCLUDED (an unresolved hold counts) and its weight is zero for
    the rest of the window (s), or None. Both: an IMU that delivers nothing has weight zero in its
    epochs from the first missing sample on, before the timeout excludes it."""
    t_x = next((e.t_us * 1e-6 for e in run.events
                if e.imu == imu and e.new == Health.EXCLUDED and t0 <= e.t_us * 1e-6 < t1), None)
    if t_x is None:
        return None
    m = (run.t_s >= t0) & (run.t_s < t1)
    w = run.weights[m, imu]
    t = run.t_s[m]
    nz = np.nonzero(w > 0.0)[0]
    if len(nz) == 0:
        t_w = float(t[0]) if len(t) else t0
    elif nz[-1] == len(w) - 1:
        return None
    else:
        t_w = float(t[nz[-1] + 1])
    return max(t_w, t_x) - t0


def mag_exclusions(run, t0: float, t1: float) -> list[tuple[float, int]]:
    """(time s, IMU) of every magnetometer exclusion in [t0, t1]."""
    return [(e.t_us * 1e-6, e.imu) for e in run.events
            if MAG_EXCLUDED in e.text and t0 <= e.t_us * 1e-6 <= t1]


def mag_latency(run, imu: int, t0: float, t1: float) -> float | None:
    """Fault onset → IMU ``imu``'s magnetometer excluded (s), or None."""
    return next((t - t0 for t, k in mag_exclusions(run, t0, t1) if k == imu), None)


def mag_false_exclusions(run, imu: int, t0: float, t1: float, readmit_s: float = 10.0) -> tuple[int, int]:
    """(wrong: any IMU excluded as a whole, a healthy magnetometer excluded in the window while the
    disturbed one is not, any magnetometer excluded outside it; holds: healthy magnetometers set aside
    together with the disturbed one, an unresolved split)."""
    wrong = sum(1 for e in run.events if e.new == Health.EXCLUDED and e.old != Health.EXCLUDED)
    held = 0
    inside = mag_exclusions(run, t0, t1 + readmit_s)
    faulty = [t for t, k in inside if k == imu]
    for t, k in mag_exclusions(run, 0.0, math.inf):
        if k == imu and t0 <= t <= t1 + readmit_s:
            continue
        if t0 <= t <= t1 and faulty and min(faulty) <= t + 0.05:
            held += 1        # set aside with (or after) the disturbed one: no heading reference for a while
        else:
            wrong += 1
    return wrong, held


def false_exclusions(run, imu: int | None, t0: float, t1: float, readmit_s: float = 10.0) -> tuple[int, int]:
    """(wrong attributions: the healthy IMU excluded as the culprit, or any IMU outside the fault
    window; wrong holds: an unresolved split that held the faulty IMU and set the healthy one aside)."""
    wrong, held = 0, 0
    for e in run.events:
        if e.new != Health.EXCLUDED:
            continue
        ts = e.t_us * 1e-6
        if imu is not None and e.imu == imu and t0 <= ts <= t1 + readmit_s:
            continue
        if e.reasons & FaultReason.UNRESOLVED and imu is not None and t0 <= ts <= t1:
            held += 1
        elif e.old != Health.EXCLUDED or not e.reasons & FaultReason.UNRESOLVED:
            wrong += 1
    return wrong, held


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--imus", type=int, default=2)
    ap.add_argument("--nominal", type=float, default=1800.0, help="seconds of nominal flight (0: skip)")
    ap.add_argument("--scenario", default="flight")
    ap.add_argument("--kinds", default="",
                    help="comma-separated simulator fault kinds to run (default: all), e.g. noise,gyro_bias_ramp")
    ap.add_argument("--rate", type=float, default=100.0,
                    help="board poll rate per IMU, Hz (above 100 Hz the chips run AMG at that ODR)")
    ap.add_argument("--odr", type=float, default=None,
                    help="the chips' acc/gyr output rate, Hz (default: --rate above 100 Hz, else 100 Hz); "
                         "below --rate the board reads repeated (STALE) samples, e.g. --rate 400 --odr 100")
    ap.add_argument("--onset", type=float, default=T0,
                    help=f"fault onset, s (default {T0:g}; the fault lasts {T1 - T0:g} s or to the end), e.g. 35 in "
                         "the 40 s flight's landing (33-37 s)")
    ap.add_argument("--no-recovery", action="store_true", help="without the pipeline's LaneRecovery")
    ap.add_argument("--uncalibrated", action="store_true",
                    help="mounts without magnetometer calibration (raw hard/soft-iron errors in the fields, as "
                         "the service runs without a configured calibration)")
    ap.add_argument("--value", action="append", default=[], metavar="KIND=VALUE",
                    help="a fault kind's simulator VALUE instead of the table's (repeatable; per axis: °/s for "
                         "gyro_bias_step, °/s² for gyro_bias_ramp, m/s² for acc_bias_step; noise: a factor), e.g. "
                         "gyro_bias_ramp=0.35 (0.61 °/s² as a vector norm)")
    fusion_gain.add_fusion_option(ap)
    args = ap.parse_args(argv)
    t0, t1 = args.onset, args.onset + (T1 - T0)
    fparams = fusion_overrides(args.fusion)
    odr = args.odr if args.odr is not None else (args.rate if args.rate > 100.0 else None)
    rate = dict(rate_hz=args.rate, odr_hz=None if odr == 100.0 else odr)
    fusion_gain.RECOVERY = not args.no_recovery
    fusion_gain.MAG_CALIBRATED = not args.uncalibrated
    # an uncalibrated field corrupts any 9D estimator's heading: compare the inclination only
    fusion_gain.ERROR_METRIC = "inclination" if args.uncalibrated else "total"
    print(f"# fault table: {args.scenario} {args.duration:g} s, {args.imus} IMUs at {args.rate:g} Hz"
          f"{f' (chips at {odr or 100.0:g} Hz)' if (odr or 100.0) != args.rate else ''}, fault on IMU k in "
          f"[{t0:g}, {t1:g}) s, seeds 0..{args.seeds - 1}, every IMU in turn, mags "
          f"{'uncalibrated (RMSE: inclination)' if args.uncalibrated else 'calibrated (truth; RMSE: total angle)'}"
          + (f"; fusion {', '.join(args.fusion)}" if args.fusion else ""))
    print(f"{'fault':<22} {'runs':>4} {'detected':>8} {'lat mean s':>10} {'lat max s':>9} {'extra':>14} "
          f"{'wrong excl':>10} {'wrong hold':>10} {'RMSE fused':>10} {'RMSE healthy':>12} {'ratio max':>9} "
          f"{'no fault':>8}")
    ok_all = True
    late: list[str] = []                       # the kinds whose largest latency misses its target
    over_all: list[tuple[float, float]] = []   # (ratio, no-fault ratio) of the runs above 1.2
    no_fault_runs: dict[int, tuple[float, list[float]]] = {}

    def no_fault(seed: int) -> tuple[float, list[float]]:
        """(fused, [single k]) RMSE over the fault window of the same board without the fault."""
        if seed not in no_fault_runs:
            cfg = SimConfig(scenario=args.scenario, duration_s=args.duration, seed=seed, n_imu=args.imus, **rate)
            fused, singles, _ = attitude_rmse(run_session(cfg, fparams), settle_s=0.0, window=(t0, t1))
            no_fault_runs[seed] = (fused, singles)
        return no_fault_runs[seed]

    only = {k for k in args.kinds.split(",") if k}
    unknown = only - {k for _, k, _ in KINDS}
    if unknown:
        ap.error(f"--kinds: unknown {', '.join(sorted(unknown))}; accepted: {', '.join(k for _, k, _ in KINDS)}")
    kinds = [row for row in KINDS if not only or row[1] in only]
    values = {}
    for item in args.value:
        k, sep, v = item.partition("=")
        if not sep or k not in {kind for _, kind, val in KINDS if val is not None}:
            ap.error(f"--value {item!r}: expected KIND=VALUE for one of "
                     + ", ".join(kind for _, kind, val in KINDS if val is not None))
        try:
            values[k] = float(v)
        except ValueError:
            ap.error(f"--value {item!r}: {v!r} is not a number")
    kinds = [(f"{kind}={values[kind]:g}" if kind in values else label, kind, values.get(kind, value))
             for label, kind, value in kinds]
    for label, kind, value in (kinds if args.seeds > 0 else ()):   # --seeds 0: the nominal run only
        lats, extra, fe, fh, rf, rh, ratios, base = [], [], 0, 0, [], [], [], []
        n_runs = 0
        for seed in range(args.seeds):
            for imu in range(args.imus):
                spec = f"{imu}:{kind}:{t0:g}:{t1:g}" + ("" if value is None else f":{value:g}")
                cfg = SimConfig(scenario=args.scenario, duration_s=args.duration, seed=seed,
                                n_imu=args.imus, faults=(spec,), **rate)
                run = run_session(cfg, fparams)
                n_runs += 1
                mag = kind in MAG_KINDS
                lat = (mag_latency if mag else latency)(run, imu, t0, t1)
                lats.append(lat)
                w_, h_ = (mag_false_exclusions if mag else false_exclusions)(run, imu, t0, t1)
                fe += w_
                fh += h_
                fused, singles, _ = attitude_rmse(run, settle_s=0.0, window=(t0, t1))
                healthy = [singles[k] for k in range(args.imus) if k != imu]
                h = float(np.mean(healthy))
                rf.append(fused)
                rh.append(h)
                ratios.append(fused / h if h > 0 else math.nan)
                nf_fused, nf_singles = no_fault(seed)
                nf_h = float(np.mean([nf_singles[k] for k in range(args.imus) if k != imu]))
                base.append(nf_fused / nf_h if nf_h > 0 else math.nan)
                if lat is not None and kind == "dropout":
                    # latency in sample periods after the onset (the first sample not sent)
                    extra.append(lat * cfg.rate_hz)
                elif lat is not None and kind == "gyro_bias_ramp":
                    t_gate = GATE_DPS / (value * math.sqrt(3.0))
                    extra.append(lat - t_gate)
        det = [x for x in lats if x is not None]
        lat_s = f"{np.mean(det):10.3f} {np.max(det):9.3f}" if det else f"{'-':>10} {'-':>9}"
        if kind == "dropout" and extra:
            ex = f"{np.max(extra):.1f} periods"
        elif kind == "gyro_bias_ramp" and extra:
            ex = f"{np.max(extra):+.2f} s @gate"
        else:
            ex = ""
        print(f"{label:<22} {n_runs:>4} {len(det):>4}/{n_runs:<3} {lat_s} {ex:>14} {fe:>10} {fh:>10} "
              f"{np.mean(rf):10.3f} {np.mean(rh):12.3f} {np.nanmax(ratios):9.3f} "
              f"{base[int(np.nanargmax(ratios))]:8.3f}")
        over_all += [(r, b) for r, b in zip(ratios, base) if r > 1.2]
        sys.stdout.flush()
        ok_all &= len(det) == n_runs and fe == 0 and np.nanmax(ratios) <= 1.2
        # issue 6's latency targets: the timeout within LAT_TIMEOUT_PERIODS sample periods, the others
        # within LAT_MAX_S of the onset (a ramp's onset too: the bias is then zero)
        if det and kind == "dropout":
            if np.max(extra) > LAT_TIMEOUT_PERIODS:
                late.append(f"{label} {np.max(extra):.1f} periods")
        elif det and np.max(det) > LAT_MAX_S:
            late.append(f"{label} {np.max(det):.2f} s ({sum(x > LAT_MAX_S for x in det)} of {len(det)})")
    if args.seeds > 0:
        print(f"targets (all detected, no wrong exclusion, ratio <= 1.2): {'met' if ok_all else 'NOT met'}")
        print(f"latency targets (timeout <= {LAT_TIMEOUT_PERIODS:g} sample periods, the others <= {LAT_MAX_S:g} s "
              f"after the onset): " + (f"NOT met: {'; '.join(late)}" if late else "met"))
        if over_all:
            print(f"ratio above 1.2 on {len(over_all)} run(s); without the fault the same board's ratio over the window "
                  f"is higher on {sum(r <= b for r, b in over_all)} of them, above 1.2 on "
                  f"{sum(b > 1.2 for _, b in over_all)}")
    if args.nominal > 0:
        cfg = SimConfig(scenario=args.scenario, duration_s=args.nominal, seed=1234, n_imu=args.imus, **rate)
        run = run_session(cfg, fparams)
        ex = [e for e in run.events if e.new == Health.EXCLUDED]
        fused, singles, _ = attitude_rmse(run)
        print(f"nominal {args.scenario} {args.nominal:g} s (seed 1234, {args.imus} IMUs, vibration, lever "
              f"arms {np.round(run.truth['lever_m'], 3).tolist()} m): "
              f"{len(ex)} exclusions, {len(run.events)} events; RMSE fused {fused:.3f} deg, single "
              + ", ".join(f"{x:.3f}" for x in singles) + f"; {run.push_cpu_s / len(run.t_s) * 1e6:.1f} us/epoch; "
              f"peak spectral noise-floor ratio gyro {run.floor_peak[0]:.2f}, accel {run.floor_peak[1]:.2f} "
              "(the noise test's gate: 10); peak consistency statistic (residual / gate) gyro "
              f"{run.gate_peak[0]:.2f}, slow gyro {run.gate_peak[1]:.2f}, accel {run.gate_peak[2]:.2f} (a gate "
              "fires once the excess over 1 persists)")
        for e in run.events[:10]:
            print("   ", round(e.t_us * 1e-6, 2), e.text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
