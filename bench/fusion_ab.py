"""Exactness and CPU-time A/B of the virtual IMU (VirtualImu.push) between two trees of vimu_mav.

    python bench/fusion_ab.py --dump OUT [--tree DIR]          # fingerprints of many simulated runs
    python bench/fusion_ab.py --check A.txt B.txt               # compare two dumps (exit 1 on a difference)
    nice python bench/fusion_ab.py --ab DIR_A DIR_B [--rounds 5]  # exactness of both, then CPU µs/epoch

``--dump`` runs simulated flights with faults (steps, ramps, stuck, dropout, noise, saturation, I²C,
calibration drop, magnetic disturbance; 2 and 3 IMUs; 100 Hz and 400 Hz with the chips' ODR at 400 Hz;
calibrated (truth) and uncalibrated mounts) through the Pipeline and through a bare VirtualImu, and writes
one line per run: the run's name and a SHA-256 of the ``repr`` of every output (Epochs; fused samples,
health, weights, events). ``repr`` of a float round-trips exactly and prints NaN as ``nan``, so equal
fingerprints mean bit-identical outputs, NaN-aware. ``--ab`` alternates child processes of both trees
(process CPU time of VirtualImu.push over a pre-decoded two-IMU flight, median of the rounds).
"""
from __future__ import annotations

import argparse
import hashlib
import os
import statistics
import subprocess
import sys
import time

os.environ.setdefault("MAVLINK20", "1")


def _import_tree(tree: str | None) -> None:
    root = os.path.abspath(tree) if tree else os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
    sys.path.insert(0, root)


FAULTS_2 = [
    (),
    ("1:gyro_bias_step:15:30:2.9",),
    ("0:gyro_bias_step:10:25:5",),
    ("0:acc_bias_step:12:30:0.8",),
    ("1:gyro_bias_ramp:8:35:0.3",),
    ("0:stuck:12:20",),
    ("1:dropout:10:14",),
    ("0:noise:10:25:12",),
    ("1:saturation:12:14",),
    ("0:i2c_error:12:15:0.5",),
    ("1:calib_drop:10:30",),
    ("0:mag_disturbance:10:25:40",),
    ("link:reset:15:16",),
]


def _runs() -> list[tuple[str, dict, str]]:
    """(name, SimConfig kwargs, mode) with mode 'pipe' (default config: uncalibrated mounts) or 'truth'
    (a bare VirtualImu with the simulator's true mounts and magnetometer calibration)."""
    runs = []
    for i, f in enumerate(FAULTS_2):
        for seed in (1, 7):
            kw = dict(scenario="flight", duration_s=40, seed=seed, faults=f)
            runs.append((f"pipe100 {f} s{seed}", kw, "pipe"))
        runs.append((f"truth100 {f}", dict(scenario="flight", duration_s=40, seed=3 + i, faults=f), "truth"))
    for f in [(), ("1:gyro_bias_step:10:20:2.9",), ("0:stuck:8:12",), ("1:gyro_bias_ramp:5:20:0.4",)]:
        runs.append((f"pipe400 {f}", dict(scenario="flight", duration_s=20, seed=5, rate_hz=400.0,
                                          odr_hz=400.0, faults=f), "pipe"))
    for f in [(), ("2:gyro_bias_step:10:25:3",), ("0:acc_bias_step:10:25:1",), ("1:stuck:10:15",),
              ("2:noise:10:20:10",), ("0:dropout:10:13",)]:
        runs.append((f"truth3imu {f}", dict(scenario="flight", duration_s=30, seed=11, n_imu=3, faults=f),
                     "truth"))
    runs.append(("truth static", dict(scenario="static", duration_s=20, seed=2,
                                       faults=("1:gyro_bias_step:8:15:2",)), "truth"))
    runs.append(("pipe static", dict(scenario="static", duration_s=20, seed=2,
                                      faults=("0:acc_bias_step:8:15:1",)), "pipe"))
    return runs


def dump(out: str) -> None:
    import logging
    logging.disable(logging.CRITICAL)
    from vimu_mav.config import load_config
    from vimu_mav.protocol import decode_all
    from vimu_mav.session import pipeline_config
    from vimu_mav.sim import BoardSim, SimConfig
    pc = pipeline_config(load_config(None), calibrations={})
    lines = []
    for name, kw, mode in _runs():
        sim = BoardSim(SimConfig(**kw))
        events, _ = decode_all(b"".join(w for _, w in sim.wire()))
        h = hashlib.sha256()
        n = 0
        try:
            n = _one(h, events, sim, kw, mode, pc)
        except Exception as exc:   # a crash is an output too: both trees must fail alike
            h.update(repr(exc).encode())
        lines.append(f"{name}\t{n}\t{h.hexdigest()}")
    with open(out, "w") as fh:
        fh.write("\n".join(lines) + "\n")


