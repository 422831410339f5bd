"""Random combinations of faults through the service's core: does anything raise, stall or diverge?

Each case draws a board (2, 3 or 4 IMUs; flight, hover or static; a seed), one to three faults of any
simulator kind (link kinds and board resets included) at random times and magnitudes, and a fusion
level, and runs 30 s through :class:`vimu_mav.pipeline.Pipeline` with the service's settings
(bench/fusion_gain.py). It prints one line per case: the faults, the epochs emitted, the attitude RMSE
after 5 s of the virtual IMU and of each IMU alone, and whether the run raised or gave a non-finite
attitude. Across a board reset the truth is looked up in the new boot's rounds, at the time the decoder
re-based (``fusion_gain.decode_with_boots``), and the 5 s are carried on across it by the true time. The
last line counts the cases that raised or gave non-finite attitudes; the exit status is 1 if any did.

    python bench/fault_combos.py                  # 30 cases from seed 0
    python bench/fault_combos.py --seed 1 --cases 40
"""
from __future__ import annotations

import argparse
import math
import os
import random
import sys
import traceback

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from fusion_gain import attitude_rmse, fusion_overrides, run_session
from vimu_mav.sim import FAULT_KINDS, LINK_KINDS, SimConfig

#: VALUE ranges drawn per kind (the kinds without one take the simulator's default)
VALUES = {"noise": (2.0, 50.0), "gyro_bias_step": (0.5, 20.0), "acc_bias_step": (0.2, 3.0),
          "gyro_bias_ramp": (0.05, 1.0), "i2c_error": (0.1, 1.0), "calib_drop": (0.0, 2.0),
          "mag_disturbance": (5.0, 80.0), "corrupt": (1.0, 3.0), "truncate": (0.05, 0.5), "drop": (0.05, 0.5),
          "duplicate": (0.05, 0.5)}


def draw(rng: random.Random) -> tuple[SimConfig, str]:
    n = rng.choice([2, 2, 3, 4])
    faults = []
    for _ in range(rng.randint(1, 3)):
        kind = rng.choice(sorted(FAULT_KINDS))
        t0 = round(rng.uniform(3.0, 20.0), 2)
        t1 = round(t0 + rng.uniform(0.2, 10.0), 2)
        target = "link" if kind in LINK_KINDS else str(rng.randrange(n))
        v = VALUES.get(kind)
        faults.append(f"{target}:{kind}:{t0}:{t1}" + (f":{rng.uniform(*v):.3g}" if v else ""))
    cfg = SimConfig(scenario=rng.choice(["flight", "hover", "static"]), duration_s=30.0, seed=rng.randrange(1000),
                    n_imu=n, faults=tuple(faults))
    return cfg, rng.choice(["sensor", "sensor", "output"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0, help="seed of the draw")
    ap.add_argument("--cases", type=int, default=30)
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    bad = 0
    for case in range(args.cases):
        cfg, level = draw(rng)
        faults = [str(f) for f in cfg.faults]
        head = f"{case:3d} {cfg.n_imu} IMUs {cfg.scenario:<6} seed {cfg.seed:3d} {level:<6} {faults}"
        try:
            run = run_session(cfg, fusion_overrides([f'level="{level}"']))
        except Exception:                                # the point of this script: report, go on
            bad += 1
            print(f"{head} RAISED", flush=True)
            traceback.print_exc()
            continue
        finite = bool(np.isfinite(run.q_fused).all())
        bad += not finite
        fused, singles, _ = attitude_rmse(run, settle_s=5.0)
        sing = ", ".join("nan" if math.isnan(x) else f"{x:.2f}" for x in singles)
        print(f"{head} epochs {len(run.t_s)} RMSE fused {fused:.2f} alone [{sing}] events {len(run.events)}"
              + ("" if finite else " NON-FINITE"), flush=True)
    print(f"{bad} of {args.cases} cases raised or gave a non-finite attitude")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
