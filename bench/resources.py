"""Resident memory of a long simulated run through the Session (no growth beyond start-up).

    nice python bench/resources.py [--duration 3600] [--every 2000] [--json]

Streams ``sim://flight?duration=D&realtime=0`` (the in-process simulated board, two IMUs at 100 Hz, not
paced) through ``open_source`` (decoder and clock mapping) into a :class:`~vimu_mav.session.Session`
with the embedded default configuration, as ``vimu-mav run`` does minus the sockets, and samples this
process's RSS (``/proc/self/statm``) every N epochs. Start-up is the first ``--startup`` simulated
seconds (imports, first allocations, filters' windows filling); the growth is measured from the RSS at
that point: ``growth_mb`` to the end, ``peak_growth_mb`` to the highest sample after it, and the slope of
a least-squares line through the samples after start-up, in MB per simulated hour, and
``second_half_growth_mb`` over the second half of the run (the last sample, taken after
``Session.finish``, left out): a leak keeps growing there, a warm-up has stopped.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from vimu_mav.config import load_config  # noqa: E402
from vimu_mav.samples import ImuSample  # noqa: E402
from vimu_mav.session import Session  # noqa: E402
from vimu_mav.sources import open_source  # noqa: E402

PAGE_MB = os.sysconf("SC_PAGE_SIZE") / (1024.0 * 1024.0)


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE_MB


def long_run(duration_s: float = 3600.0, every: int = 2000, startup_s: float = 60.0) -> dict[str, Any]:
    cfg = load_config(None)
    session = Session(cfg, calibrations={})
    url = f"sim://flight?duration={duration_s:g}&realtime=0&seed=0"
    samples: list[tuple[float, float]] = []          # (simulated s, RSS MB)
    t_wall = time.perf_counter()
    rss0 = rss_mb()
    t_first: int | None = None
    last_t = 0
    next_mark = every
    msgs = 0
    with open_source(url) as src:
        for ev in src:
            msgs += len(session.on_event(ev, src.counters.errors))
            if isinstance(ev, ImuSample):
                if t_first is None:
                    t_first = ev.t_us
                last_t = ev.t_us
            if session.epochs >= next_mark:
                next_mark += every
                samples.append(((last_t - (t_first or 0)) * 1e-6, rss_mb()))
        msgs += len(session.finish())
        errors = src.counters.errors
    samples.append(((last_t - (t_first or 0)) * 1e-6, rss_mb()))
    wall = time.perf_counter() - t_wall
    after = [(t, r) for t, r in samples if t >= startup_s] or samples[-1:]
    base = after[0][1]
    slope = float("nan")
    if len(after) >= 3:
        n = len(after)
        mt = sum(t for t, _ in after) / n
        mr = sum(r for _, r in after) / n
        den = sum((t - mt) ** 2 for t, _ in after)
        if den > 0:
            slope = sum((t - mt) * (r - mr) for t, r in after) / den * 3600.0
    # a leak keeps growing; a warm-up (dicts and arenas reaching their size) stops: the second half tells
    half = [r for t, r in samples[:-1] if t >= samples[-1][0] / 2] or [samples[-1][1]]
    return {"second_half_growth_mb": half[-1] - half[0], "duration_s": duration_s, "epochs": session.epochs, "messages": msgs, "link_errors": errors,
            "wall_s": wall, "rss_before_mb": rss0, "rss_startup_mb": base, "rss_end_mb": samples[-1][1],
            "rss_peak_mb": max(r for _, r in samples), "growth_mb": samples[-1][1] - base,
            "peak_growth_mb": max(r for _, r in after) - base, "slope_mb_per_h": slope,
            "startup_s": startup_s, "n_samples": len(samples),
            "trace": [(round(t, 1), round(r, 2)) for t, r in samples[:: max(1, len(samples) // 20)]]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3600.0, help="simulated seconds")
    ap.add_argument("--every", type=int, default=2000, help="RSS sample every N epochs")
    ap.add_argument("--startup", type=float, default=60.0, help="simulated seconds counted as start-up")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    r = long_run(args.duration, args.every, min(args.startup, args.duration / 4))
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"{r['duration_s']:g} s simulated, {r['epochs']} epochs in {r['wall_s']:.0f} s wall: RSS "
          f"{r['rss_startup_mb']:.1f} MB after start-up, {r['rss_end_mb']:.1f} MB at the end "
          f"(growth {r['growth_mb']:+.2f} MB, peak {r['peak_growth_mb']:+.2f} MB, "
          f"slope {r['slope_mb_per_h']:+.2f} MB/h, second half {r['second_half_growth_mb']:+.2f} MB)")
    print("trace (s, MB):", r["trace"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
