"""A second fault while one IMU is out: the virtual IMU against ground truth, with and without the fallback.

Two IMUs. The first fault (bench/faults.py's kinds and magnitudes) hits IMU A from 11 to 13.5 s and
excludes it. The second hits IMU B, the last one in use, from 12.5 to 14.5 s, with what the last IMU is
never excluded for: a reading pinned at full range (saturation), frozen (stuck), or none (dropout). IMU A
is still excluded then (its re-admission needs 10 s clean). Over [12.5, 20) s the script prints, per pair
of kinds, the attitude RMSE of the estimator on the virtual IMU (over the epochs with an output) and the
share of epochs that had one. It prints them with the fallback (``FusionParams.fallback``: when no IMU
in use has a reading with motion in it, pinned, frozen or none, an excluded IMU that has one is used
alone, flagged degraded; a frozen one counts at once against a spare whose gyro is not in doubt, else
where the spare's rate is 20 °/s from it) and without it (``fallback=false``: the last IMU's reading is
used whatever it is, and an epoch with only excluded IMUs has no output). For reference it prints IMU A alone through the same
estimator (the spare, fault included).

    python bench/double_faults.py              # flight, 3 boards, each IMU first in turn
    python bench/double_faults.py --seeds 6 --scenario hover
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from fusion_gain import _decl_quat, _qmul_rows, quat_angle_deg, run_session
from faults import KINDS
from vimu_mav.fusion import FusionParams
from vimu_mav.sim import SimConfig

FIRST = ("gyro_bias_step", "acc_bias_step", "noise")
SECOND = ("saturation", "stuck", "dropout")
A0, A1, B0, B1 = 11.0, 13.5, 12.5, 14.5
WINDOW = (12.5, 20.0)


def _spec(imu: int, kind: str, t0: float, t1: float) -> str:
    value = {k: v for _, k, v in KINDS}[kind]
    return f"{imu}:{kind}:{t0:g}:{t1:g}" + ("" if value is None else f":{value:g}")


def _window_errors(run, imu_alone: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Errors (deg) of the virtual IMU's estimate and of IMU ``imu_alone``'s own over the window, and the
    number of epochs of the window that had an output."""
    m = (run.t_s >= WINDOW[0]) & (run.t_s < WINDOW[1])
    qd = _decl_quat(run.truth)
    fused = quat_angle_deg(_qmul_rows(qd, run.q_fused[m]), run.q_true[m])
    qs = run.q_single[imu_alone][m]
    ok = np.isfinite(qs[:, 0])
    alone = quat_angle_deg(_qmul_rows(qd, qs[ok]), run.q_true[m][ok])
    return fused, alone, int(m.sum())


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if len(x) else float("nan")


def parser(doc: str) -> argparse.ArgumentParser:
    """The options of the two-fault benches (this one, timeout_challenge.py): boards, profile, length."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--scenario", default="flight")
    ap.add_argument("--duration", type=float, default=20.0)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser(__doc__).parse_args(argv)
    on, off = FusionParams(), dataclasses.replace(FusionParams(), fallback=False)
    # epochs a run without any fault has in the window (the output share's denominator)
    full = {}
    for seed in range(args.seeds):
        r = run_session(SimConfig(scenario=args.scenario, duration_s=args.duration, seed=seed))
        full[seed] = int(((r.t_s >= WINDOW[0]) & (r.t_s < WINDOW[1])).sum())
    print(f"# second fault: {args.scenario} {args.duration:g} s, 2 IMUs, seeds 0..{args.seeds - 1}; first fault on "
          f"IMU A [{A0:g}, {A1:g}) s, second on IMU B [{B0:g}, {B1:g}) s; RMSE over [{WINDOW[0]:g}, {WINDOW[1]:g}) s")
    print(f"{'first (A)':<16} {'second (B)':<11} {'runs':>4}   {'fallback: RMSE':>14} {'max':>7} {'output':>6}   "
          f"{'without: RMSE':>13} {'max':>7} {'output':>6}   {'A alone':>7}")
    for first in FIRST:
        for second in SECOND:
            res = {True: ([], [], []), False: ([], [], [])}
            alone = []
            for seed in range(args.seeds):
                for a in (0, 1):
                    faults = (_spec(a, first, A0, A1), _spec(1 - a, second, B0, B1))
                    cfg = SimConfig(scenario=args.scenario, duration_s=args.duration, seed=seed, faults=faults)
                    for fb, params in ((True, on), (False, off)):
                        f, al, n = _window_errors(run_session(cfg, params), a)
                        res[fb][0].append(rms(f))
                        res[fb][1].append(float(f.max()) if len(f) else float("nan"))
                        res[fb][2].append(n / full[seed])
                    alone.append(rms(al))
            cols = []
            for fb in (True, False):
                r, mx, share = res[fb]
                cols.append(f"{np.nanmean(r):14.2f} {np.nanmax(mx):7.1f} {np.mean(share):6.2f}")
            print(f"{first:<16} {second:<11} {len(alone):>4}   {cols[0]}   {cols[1]:>28}   {np.mean(alone):7.2f}")
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
