"""A fault while the other IMU is back from a timeout (or I²C errors): the virtual IMU against ground truth,
with and without the challenge.

Two IMUs. IMU A drops out from 10 to 10.4 s: it is excluded for the timeout and delivers again
(``--exclusion i2c``: its bus fails 90 % of the reads instead, it is excluded for the I²C errors, and it
may take over once the burst has leaked away, about 2 s later). From 11 s to the end a fault
(bench/faults.py's kinds and magnitudes) hits one of them:

* **on B**, the last IMU in use. The last IMU is never excluded for evidence, and A's re-admission needs
  10 s of agreement with it: without the challenge the output follows the faulty B. With it
  (``FusionParams.timeout_challenge``) A, excluded for a timeout alone, is attributed against B as a
  two-IMU disagreement, and B excluded with A restored when B is at fault;
* **on A**, the one back from the timeout: the challenge must keep B, and A out.

Over [11, 20) s the script prints, per case and kind, the attitude RMSE of the estimator on the virtual
IMU and its largest error, with the challenge and without it (``timeout_challenge=false``), the share
of the window's epochs in which the healthy IMU had weight, and for reference the same fault without
the timeout (both IMUs there all along: the two-IMU attribution as bench/faults.py measures it).

    python bench/timeout_challenge.py              # flight, 3 boards, each IMU as A in turn
    python bench/timeout_challenge.py --seeds 6 --scenario hover
    python bench/timeout_challenge.py --exclusion i2c --duration 30
"""
from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from double_faults import _spec, parser, rms
from fusion_gain import _decl_quat, _qmul_rows, quat_angle_deg, run_session
from vimu_mav.fusion import FusionParams
from vimu_mav.sim import SimConfig

FAULTS = ("gyro_bias_step", "acc_bias_step", "noise", "gyro_bias_ramp")
DROP = (10.0, 10.4)
F0 = 11.0
WINDOW = (11.0, 20.0)


def _errors(run, healthy: int) -> tuple[np.ndarray, float]:
    """Errors (deg) over the window of the virtual IMU's estimate, and the share of the window's epochs in
    which the healthy IMU had weight."""
    m = (run.t_s >= WINDOW[0]) & (run.t_s < WINDOW[1])
    qd = _decl_quat(run.truth)
    fused = quat_angle_deg(_qmul_rows(qd, run.q_fused[m]), run.q_true[m])
    used = float(np.mean(run.weights[m][:, healthy] > 0.0)) if m.any() else float("nan")
    return fused, used


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--exclusion", choices=("timeout", "i2c"), default="timeout",
                    help="what takes IMU A out over [10, 10.4) s: a dropout, or I2C errors on 90 %% of the reads")
    args = ap.parse_args(argv)
    out = (f"dropout:{DROP[0]:g}:{DROP[1]:g}" if args.exclusion == "timeout"
           else f"i2c_error:{DROP[0]:g}:{DROP[1]:g}:0.9")
    on, off = FusionParams(), dataclasses.replace(FusionParams(), timeout_challenge=False)
    print(f"# {args.exclusion}, then a fault: {args.scenario} {args.duration:g} s, 2 IMUs, seeds 0..{args.seeds - 1}, "
          f"each IMU as A in turn; A {out.split(':')[0]} [{DROP[0]:g}, {DROP[1]:g}) s, the fault from {F0:g} s; "
          f"RMSE over [{WINDOW[0]:g}, {WINDOW[1]:g}) s")
    print(f"{'fault on':<8} {'kind':<16} {'runs':>4}   {'challenge: RMSE':>15} {'max':>6} {'used':>5}   "
          f"{'without: RMSE':>13} {'max':>6} {'used':>5}   {'no ' + args.exclusion:>10}")
    for on_last in (True, False):
        for kind in FAULTS:
            res = {True: ([], [], []), False: ([], [], [])}
            ref = []
            for seed in range(args.seeds):
                for a in (0, 1):
                    b = 1 - a
                    bad, healthy = (b, a) if on_last else (a, b)
                    fault = _spec(bad, kind, F0, args.duration)
                    cfg = SimConfig(scenario=args.scenario, duration_s=args.duration, seed=seed,
                                    faults=(f"{a}:{out}", fault))
                    for ch, params in ((True, on), (False, off)):
                        f, used = _errors(run_session(cfg, params), healthy)
                        res[ch][0].append(rms(f))
                        res[ch][1].append(float(f.max()) if len(f) else float("nan"))
                        res[ch][2].append(used)
                    ref.append(rms(_errors(run_session(dataclasses.replace(cfg, faults=(fault,))), healthy)[0]))
            cols = []
            for ch in (True, False):
                r, mx, used = res[ch]
                cols.append(f"{np.nanmean(r):15.2f} {np.nanmax(mx):6.1f} {np.mean(used):5.2f}")
            where = "B (last)" if on_last else "A (back)"
            print(f"{where:<8} {kind:<16} {len(ref):>4}   {cols[0]}   {cols[1]:>26}   {np.mean(ref):10.2f}")
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