def _one(h, events, sim, kw, mode, pc) -> int:
    import numpy as np
    from vimu_mav.align import MountConfig
    from vimu_mav.fusion import VirtualImu
    from vimu_mav.pipeline import pipeline_epochs
    n = 0
    if mode == "pipe":
        for e in pipeline_epochs(events, pc):
            h.update(repr(e).encode())
            n += 1
    else:
        truth = sim.truth()
        mounts = [MountConfig(R.tolist(), tuple(lever.tolist()), tuple(truth["hard_iron_ut"][k].tolist()),
                              np.linalg.inv(truth["soft_iron"][k]).tolist())
                  for k, (R, lever) in enumerate(sim.mounts)]
        vi = VirtualImu(mounts)
        for ev in events:
            if not hasattr(ev, "imu") or not hasattr(ev, "acc_mps2"):
                continue
            for v, bodies in vi.push_detailed(ev):
                h.update(repr((v, bodies, vi.output_weights(), vi.degraded)).encode())
                n += 1
            if vi.events:
                h.update(repr(vi.drain_events()).encode())
            if n % 50 == 0:
                vi.set_attitude_reference((1.0, 0.0, 0.0, 0.0), rest=kw["scenario"] == "static")
        for v in vi.flush():
            h.update(repr(v).encode())
        h.update(repr((vi.health, vi.events, vi.mag_reference_rate)).encode())
    return n


def check(a: str, b: str) -> int:
    la = open(a).read().splitlines()
    lb = open(b).read().splitlines()
    bad = [x.split("\t")[0] for x, y in zip(la, lb) if x != y]
    print(f"{len(la)} runs compared: {len(la) - len(bad)} equal, {len(bad)} different"
          + (f" ({', '.join(bad)})" if bad else ""))
    return 1 if bad or len(la) != len(lb) else 0


def time_fusion(rate_hz: float, duration_s: float, repeats: int) -> float:
    """Median CPU µs per epoch of VirtualImu.push over a pre-decoded flight (construction not timed)."""
    from vimu_mav.config import load_config
    from vimu_mav.fusion import VirtualImu
    from vimu_mav.protocol import decode_all
    from vimu_mav.samples import ImuSample
    from vimu_mav.session import pipeline_config
    from vimu_mav.sim import BoardSim, SimConfig
    wire = b"".join(w for _, w in BoardSim(SimConfig(scenario="flight", duration_s=duration_s, seed=0,
                                                     rate_hz=rate_hz,
                                                     odr_hz=rate_hz if rate_hz > 100 else None)).wire())
    events, _ = decode_all(wire)
    samples = [e for e in events if isinstance(e, ImuSample)]
    pc = pipeline_config(load_config(None), calibrations={})
    per = []
    for _ in range(repeats):
        vi = VirtualImu(pc.mounts, pc.fusion)
        push = vi.push
        n = 0
        c0 = time.process_time_ns()
        for s in samples:
            n += len(push(s))
        per.append((time.process_time_ns() - c0) / 1000.0 / n)
    return statistics.median(per)


def ab(a: str, b: str, rounds: int) -> int:
    here = os.path.abspath(__file__)
    dumps = []
    for tree in (a, b):
        out = f"/tmp/fusion_ab_{abs(hash(os.path.abspath(tree)))}.txt"
        subprocess.run([sys.executable, here, "--tree", tree, "--dump", out], check=True)
        dumps.append(out)
    rc = check(*dumps)
    res: dict[tuple[str, float], list[float]] = {}
    for _ in range(rounds):
        for tree in (a, b):
            for rate in (100.0, 400.0):
                cp = subprocess.run([sys.executable, here, "--tree", tree, "--time", str(rate)],
                                    check=True, capture_output=True, text=True)
                res.setdefault((tree, rate), []).append(float(cp.stdout.split()[-1]))
    print(f"VirtualImu.push CPU µs/epoch, median of {rounds} alternating rounds (each a median of 5 repeats)")
    for rate in (100.0, 400.0):
        ma = statistics.median(res[(a, rate)])
        mb = statistics.median(res[(b, rate)])
        print(f"  {rate:5.0f} Hz  A {ma:7.2f}  B {mb:7.2f}  {100 * (mb - ma) / ma:+6.1f} %   "
              f"A {sorted(round(x, 1) for x in res[(a, rate)])} B {sorted(round(x, 1) for x in res[(b, rate)])}")
    return rc


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tree", help="import vimu_mav from this directory (default: this checkout)")
    ap.add_argument("--dump", metavar="OUT")
    ap.add_argument("--check", nargs=2, metavar=("A", "B"))
    ap.add_argument("--time", type=float, metavar="HZ", help="print the fusion CPU µs/epoch at HZ")
    ap.add_argument("--ab", nargs=2, metavar=("DIR_A", "DIR_B"))
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    if args.check:
        return check(*args.check)
    if args.ab:
        return ab(args.ab[0], args.ab[1], args.rounds)
    _import_tree(args.tree)
    if args.dump:
        dump(args.dump)
        return 0
    if args.time:
        print(f"{time_fusion(args.time, 20.0 if args.time > 100 else 40.0, 5):.3f}")
        return 0
    ap.print_help()
    return 2


if __name__ == "__main__":
    sys.exit(main())
