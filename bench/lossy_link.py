"""A link that loses frames: does the virtual IMU set IMUs aside for it, and what does it cost?

Frames lost in transit (``link:drop`` in the simulator: each wire frame lost with probability p, from 10 s
to the end) leave every IMU with gaps at random. None of them is a fault of an IMU. For each loss rate and
board (2 IMUs unless ``--imus``, flight or hover, 30 s, through :class:`vimu_mav.pipeline.Pipeline` with the
service's settings, bench/fusion_gain.py) it prints:

* the exclusions over 10–30 s (any reason; each is a false one) and the timeouts withdrawn when the IMU's
  ``seq`` showed the silence was the link's (fusion.VirtualImu._silence_ended);
* the attitude RMSE over 10–30 s of the virtual IMU and of each IMU alone (the same estimator on the samples
  of that IMU the pipeline's epochs carry: an epoch with no IMU in use carries none), and the virtual
  IMU's against the best IMU alone;
* with ``--dropout``, IMU2 also stops at 20 s for good (``seq`` does not advance): the time until it is
  excluded for its timeout, in its sample periods (5 asked on a sound link; align.py, 4., for the longer
  timeout a lossy link needs).

    python bench/lossy_link.py                          # p = 0, 5, 10, 20, 47 %, seeds 0-3, flight and hover
    python bench/lossy_link.py --loss 0.1 --seeds 8 --scenario flight
    python bench/lossy_link.py --dropout
    python bench/lossy_link.py --imus 3 --loss 0.2 0.47
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from fusion_gain import attitude_rmse, fusion_overrides, run_session
from vimu_mav.samples import Health
from vimu_mav.sim import SimConfig

T_LOSS_S = 10.0
T_DROPOUT_S = 20.0


def one(scenario: str, seed: int, loss: float, dropout: bool, n_imu: int = 2) -> dict:
    faults = [f"link:drop:{T_LOSS_S}:30:{loss}"] if loss > 0.0 else []
    if dropout:
        faults.append(f"1:dropout:{T_DROPOUT_S}:30")
    cfg = SimConfig(scenario=scenario, duration_s=30.0, seed=seed, n_imu=n_imu, faults=tuple(faults))
    run = run_session(cfg, fusion_overrides([]))
    fused, single, _ = attitude_rmse(run, window=(T_LOSS_S, T_DROPOUT_S if dropout else 30.0))
    excl = [e for e in run.events if e.new == Health.EXCLUDED and e.t_us * 1e-6 >= T_LOSS_S
            and not (dropout and e.imu == 1 and e.t_us * 1e-6 >= T_DROPOUT_S)]
    back = [e for e in run.events if e.old == Health.EXCLUDED and "the link's" in e.text]
    lat = None
    if dropout:
        hit = [e for e in run.events if e.imu == 1 and e.new == Health.EXCLUDED and e.t_us * 1e-6 >= T_DROPOUT_S]
        lat = (hit[0].t_us * 1e-6 - T_DROPOUT_S) / 0.01 if hit else float("inf")
    return {"excl": len(excl), "back": len(back), "fused": fused, "single": single, "lat": lat}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loss", type=float, nargs="*", default=[0.0, 0.05, 0.1, 0.2, 0.47])
    ap.add_argument("--seeds", type=int, default=4, help="boards 0..N-1")
    ap.add_argument("--scenario", nargs="*", default=["flight", "hover"])
    ap.add_argument("--dropout", action="store_true", help="IMU2 also stops at 20 s (seq does not advance)")
    ap.add_argument("--imus", type=int, default=2)
    args = ap.parse_args(argv)
    print("loss  scenario seed  excl  withdrawn  fused°  " + "  ".join(f"IMU{k + 1}°" for k in range(args.imus))
          + "  fused/better" +
          ("  dropout excluded after (periods)" if args.dropout else ""))
    for loss in args.loss:
        for scen in args.scenario:
            rows = []
            for seed in range(args.seeds):
                r = one(scen, seed, loss, args.dropout, args.imus)
                rows.append(r)
                alone = "  ".join(f"{x:5.2f}" for x in r["single"])
                print(f"{loss:4.2f}  {scen:8s} {seed:4d}  {r['excl']:4d}  {r['back']:9d}  {r['fused']:6.2f}  "
                      f"{alone}  {r['fused'] / min(r['single']):12.2f}"
                      + (f"  {r['lat']:.1f}" if args.dropout else ""), flush=True)
            f = np.mean([r["fused"] for r in rows])
            s = np.mean([np.mean(r["single"]) for r in rows])
            b = np.mean([min(r["single"]) for r in rows])
            print(f"{loss:4.2f}  {scen:8s} mean  {sum(r['excl'] for r in rows):4d}  "
                  f"{sum(r['back'] for r in rows):9d}  {f:6.2f}  mean alone {s:.2f}, better alone {b:.2f}  "
                  f"fused/mean alone {f / s:.2f}" + (f"  worst {max(r['lat'] for r in rows):.1f}"
                                                     if args.dropout else ""), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
