"""All vimu-mav performance figures in one run: one table, then one line of JSON.

    python bench/run.py            # ~4-6 min: 60 s input, 7 repeats, 15 s live per rate, 1 h simulated RSS run
    python bench/run.py --quick    # under a minute: 20 s input, 3 repeats, 3 s live per rate, 5 min RSS run

Sections (each measured in this run, on this machine, with whatever else runs on it):

* stages — bench/pipeline.py: µs per frame / update / epoch of decode, both estimators, alignment +
  fusion, navigation, MAVLink encoding, the pure core and the whole replay (decode + Session), and the
  peers (vqf, imufusion, ahrs Madgwick / Mahony) on the same samples; the ``×vqf`` column divides by
  VQF's cost measured in the same run, so the ratios hold on a noisy machine;
* live — bench/latency.py: the service on a pseudo-terminal at 2 × 100 / 200 / 400 Hz, latency from a
  frame's last byte written to the ATTITUDE datagram that used it (p50 / p99 / max), CPU % of one core;
* memory — bench/resources.py in a child process: RSS over a one-hour simulated run (5 min with --quick);
* Raspberry Pi 4 — the scaling factor from a proxy measured here (see :func:`pi4_factor`).

The last line is JSON with at least ``pipeline_us_per_epoch``, ``ahrs_us_per_update``,
``decode_us_per_frame``, ``latency_p99_ms``, ``cpu_percent_2x400`` and ``rss_growth_mb``.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from typing import Any

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, ".."))

import latency  # noqa: E402
import pipeline as stages  # noqa: E402

#: Raspberry Pi 4 Model B (Cortex-A72, 1.5 GHz, performance governor), Python, the benchmarks-game style
#: n-body program, 5,000,000 steps: 158.26 s ("Performance Analysis of Languages on Raspberry Pi",
#: chaitanyamehta.github.io/projects/performance-analysis-of-programming-languages). The Python version
#: used there is not stated (Raspberry Pi OS of 2020-21: CPython 3.7 or 3.9).
PI4_NBODY_S_PER_STEP = 158.26 / 5_000_000
#: CPython 3.11 vs 3.9 on pyperformance's nbody: about 1.2-1.3x faster (the "Faster CPython" results);
#: the Pi estimate assumes the Pi runs the same 3.11 as here, so the reference time is divided by this.
PY311_VS_OLD_NBODY = 1.25


# --------------------------------------------------------------------------------------------- Pi proxy

def _nbody(steps: int) -> float:
    """The classic n-body benchmark (Sun, Jupiter, Saturn, Uranus, Neptune; dt 0.01): its energy."""
    pi = 3.14159265358979323
    sm = 4 * pi * pi
    dp = 365.24
    bodies = [
        [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], sm],
        [[4.84143144246472090e+00, -1.16032004402742839e+00, -1.03622044471123109e-01],
         [1.66007664274403694e-03 * dp, 7.69901118419740425e-03 * dp, -6.90460016972063023e-05 * dp],
         9.54791938424326609e-04 * sm],
        [[8.34336671824457987e+00, 4.12479856412430479e+00, -4.03523417114321381e-01],
         [-2.76742510726862411e-03 * dp, 4.99852801234917238e-03 * dp, 2.30417297573763929e-05 * dp],
         2.85885980666130812e-04 * sm],
        [[1.28943695621391310e+01, -1.51111514016986312e+01, -2.23307578892655734e-01],
         [2.96460137564761618e-03 * dp, 2.37847173959480950e-03 * dp, -2.96589568540237556e-05 * dp],
         4.36624404335156298e-05 * sm],
        [[1.53796971148509165e+01, -2.59193146099879641e+01, 1.79258772950371181e-01],
         [2.68067772490389322e-03 * dp, 1.62824170038242295e-03 * dp, -9.51592254519715870e-05 * dp],
         5.15138902046611451e-05 * sm]]
    pairs = [(bodies[i], bodies[j]) for i in range(5) for j in range(i + 1, 5)]
    px = py = pz = 0.0
    for (r, v, m) in bodies:
        px -= v[0] * m
        py -= v[1] * m
        pz -= v[2] * m
    v0, m0 = bodies[0][1], bodies[0][2]
    v0[0], v0[1], v0[2] = px / m0, py / m0, pz / m0
    dt = 0.01
    for _ in range(steps):
        for (([x1, y1, z1], v1, m1), ([x2, y2, z2], v2, m2)) in pairs:
            dx, dy, dz = x1 - x2, y1 - y2, z1 - z2
            mag = dt * ((dx * dx + dy * dy + dz * dz) ** (-1.5))
            b1m, b2m = m1 * mag, m2 * mag
            v1[0] -= dx * b2m
            v1[1] -= dy * b2m
            v1[2] -= dz * b2m
            v2[0] += dx * b1m
            v2[1] += dy * b1m
            v2[2] += dz * b1m
        for (r, (vx, vy, vz), m) in bodies:
            r[0] += dt * vx
            r[1] += dt * vy
            r[2] += dt * vz
    e = 0.0
    for i, (r, v, m) in enumerate(bodies):
        e += 0.5 * m * (v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
        for (r2, _, m2) in bodies[i + 1:]:
            e -= m * m2 / sum((a - b) ** 2 for a, b in zip(r, r2)) ** 0.5
    return e


def pi4_factor(steps: int, repeats: int) -> dict[str, Any]:
    """How many times slower a Raspberry Pi 4 runs this CPython code than this machine does right now.

    The n-body program above is timed here (median of ``repeats``) and compared with the published Pi 4
    time of the same benchmark, corrected to CPython 3.11 (:data:`PY311_VS_OLD_NBODY`). Pure-Python float
    arithmetic, attribute and list access: the same mix as the pipeline's hot path. Timed in process CPU
    time (the Pi figure is the wall time of an otherwise idle Pi), so it scales the CPU-time figures:
    the time other processes hold this machine's core does not enter.
    """
    per = []
    for _ in range(repeats):
        t0 = time.process_time()
        _nbody(steps)
        per.append((time.process_time() - t0) / steps)
    here = statistics.median(per)
    factor = PI4_NBODY_S_PER_STEP / PY311_VS_OLD_NBODY / here
    return {"nbody_us_per_step_here": here * 1e6, "nbody_us_per_step_pi4_ref": PI4_NBODY_S_PER_STEP * 1e6,
            "factor": factor}


def wakeup_cpu_us(rate_hz: float = 800.0, seconds: float = 2.0) -> float:
    """CPU time (user + system) one sleep → wake-up cycle costs a process on this machine, µs.

    The live service wakes at least once per due output (the batched loop, service.py) and once per frame
    of a due epoch; on a VM every wake-up costs far more than on bare metal, and this is the figure that
    separates that cost from the pipeline's own in the live CPU use.
    """
    n = int(rate_hz * seconds)
    c0 = time.process_time()
    t0 = time.monotonic()
    for i in range(n):
        d = t0 + i / rate_hz - time.monotonic()
        if d > 0:
            time.sleep(d)
    return (time.process_time() - c0) / n * 1e6


# --------------------------------------------------------------------------------------------- table

def _fmt(x: Any, f: str = "{:.2f}") -> str:
    if x is None or (isinstance(x, float) and x != x):
        return "n/a"
    return f.format(x)


def render(st: dict[str, Any], live: list[dict[str, Any]], mem: dict[str, Any], pi: dict[str, Any],
           summary: dict[str, Any]) -> str:
    by = {r["name"]: r for r in st["results"]}
    vqf = by.get("vqf", {}).get("us") or float("nan")
    lines = [f"vimu-mav bench — {time.strftime('%Y-%m-%d %H:%M:%S')} — {os.cpu_count()} CPUs, load "
             f"{', '.join(f'{x:.2f}' for x in os.getloadavg())}",
             f"stages: {st['input']}, median of {st['repeats']} repeats",
             f"  {'stage':22s} {'µs':>9s} {'CPU µs':>9s} {'per':8s} {'×vqf':>7s} {'spread':>7s}  note",
             "  " + "-" * 106]
    order = ["decode_chunk", "decode_frame", "est_quaternion", "est_paper", "fusion", "nav", "mavlink",
             "pipeline", "pipeline_output_level", "replay", "replay_paced", "paced_wakeups", "vqf", "imufusion", "ahrs_madgwick_marg", "ahrs_madgwick_imu",
             "ahrs_mahony_marg", "ahrs_mahony_imu"]
    for name in order:
        r = by.get(name)
        if r is None:
            continue
        lines.append(f"  {name:22s} {_fmt(r['us']):>9s} {_fmt(r['cpu_us']):>9s} {r['unit']:8s} "
                     f"{_fmt(r['us'] / vqf, '{:.1f}'):>7s} "
                     f"{_fmt(100 * r['spread'], '{:.0f}%'):>7s}  {r['note']}")
    est = by["est_quaternion"]["us"]
    ratios = [f"{n.removeprefix('ahrs_')} {by[n]['us'] / est:.1f}x" for n in
              ("ahrs_madgwick_marg", "ahrs_mahony_marg", "ahrs_madgwick_imu", "ahrs_mahony_imu") if n in by]
    lines.append(f"  default estimator vs pure-Python peers (their µs / ours): {', '.join(ratios)}")
    def stages_sum(k: str) -> float:
        return 2 * by["decode_chunk"][k] + by["fusion"][k] + by["est_quaternion"][k] + by["nav"][k] + by["mavlink"][k]
    lines.append(f"  replay: {st['epochs_per_s']:.0f} epochs/s (wall), {1e6 / by['replay']['cpu_us']:.0f} per CPU "
                 f"second; sum of stages decode×2 + fusion + estimator + nav + mavlink = "
                 f"{stages_sum('us'):.1f} µs/epoch wall, {stages_sum('cpu_us'):.1f} CPU")
    lines.append("live: vimu-mav run on a pty → ATTITUDE over UDP on 127.0.0.1 (kernel rx timestamps)")
    lines.append(f"  {'rate':10s} {'ATT Hz':>11s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s} {'matched/epochs':>15s} "
                 f"{'CPU %':>6s} {'CPU µs/ep':>9s} {'wake/s':>7s} {'preempt/s':>9s} {'RSS MB':>7s} {'blocked':>7s} "
                 f"{'linkerr':>7s}")
    for r in live:
        if "error" in r:
            lines.append(f"  2 x {r['rate_hz']:<5g} failed: {r['error'][:200]}")
            continue
        att = r.get("attitude_hz")
        att_s = f"{min(400.0, 2 * r['rate_hz']):g}" if att is None else ("dflt" if not att else f"{att:g}")
        if r.get("fifo") is not None:
            att_s += " FIFO" if not r.get("fifo_error") else " (FIFO refused)"
        pre = r.get("ctxt_switches", {}).get("nonvoluntary")
        lines.append(f"  2 x {r['rate_hz']:<5g} {att_s:>11s} {_fmt(r.get('p50_ms'), '{:.3f}'):>8s} "
                     f"{_fmt(r.get('p99_ms'), '{:.3f}'):>8s} {_fmt(r.get('max_ms'), '{:.3f}'):>8s} "
                     f"{r['matched']:>7d}/{r['epochs']:<7d} {_fmt(r.get('cpu_percent'), '{:.1f}'):>6s} "
                     f"{_fmt(r.get('cpu_us_per_epoch'), '{:.0f}'):>9s} {_fmt(r.get('wakeups_per_s'), '{:.0f}'):>7s} "
                     f"{_fmt(pre / max(r['window_s'], 1e-9) if pre is not None else None, '{:.0f}'):>9s} "
                     f"{_fmt(r.get('service_rss_mb'), '{:.1f}'):>7s} {r['write_blocked']:>7d} "
                     f"{_fmt(r.get('link_errors'), '{:d}'):>7s}")
    lines.append("  (wake/s: the service's voluntary context switches per second (a frame, a datagram or a timer "
                 "woke it); preempt/s: its involuntary ones (other processes taking its core);\n"
                 "   CPU µs/ep: its CPU time per epoch, loop and sends included;\n"
                 "   dflt: default stream rates, ATTITUDE 50 Hz; FIFO: the service under SCHED_FIFO 10, a diagnostic;\n"
                 "   blocked: frames the pty refused; linkerr: damaged frames in the service's SYS_STATUS errors_comm)")
    lines.append(f"  a sleep → wake-up cycle costs {summary['wakeup_cpu_us']:.1f} µs CPU here (800 Hz sleep loop); "
                 f"the batched loop wakes about once per due output plus once per frame of a due epoch")
    lines.append(f"memory: Session on sim://flight?duration={mem['duration_s']:g}&realtime=0, {mem['epochs']} "
                 f"epochs in {mem['wall_s']:.0f} s: RSS {mem['rss_startup_mb']:.1f} MB after {mem['startup_s']:g} s, "
                 f"{mem['rss_end_mb']:.1f} MB at the end: growth {mem['growth_mb']:+.2f} MB "
                 f"(peak {mem['peak_growth_mb']:+.2f} MB, slope {_fmt(mem['slope_mb_per_h'], '{:+.2f}')} MB/h; "
                 f"second half of the run {mem['second_half_growth_mb']:+.2f} MB)")
    lines.append(f"Raspberry Pi 4 (A72 @1.5 GHz) estimate: n-body proxy {pi['nbody_us_per_step_here']:.1f} µs/step "
                 f"CPU here vs {pi['nbody_us_per_step_pi4_ref']:.1f} µs/step published for a Pi 4, /{PY311_VS_OLD_NBODY} "
                 f"for CPython 3.11 → factor {pi['factor']:.1f}")
    lines.append(f"  pipeline {summary['pi4_pipeline_us_per_epoch']:.0f} µs/epoch (replay CPU µs × factor); CPU at "
                 f"2 x 400 Hz in % of one A72 core: {summary['pi4_cpu_percent_2x400_hot']:.0f} (hot replay, lower "
                 f"bound), {summary['pi4_cpu_percent_2x400_paced']:.0f} (paced replay), "
                 f"{_fmt(summary['pi4_cpu_percent_2x400_default_rates'], '{:.0f}')} (live, default rates), "
                 f"{_fmt(summary['pi4_cpu_percent_2x400'], '{:.0f}')} (live, ATTITUDE 400 Hz)")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a run under a minute (shorter inputs and windows)")
    args = ap.parse_args()
    q = args.quick
    t0 = time.perf_counter()
    st = stages.run_all(quick=q)
    pi = pi4_factor(steps=20_000 if q else 100_000, repeats=3 if q else 5)
    wake_us = wakeup_cpu_us(seconds=1.0 if q else 3.0)
    live = latency.run_all([100.0, 200.0, 400.0], seconds=3.0 if q else 15.0, warmup_s=1.0 if q else 2.0)
    # the same 2 x 400 Hz with the default stream rates (ATTITUDE 50 Hz): CPU of an ordinary configuration
    try:
        live_default = latency.live_run(400.0, seconds=3.0 if q else 15.0, warmup_s=1.0 if q else 2.0,
                                        attitude_hz=0)
    except (OSError, RuntimeError, subprocess.SubprocessError) as e:
        live_default = {"rate_hz": 400.0, "attitude_hz": 0, "error": str(e), "epochs": 0, "matched": 0,
                        "write_blocked": 0, "window_s": 0.0}
    # diagnostic: 2 x 400 Hz with the service under SCHED_FIFO (what a systemd unit can ask for): the
    # share of the latency tail that is other processes holding the core
    fifo = latency.run_all([400.0], seconds=3.0 if q else 10.0, warmup_s=1.0 if q else 2.0, fifo=10)[0]
    dur = 300.0 if q else 3600.0
    cp = subprocess.run([sys.executable, os.path.join(HERE, "resources.py"), "--duration", f"{dur:g}",
                         "--json", "--startup", "60" if not q else "30"],
                        capture_output=True, text=True, timeout=3600)
    if cp.returncode != 0:
        print(cp.stderr[-3000:], file=sys.stderr)
        return 1
    mem = json.loads(cp.stdout.strip().splitlines()[-1])
    by = {r["name"]: r for r in st["results"]}
    l400 = next((r for r in live if r["rate_hz"] == 400.0), {})
    factor = pi["factor"]
    summary = {
        "pipeline_us_per_epoch": by["replay"]["us"],
        "pipeline_cpu_us_per_epoch": by["replay"]["cpu_us"],
        "core_us_per_epoch": by["pipeline"]["us"],
        "core_output_level_us_per_epoch": by["pipeline_output_level"]["us"],
        "replay_paced_cpu_us_per_epoch": by["replay_paced"]["cpu_us"],
        "paced_wakeups_cpu_us_per_epoch": by["paced_wakeups"]["cpu_us"],
        "epochs_per_s": st["epochs_per_s"],
        "ahrs_us_per_update": by["est_quaternion"]["us"],
        "paper_us_per_update": by["est_paper"]["us"],
        "decode_us_per_frame": by["decode_chunk"]["us"],
        "decode_live_us_per_frame": by["decode_frame"]["us"],
        "fusion_us_per_epoch": by["fusion"]["us"],
        "nav_us_per_epoch": by["nav"]["us"],
        "mavlink_us_per_epoch": by["mavlink"]["us"],
        "peers_us_per_update": {n: by[n]["us"] for n in by if n in ("vqf", "imufusion") or n.startswith("ahrs_")},
        "cpu_us": {n: r["cpu_us"] for n, r in by.items()},      # the same stages in process CPU time
        "latency_p50_ms": l400.get("p50_ms"),
        "latency_p99_ms": l400.get("p99_ms"),
        "latency_max_ms": l400.get("max_ms"),
        "latency_p99_ms_by_rate": {f"2x{r['rate_hz']:g}": r.get("p99_ms") for r in live},
        "cpu_percent_by_rate": {f"2x{r['rate_hz']:g}": r.get("cpu_percent") for r in live},
        "cpu_percent_2x400": l400.get("cpu_percent"),
        "cpu_us_per_epoch_2x400": l400.get("cpu_us_per_epoch"),
        "cpu_percent_2x400_default_rates": live_default.get("cpu_percent"),
        "wakeups_per_s_by_rate": {f"2x{r['rate_hz']:g}": r.get("wakeups_per_s") for r in live},
        "wakeups_per_s_2x400_default_rates": live_default.get("wakeups_per_s"),
        "latency_p99_ms_2x400_default_rates": live_default.get("p99_ms"),
        "latency_p99_ms_2x400_fifo": fifo.get("p99_ms") if not fifo.get("fifo_error") else None,
        "latency_p99_ms_lower_2x400": l400.get("p99_ms_lower"),
        "attitude_coverage_2x400": l400.get("attitude_coverage"),
        "link_errors_2x400": l400.get("link_errors"),
        "write_blocked_2x400": l400.get("write_blocked"),
        "rss_growth_mb": mem["growth_mb"],
        "rss_peak_growth_mb": mem["peak_growth_mb"],
        "rss_second_half_growth_mb": mem["second_half_growth_mb"],
        "rss_duration_s": mem["duration_s"],
        "pi4_factor": factor,
        "pi4_pipeline_us_per_epoch": by["replay"]["cpu_us"] * factor,
        "pi4_cpu_percent_2x400": (l400["cpu_percent"] * factor) if l400.get("cpu_percent") is not None else None,
        # the same CPU at 400 epochs/s from the replay figures: hot (a lower bound: caches warm), and
        # paced like the live loop (cold starts and wake-ups of this VM included, the loop's I/O not)
        "pi4_cpu_percent_2x400_hot": by["replay"]["cpu_us"] * factor * 400.0 / 1e4,
        "pi4_cpu_percent_2x400_paced": (by["replay_paced"]["cpu_us"] + by["paced_wakeups"]["cpu_us"])
        * factor * 400.0 / 1e4,
        "live_errors": [r["error"] for r in live + [live_default, fifo] if "error" in r],
        "pi4_cpu_percent_2x400_default_rates": (live_default["cpu_percent"] * factor
                                                if live_default.get("cpu_percent") is not None else None),
        "wakeup_cpu_us": wake_us,
        "quick": q,
        "loadavg": os.getloadavg()[0],
        "elapsed_s": 0.0,
    }
    summary["elapsed_s"] = round(time.perf_counter() - t0, 1)
    print(render(st, live + [live_default, fifo], mem, pi, summary))
    print(f"total {summary['elapsed_s']:.0f} s")
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in summary.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
