"""Board simulator speed relative to real time (and memory of a long lazy run).

    nice python bench/sim_speed.py [--long 1800]

For each configuration: simulated seconds / wall seconds for ``BoardSim.wire()`` (bodies, framing and
link faults), and the same with the ground truth recorded (``write_capture`` to a temporary file).
``--long S`` also streams an S-second flight through ``wire()`` and prints the peak RSS growth, to show
that a long run does not accumulate memory.
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from vimu_mav.sim import BoardSim, SimConfig, write_capture  # noqa: E402

CONFIGS = [
    ("static  2 IMU 100 Hz raw", SimConfig(scenario="static", duration_s=60.0)),
    ("flight  2 IMU 100 Hz raw", SimConfig(scenario="flight", duration_s=60.0)),
    ("flight  2 IMU 100 Hz full", SimConfig(scenario="flight", duration_s=60.0, full=True)),
    ("flight  2 IMU 400 Hz full", SimConfig(scenario="flight", duration_s=30.0, full=True, rate_hz=400.0)),
    ("flight  2 IMU 500 Hz raw, ODR 1 kHz", SimConfig(scenario="flight", duration_s=30.0, rate_hz=500.0,
                                                      odr_hz=1000.0)),
    ("flight  8 IMU 100 Hz raw", SimConfig(scenario="flight", duration_s=30.0, n_imu=8)),
    ("flight  2 IMU 100 Hz + link faults", SimConfig(scenario="flight", duration_s=60.0,
                                                     faults=("link:corrupt:5:50", "link:drop:10:20:0.1",
                                                             "0:noise:20:30", "1:stuck:30:35"))),
]


def speed_wire(cfg: SimConfig) -> tuple[float, int]:
    t0 = time.perf_counter()
    n = sum(len(w) for _, w in BoardSim(cfg).wire())
    return cfg.duration_s / (time.perf_counter() - t0), n


def speed_capture(cfg: SimConfig) -> float:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        write_capture(cfg, os.path.join(d, "cap.bin"))
        return cfg.duration_s / (time.perf_counter() - t0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--long", type=float, default=0.0, metavar="S", help="also stream an S-second flight")
    a = ap.parse_args()
    print(f"{'configuration':40s} {'wire() x real time':>20s} {'capture+truth x rt':>20s} {'bytes/s':>10s}")
    for name, cfg in CONFIGS:
        sw, nbytes = speed_wire(cfg)
        sc = speed_capture(cfg)
        print(f"{name:40s} {sw:20.0f} {sc:20.0f} {nbytes / cfg.duration_s:10.0f}")
    if a.long > 0:
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        cfg = SimConfig(scenario="flight", duration_s=a.long)
        t0 = time.perf_counter()
        n = 0
        for _, w in BoardSim(cfg).wire():
            n += len(w)
        el = time.perf_counter() - t0
        rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        print(f"long flight {a.long:g} s: {a.long / el:.0f}x real time, {n / 1e6:.1f} MB of wire bytes, "
              f"peak RSS growth {(rss1 - rss0) / 1024:.1f} MiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
