"""Decoder throughput: MB/s and frames/s for one big chunk, 4 KiB chunks and byte-at-a-time feeding.

    nice python bench/decode.py [--seconds S] [--imus N] [--full] [--sim]

The input is a realistic session: STATUS at 1 Hz, N IMUs at 100 Hz each, IMU_RAW (or IMU_FULL with
--full), register values from a random walk (or, with --sim, the board simulator's own wire bytes).
Prints a table, then one JSON line with ``decode_us_per_frame`` (4 KiB chunks, the serial source's
typical read size at 921600 baud) and all figures.
"""
from __future__ import annotations

import argparse
import json
import platform
import random
import sys
import time

from vimu_mav import protocol as P
from vimu_mav.samples import ImuConfigStatus, RawCounts


def synthetic(seconds: float, n_imu: int, full: bool, seed: int = 1) -> bytes:
    rng = random.Random(seed)
    cfg = ImuConfigStatus(0x0C if full else 0x07, 0, 0x0D, 0x38, 0x6D, 0x0F, 5, 0, 0, 0, 100)
    out = []
    acc = [12, -30, 981]
    gyr = [3, -2, 1]
    for i in range(int(seconds * 100)):
        t = 10_000 * i
        if i % 100 == 0:
            out.append(P.frame(P.encode_status(i // 100, t, 0x0102, 77, [cfg] * n_imu)))
        for k in range(n_imu):
            acc = [a + rng.randint(-3, 3) for a in acc]
            gyr = [g + rng.randint(-2, 2) for g in gyr]
            q = (16000 + rng.randint(-50, 50), 1200, -800, 300) if full else None
            raw = RawCounts(tuple(acc), (rng.randint(-400, 400), 300, -500), tuple(gyr), 24, 0xFF, 0x05,
                            (0x01 if i % 5 == 0 else 0) | (0x02 if full else 0), q)
            out.append(P.frame(P.encode_imu(k, i & 0xFFFF, t + 500 * k, raw)))
    return b"".join(out)


def from_sim(seconds: float, n_imu: int, full: bool) -> bytes:
    from vimu_mav import sim
    cfg = sim.SimConfig(scenario="static", duration_s=seconds, seed=1, n_imu=n_imu, full=full)
    return b"".join(b for _, b in sim.BoardSim(cfg).wire())


def run(wire: bytes, chunk: int | None, repeat: int) -> tuple[float, int]:
    """Best CPU time (process_time: robust on a shared machine) over ``repeat`` runs; number of events."""
    best = float("inf")
    n = 0
    for _ in range(repeat):
        d = P.StreamDecoder()
        feed = d.feed
        t0 = time.process_time()
        if chunk is None:
            n = len(feed(wire))
        elif chunk == 1:
            n = 0
            for i in range(len(wire)):
                n += len(feed(wire[i:i + 1]))
        else:
            n = 0
            for i in range(0, len(wire), chunk):
                n += len(feed(wire[i:i + chunk]))
        best = min(best, time.process_time() - t0)
        assert d.counters.errors == 0
    return best, n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="session length (board seconds)")
    ap.add_argument("--imus", type=int, default=2)
    ap.add_argument("--full", action="store_true", help="IMU_FULL frames (quaternion)")
    ap.add_argument("--sim", action="store_true", help="use the board simulator's wire bytes")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    wire = from_sim(a.seconds, a.imus, a.full) if a.sim else synthetic(a.seconds, a.imus, a.full)
    _, counters = P.decode_all(wire)
    frames = counters.frames_ok
    rows = []
    for name, chunk, rep in (("one chunk", None, a.repeat), ("4 KiB chunks", 4096, a.repeat),
                             ("byte at a time", 1, 1)):
        dt, _ = run(wire, chunk, rep)
        rows.append({"mode": name, "s": dt, "MB_per_s": len(wire) / dt / 1e6, "frames_per_s": frames / dt,
                     "us_per_frame": dt / frames * 1e6})
    print(f"decoder throughput: {len(wire)} bytes, {frames} frames "
          f"({a.imus} IMUs, {'IMU_FULL' if a.full else 'IMU_RAW'}, {'sim' if a.sim else 'synthetic'}), "
          f"python {platform.python_version()}")
    print(f"{'mode':<16} {'MB/s':>8} {'frames/s':>11} {'µs/frame':>9}")
    for r in rows:
        print(f"{r['mode']:<16} {r['MB_per_s']:8.2f} {r['frames_per_s']:11.0f} {r['us_per_frame']:9.2f}")
    realtime = 2 * 400 * 1.0           # 2 IMUs × 400 Hz, the protocol's heaviest planned load
    print(f"(load at 2 × 400 Hz is {realtime:.0f} frames/s: "
          f"{realtime / rows[1]['frames_per_s'] * 100:.2f} % of one core)")
    print(json.dumps({"decode_us_per_frame": round(rows[1]["us_per_frame"], 3),
                      "bytes": len(wire), "frames": frames,
                      "modes": {r["mode"]: {k: round(v, 3) for k, v in r.items() if k != "mode"} for r in rows}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
