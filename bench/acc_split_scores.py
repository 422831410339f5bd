"""What the linear-acceleration scores said where the vertical mean attributed an accelerometer split in
motion (the margin behind ``fusion.attr_lin_veto_ratio``), and how much the boards change their vertical
speed (the premise of ``fusion.attr_max_dv_down_mps``).

Two IMUs whose accelerometers disagree in motion are attributed (after ``attr_min_dyn_s``) by each one's
mean vertical NED acceleration since the onset, |Δv_down| / T: the common linear acceleration averages
out of it, a bias does not. A common vertical manoeuvre longer than the observation, a landing's
deceleration, does not average out either. The hold of the split goes by another statistic, each IMU's
mean NED linear acceleration scored against what the fused one looked like before
(``TwoImuAttribution._lin_scores``: larger = the likelier culprit). The veto stops the vertical mean's
attribution where the scores name the other IMU ``attr_lin_veto_ratio`` × or more.

Per run (the simulator's ``acc_bias_step`` of ``bench/faults.py``, 1 m/s² as a vector norm from 15 s,
on each IMU in turn, seeds 0..N−1) this records, on every epoch where the vertical mean designates an
IMU (its separation and ratio met), the ratio of the other IMU's score to the designated one's, and
splits those epochs into right (the faulty IMU designated) and wrong (the healthy one). It then prints
the largest ratio on right designations (the veto must stay above it) and the smallest on wrong ones
(it must stay below), with the runs' exclusions, by default with the veto and the bound
``attr_max_dv_down_mps`` off (0) so that every designation is seen. First it prints the premise of that
bound: the largest change of vertical speed these boards make within 2-10 s.

    python bench/acc_split_scores.py                        # flight, 20 s (a landing at 13.5-17 s)
    python bench/acc_split_scores.py --duration 40 --scenario hover
    python bench/acc_split_scores.py --veto 4               # with the default veto: what it let through
    python bench/acc_split_scores.py --duration 40 --seeds 24 --dv 3 --veto 4   # the defaults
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
from vimu_mav.attribution import TwoImuAttribution
from vimu_mav.fusion import FusionParams
from vimu_mav.motion import make_motion
from vimu_mav.samples import Health
from vimu_mav.sim import SimConfig


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=24)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--scenario", default="flight")
    ap.add_argument("--veto", type=float, default=0.0, help="attr_lin_veto_ratio (0: off)")
    ap.add_argument("--dv", type=float, default=0.0, help="attr_max_dv_down_mps (0: off)")
    args = ap.parse_args()

    seen: list[tuple[int, float]] = []     # (designated IMU, other's score / designated's)
    plain = TwoImuAttribution._lin_against

    def recording(self, pair, kind, hi):
        sc = self._lin_scores(pair, kind)
        if sc is not None:
            seen.append((pair[hi].k, sc[1 - hi] / max(sc[hi], 1e-12)))
        return plain(self, pair, kind, hi)

    TwoImuAttribution._lin_against = recording
    # the premise of attr_max_dv_down_mps: how much these boards change their vertical speed
    dv = {w: 0.0 for w in (2.0, 4.0, 6.0, 10.0)}
    for seed in range(args.seeds):
        t = np.arange(0.0, args.duration, 0.05)
        v = make_motion(args.scenario, args.duration, seed).eval(t).vel_ned_mps[:, 2]
        for w in dv:
            for lag in range(1, min(int(round(w / 0.05)), len(v) - 1) + 1):
                dv[w] = max(dv[w], float(np.max(np.abs(v[lag:] - v[:-lag]))))
    print(f"# largest change of vertical speed within a window, {args.seeds} boards: "
          + ", ".join(f"{x:.2f} m/s in {w:g} s" for w, x in dv.items())
          + f" (attr_max_dv_down_mps {FusionParams().attr_max_dv_down_mps:g})")
    params = FusionParams(attr_lin_veto_ratio=args.veto, attr_max_dv_down_mps=args.dv)
    right: list[float] = []
    wrong: list[float] = []
    n_wrong_runs = n_wrong_excl = 0
    print(f"# {args.scenario} {args.duration:g} s, acc_bias_step 1 m/s² from 15 s, seeds 0..{args.seeds - 1}, "
          f"attr_lin_veto_ratio={args.veto:g}, attr_max_dv_down_mps={args.dv:g}")
    print(f"{'seed':>4} {'faulty':>6} {'right n':>7} {'max':>8} {'wrong n':>7} {'min':>8}  exclusions")
    for seed in range(args.seeds):
        for imu in range(2):
            seen.clear()
            cfg = SimConfig(scenario=args.scenario, duration_s=args.duration, seed=seed, n_imu=2,
                            faults=(f"{imu}:acc_bias_step:15:30:{1 / math.sqrt(3):g}",))
            run = run_session(cfg, params)
            r = [x for k, x in seen if k == imu]
            w = [x for k, x in seen if k != imu]
            right += r
            wrong += w
            n_wrong_runs += bool(w)
            ex = [(e.t_us * 1e-6, e.imu) for e in run.events if e.new == Health.EXCLUDED]
            n_wrong_excl += any(k != imu for _, k in ex)
            print(f"{seed:>4} {'IMU%d' % (imu + 1):>6} {len(r):>7} {max(r) if r else math.nan:>8.3g} "
                  f"{len(w):>7} {min(w) if w else math.nan:>8.3g}  "
                  + ", ".join(f"IMU{k + 1} {t:.2f} s" for t, k in ex))
    print(f"right designations: {len(right)} epochs, the other IMU's score at most "
          f"{max(right) if right else math.nan:.3g} x the designated one's")
    print(f"wrong designations: {len(wrong)} epochs on {n_wrong_runs} runs, the other IMU's score at least "
          f"{min(wrong) if wrong else math.nan:.3g} x; runs with the healthy IMU excluded: {n_wrong_excl}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
