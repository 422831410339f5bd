"""How far a noise blow-up of one IMU stands above the vibration both see: the detectability of the noise fault.

    python bench/noise_floor.py [--scenario flight] [--rate 100] [--seeds 3] [--factor 10]
    python bench/noise_floor.py --broad      # the floor of a real IMU (BROAD) at rest and in motion

For each seed and each IMU in turn, the simulator multiplies that IMU's white noise by ``--factor`` in
[15, 30) s. Over that window the script takes every epoch's aligned samples of both IMUs (body FRD, the
virtual IMU's own per-epoch samples, ``push_detailed``) and prints the power of their second differences
(E[Δ²y], summed over the three axes; the statistic the fusion's noise estimate is built on) for the faulty and the healthy IMU,
gyro and accel, and their ratio. On a rigid board both IMUs see the same motion and vibration, but sampled
at different chip instants and through different lever arms, so vibration enters each IMU's second
differences; a blow-up is detectable when the ratio stands clearly above 1 (the fusion's rule is 6 on
the common-part-removed variances). Beside it, the ratio of the fusion's spectral noise floors
(noisefloor.py), which the vibration lines do not reach (its rule: 10). Compare ``--scenario static`` (no
vibration) with ``flight``.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from fusion_gain import mounts_from_sim  # noqa: E402
from vimu_mav.fusion import FusionParams, VirtualImu  # noqa: E402
from vimu_mav.protocol import decode_all  # noqa: E402
from vimu_mav.samples import ImuSample  # noqa: E402
from vimu_mav.sim import BoardSim, SimConfig  # noqa: E402

T0, T1 = 15.0, 30.0


def powers(scenario: str, rate_hz: float, seed: int, imu: int, factor: float) -> tuple[np.ndarray, np.ndarray]:
    """[[gyro, accel] second-difference power of IMU 0, of IMU 1] over the fault window, and the same
    layout of the median spectral noise floors (VirtualImu.noise_floors) over the window."""
    sim = BoardSim(SimConfig(scenario=scenario, duration_s=40.0, seed=seed, rate_hz=rate_hz,
                             odr_hz=rate_hz if rate_hz > 100.0 else None,
                             faults=(f"{imu}:noise:{T0:g}:{T1:g}:{factor:g}",)))
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    vi = VirtualImu(mounts_from_sim(sim, sim.truth(), True), FusionParams())
    rows: list[list[float]] = []
    floors: list[list[float]] = []
    for s in events:
        if not isinstance(s, ImuSample):
            continue
        for v, b in vi.push_detailed(s):
            if not T0 <= v.t_us * 1e-6 < T1:
                continue
            if all(x is not None for x in b):
                rows.append([*b[0].gyr_rads, *b[0].acc_mps2, *b[1].gyr_rads, *b[1].acc_mps2])
            if v.t_us * 1e-6 >= T0 + 1.0:     # the floors' spectra span about 0.6 s at 100 Hz
                floors.append([*vi.noise_floors(0), *vi.noise_floors(1)])
    y = np.array(rows)
    dd = np.diff(y, 2, axis=0) ** 2
    p = dd.mean(axis=0)
    f = np.median(np.array(floors), axis=0)
    return (np.array([[p[0:3].sum(), p[3:6].sum()], [p[6:9].sum(), p[9:12].sum()]]),
            np.array([[f[0], f[1]], [f[2], f[3]]]))


def broad_floors(paths: list[str]) -> int:
    """The spectral floor of one real IMU (BROAD, 285.7 Hz, handheld) at rest and in motion: how much real
    motion, unlike the simulator's narrowband vibration, reaches it (common to both IMUs of a rigid board,
    where the noise test's other-IMU-stable guard holds it back)."""
    from vimu_mav.noisefloor import NoiseFloor
    print("# BROAD trials: spectral noise floor of the one IMU, sqrt(floor/3) per axis, and motion / rest")
    print(f"{'trial':<34} {'gyro rest dps':>13} {'moving med':>10} {'p99':>6} {'max':>6} {'max/rest':>8} "
          f"{'acc rest':>8} {'moving med':>10} {'p99':>6} {'max':>6} {'max/rest':>8}")
    for path in paths:
        d = np.load(path)
        x = np.concatenate([d["imu_gyr"], d["imu_acc"]], axis=1)
        mv = d["movement"]
        nf = NoiseFloor()
        fl, moving = [], []
        for i, v in enumerate(x.tolist()):
            if nf.update(v) and nf.n >= 5:
                fl.append(nf.floors)
                moving.append(bool(mv[i]))
        f = np.array(fl)
        m = np.array(moving)
        cols = []
        for g, scale in ((0, np.degrees(1.0)), (1, 1.0)):
            rest, mov = np.median(f[~m, g]), f[m, g]
            vals = np.sqrt(np.array([rest, np.median(mov), np.percentile(mov, 99), mov.max()]) / 3.0) * scale
            cols.append((vals, mov.max() / rest))
        (vg, rg), (va, ra) = cols
        name = os.path.basename(path)[:34]
        print(f"{name:<34} {vg[0]:13.3f} {vg[1]:10.3f} {vg[2]:6.3f} {vg[3]:6.3f} {rg:8.1f} "
              f"{va[0]:8.4f} {va[1]:10.4f} {va[2]:6.4f} {va[3]:6.4f} {ra:8.1f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="flight")
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--factor", type=float, default=10.0)
    ap.add_argument("--broad", nargs="*", metavar="NPZ",
                    help="instead: the floor of the real BROAD IMU at rest and in motion (default: the trials "
                         "in ../shared/data/broad)")
    args = ap.parse_args(argv)
    if args.broad is not None:
        import glob
        here = os.path.dirname(os.path.abspath(__file__))
        paths = args.broad or sorted(glob.glob(os.path.join(here, "..", "..", "shared", "data", "broad", "*.npz")))
        if not paths:
            ap.error("--broad: no trials given and none in ../shared/data/broad")
        return broad_floors(paths)
    print(f"# noise x{args.factor:g} on one IMU in [{T0:g}, {T1:g}) s, {args.scenario}, 2 IMUs x {args.rate:g} Hz, "
          "faulty / healthy: second-difference power E[dd^2] summed over axes (dd) and the median spectral "
          "noise floor (floor; the fusion flags NOISE above 10)")
    print(f"{'seed':>4} {'imu':>3} {'gyro dd':>8} {'floor':>7} {'acc dd':>7} {'floor':>7}")
    rg, ra, fg, fa = [], [], [], []
    for seed in range(args.seeds):
        for imu in (0, 1):
            p, fl = powers(args.scenario, args.rate, seed, imu, args.factor)
            rg.append(p[imu][0] / p[1 - imu][0])
            ra.append(p[imu][1] / p[1 - imu][1])
            fg.append(fl[imu][0] / fl[1 - imu][0])
            fa.append(fl[imu][1] / fl[1 - imu][1])
            print(f"{seed:>4} {imu:>3} {rg[-1]:8.2f} {fg[-1]:7.1f} {ra[-1]:7.2f} {fa[-1]:7.1f}", flush=True)
    print(f"ratio faulty/healthy, median (min): gyro dd {np.median(rg):.2f} ({min(rg):.2f}), floor {np.median(fg):.1f} "
          f"({min(fg):.1f}); accel dd {np.median(ra):.2f} ({min(ra):.2f}), floor {np.median(fa):.1f} ({min(fa):.1f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
