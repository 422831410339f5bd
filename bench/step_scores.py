"""The step test behind ``fusion.attr_hold_step_ratio``: what it scores where a split's hold is chosen on
the simulator, and how a real IMU's own series scores on real motion (BROAD).

A split that the references cannot attribute yet holds one IMU alone. The step test
(:mod:`vimu_mav.stepcheck`) scores each IMU's own series at the epoch where the disagreement stepped:
the squared innovations of an AR(4) model fitted on the 0.8 s before, χ²-like (about 6 for a healthy
IMU on three channels), and the hold goes to the smaller score when the larger is at least
``attr_hold_step_min`` and ``attr_hold_step_ratio`` × the smaller.

1. Simulator (default): for each fault kind and onset, seeds 0..N−1, the fault on each IMU in turn,
   every hold choice (``TwoImuAttribution._choose_held``) records the two scores; printed per case
   (the last choice of a run, the one that holds) with the faulty IMU's score over the healthy one's,
   and a summary: decisive right / decisive wrong / not decisive, the smallest ratio on the faulty
   IMU's side, the largest healthy score.
2. ``--broad``: the real IMU of the three BROAD trials (myon aktos-t, hand-held, block-averaged to
   ``--rate`` Hz as the board would sample it): at every 5th epoch, its own score as if a step were
   there (the healthy case) and with a step of 1 m/s² (accelerometer; 5 °/s gyro) added from that
   epoch on (the faulty case, the same direction as the simulator's: 1/√3 on each axis). Printed:
   quantiles of each, the χ²(6) quantiles beside them, and how often the faulty score would decide
   right, wrong, or not at all against the healthy score of the same epoch (two IMUs on one rigid
   board share the motion; their own noise is not in this pairing) and of an unrelated epoch (as if
   each IMU's surprises were its own: the worse case). One real IMU: there is no second chip.

    python bench/step_scores.py                             # acc steps, onsets 15, 28, 34, 35, 4 boards
    python bench/step_scores.py --kinds gyro_bias_step --seeds 12
    python bench/step_scores.py --broad [--rate 100]
"""
from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

# the tree this script is in, not whichever vimu_mav is installed (another worktree)
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from fusion_gain import run_session
from vimu_mav.attribution import ACC_LSB_MPS2, GYR_LSB_RADS, TwoImuAttribution
from vimu_mav.fusion import FusionParams
from vimu_mav.sim import SimConfig
from vimu_mav.stepcheck import innovation_score

BROAD = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data", "broad")
CHI2_6 = {0.001: 0.381, 0.01: 0.872, 0.1: 2.204, 0.5: 5.348, 0.9: 10.645, 0.99: 16.812, 0.999: 22.458}  # χ²(6)


def decide(faulty: float, healthy: float, p: FusionParams) -> str:
    hi, lo = max(faulty, healthy), min(faulty, healthy)
    if not (hi >= p.attr_hold_step_min and hi >= p.attr_hold_step_ratio * lo):
        return "undecided"
    return "right" if faulty > healthy else "wrong"


def simulated(args: argparse.Namespace, p: FusionParams) -> None:
    seen: list[list[float] | None] = []
    plain = TwoImuAttribution._choose_held

    def recording(self, pair, kind):
        sc = self._step_scores(pair, kind)
        seen.append(None if sc is None else [sc[0] if pair[0].k == 0 else sc[1],
                                             sc[1] if pair[0].k == 0 else sc[0]])
        return plain(self, pair, kind)

    TwoImuAttribution._choose_held = recording
    value = {"acc_bias_step": 1 / math.sqrt(3), "gyro_bias_step": 5 / math.sqrt(3)}
    for kind in args.kinds.split(","):
        tally = {"right": 0, "wrong": 0, "undecided": 0, "no hold": 0, "no scores": 0}
        ratios: list[float] = []
        healthy_max = 0.0
        print(f"# {kind}, {args.scenario} {args.duration:g} s, onsets {args.onsets}, seeds 0..{args.seeds - 1}, "
              f"attr_hold_step_min {p.attr_hold_step_min:g}, attr_hold_step_ratio {p.attr_hold_step_ratio:g}")
        print(f"{'onset':>5} {'seed':>4} {'faulty':>6} {'score faulty':>12} {'healthy':>9} {'ratio':>9}  decision")
        for onset in (float(x) for x in args.onsets.split(",")):
            for seed in range(args.seeds):
                for imu in range(2):
                    seen.clear()
                    cfg = SimConfig(scenario=args.scenario, duration_s=args.duration, seed=seed, n_imu=2,
                                    faults=(f"{imu}:{kind}:{onset:g}:{onset + 15:g}:{value[kind]:g}",))
                    run_session(cfg, p)
                    if not seen:
                        tally["no hold"] += 1
                        continue
                    sc = seen[-1]
                    if sc is None:
                        tally["no scores"] += 1
                        continue
                    f, h = sc[imu], sc[1 - imu]
                    d = decide(f, h, p)
                    tally[d] += 1
                    ratios.append(f / max(h, 1e-12))
                    healthy_max = max(healthy_max, h)
                    print(f"{onset:>5g} {seed:>4} {'IMU%d' % (imu + 1):>6} {f:>12.1f} {h:>9.1f} {f / max(h, 1e-12):>9.1f}  {d}")
        print(f"{kind}: " + ", ".join(f"{k} {v}" for k, v in tally.items())
              + (f"; faulty/healthy at least {min(ratios):.3g}, healthy score at most {healthy_max:.1f}"
                 if ratios else ""))


