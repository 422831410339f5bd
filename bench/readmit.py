"""The virtual IMU after a faulty IMU comes back: accuracy once it is re-admitted, against ground truth.

For each fault kind (issue 6's, on each IMU in turn, several boards of the ``flight`` profile), the fault
lasts from 15 to 25 s; the IMU is excluded, clean again, re-admitted after ``readmit_s`` (10 s) with its
weight ramped in (at 36-44 s). Over the window after that (default 45 s to the end of a 100 s run) it prints the
attitude RMSE of the estimator on the virtual IMU against the same board without the fault, and against
the better of its IMUs alone (each through the same estimator): what the re-admission leaves. bench/faults.py
measures the fault itself (its runs end before any re-admission).

    python bench/readmit.py                    # 3 boards, 100 s
    python bench/readmit.py --seeds 6 --scenario hover
    python bench/readmit.py --kinds acc_bias_step --seeds 6
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import fusion_gain
from fusion_gain import attitude_rmse, fusion_overrides, run_session
from faults import KINDS
from vimu_mav.samples import Health
from vimu_mav.sim import SimConfig

T0, T1 = 15.0, 25.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=100.0)
    ap.add_argument("--after", type=float, default=45.0, help="start of the window (s): after the re-admission")
    ap.add_argument("--imus", type=int, default=2)
    ap.add_argument("--scenario", default="flight")
    ap.add_argument("--kinds", default="stuck,noise,gyro_bias_step,acc_bias_step",
                    help="comma-separated simulator fault kinds (bench/faults.py's magnitudes)")
    fusion_gain.add_fusion_option(ap)
    args = ap.parse_args(argv)
    fparams = fusion_overrides(args.fusion)
    rows = {kind: (label, value) for label, kind, value in KINDS}
    kinds = [k for k in args.kinds.split(",") if k]
    bad = [k for k in kinds if k not in rows]
    if bad:
        ap.error(f"--kinds: unknown {', '.join(bad)}; accepted: {', '.join(rows)}")
    win = (args.after, args.duration)
    print(f"# re-admission: {args.scenario} {args.duration:g} s, {args.imus} IMUs, "
          f"fault on IMU k in [{T0:g}, {T1:g}) s, seeds 0..{args.seeds - 1}; RMSE over [{win[0]:g}, {win[1]:g}) s"
          + (f"; fusion {', '.join(args.fusion)}" if args.fusion else ""))
    print(f"{'fault':<22} {'runs':>4} {'re-admitted':>11} {'at s':>9} {'RMSE fused':>10} {'no fault':>8} "
          f"{'ratio mean':>10} {'ratio max':>9} {'/ better IMU mean':>17} {'max':>6}")
    base = {}
    for seed in range(args.seeds):
        cfg = SimConfig(scenario=args.scenario, duration_s=args.duration, seed=seed, n_imu=args.imus)
        base[seed] = attitude_rmse(run_session(cfg, fparams), settle_s=0.0, window=win)
    for kind in kinds:
        label, value = rows[kind]
        fused, nf, r_nf, r_best, back, n = [], [], [], [], [], 0
        for seed in range(args.seeds):
            for imu in range(args.imus):
                spec = f"{imu}:{kind}:{T0:g}:{T1:g}" + ("" if value is None else f":{value:g}")
                cfg = SimConfig(scenario=args.scenario, duration_s=args.duration, seed=seed, n_imu=args.imus,
                                faults=(spec,))
                run = run_session(cfg, fparams)
                n += 1
                back += [e.t_us * 1e-6 for e in run.events
                         if e.imu == imu and e.new == Health.HEALTHY and e.old == Health.READMITTING][:1]
                f, singles, _ = attitude_rmse(run, settle_s=0.0, window=win)
                fused.append(f)
                nf.append(base[seed][0])
                r_nf.append(f / base[seed][0])
                r_best.append(f / min(singles))
        at = f"{min(back):4.1f}-{max(back):4.1f}" if back else "-"
        print(f"{label:<22} {n:>4} {len(back):>7}/{n:<3} {at:>9} {np.mean(fused):10.3f} {np.mean(nf):8.3f} "
              f"{np.mean(r_nf):10.3f} "
              f"{np.max(r_nf):9.3f} {np.mean(r_best):17.3f} {np.max(r_best):6.3f}")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