def broad(args: argparse.Namespace, p: FusionParams) -> None:
    from broad import load
    order = p.attr_step_order
    n_fit = int(round(p.attr_step_fit_s * args.rate))
    rng = np.random.default_rng(0)
    for name, sl, size, floor in (("accelerometer, 1 m/s²", slice(3, 6), 1.0, ACC_LSB_MPS2 ** 2 / 12),
                                  ("gyro, 5 °/s", slice(0, 3), math.radians(5.0), GYR_LSB_RADS ** 2 / 12)):
        healthy: list[float] = []
        faulty: list[float] = []
        for f in sorted(os.listdir(BROAD)):
            if not f.endswith(".npz"):
                continue
            gyr, acc, _, _, _, _ = load(os.path.join(BROAD, f), args.rate)
            y = np.hstack([gyr, acc])[:, sl]
            step = np.full(3, size / math.sqrt(3.0))
            for k in range(n_fit + order, len(y) - 2, 5):
                healthy.append(innovation_score(y, k, n_fit, order, floor))
                z = y[k - n_fit:k + 2].copy()
                z[n_fit:] += step
                faulty.append(innovation_score(z, n_fit, n_fit, order, floor))
        h, fa = np.array(healthy), np.array(faulty)
        print(f"# BROAD, 3 trials at {args.rate:g} Hz, {name}: {len(h)} epochs")
        print(f"{'quantile':>8} {'healthy':>9} {'chi2(6)':>8} {'faulty':>9}")
        for q in (0.001, 0.01, 0.1, 0.5, 0.9, 0.99, 0.999):
            print(f"{q:>8g} {np.quantile(h, q):>9.1f} {CHI2_6.get(q, math.nan):>8.2f} {np.quantile(fa, q):>9.1f}")
        print(f"{'max':>8} {h.max():>9.1f} {'':>8} {fa.max():>9.1f}")
        # the faulty score against the healthy one at the same epoch (two IMUs on one rigid board see the
        # same motion), and against the healthy score at an unrelated epoch (as if the two IMUs' own
        # surprises were independent: the worse case)
        j = rng.permutation(len(h))
        for what, other in (("the same epoch", h), ("another epoch", h[j])):
            out = [decide(x, w, p) for x, w in zip(fa, other)]
            print(f"pairs, the healthy score at {what}: "
                  + ", ".join(f"{k} {out.count(k) / len(out):.2%}" for k in ("right", "wrong", "undecided")))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kinds", default="acc_bias_step")
    ap.add_argument("--onsets", default="15,28,34,35")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--scenario", default="flight")
    ap.add_argument("--broad", action="store_true", help="the real IMU of BROAD instead of the simulator")
    ap.add_argument("--rate", type=float, default=100.0, help="--broad: sampling rate, Hz")
    ap.add_argument("--fusion", action="append", default=[], metavar="NAME=VALUE",
                    help="a FusionParams field, e.g. attr_hold_step_ratio=4")
    args = ap.parse_args()
    kw = {}
    for item in args.fusion:
        k, v = item.split("=", 1)
        kw[k] = type(getattr(FusionParams(), k))(float(v)) if k != "attr_step_order" else int(v)
    p = FusionParams(**kw)
    if args.broad:
        broad(args, p)
    else:
        simulated(args, p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
