"""Per-stage cost of the vimu-mav core, and the peers' per-sample cost, measured in one run.

    nice python bench/pipeline.py [--quick] [--rate HZ] [--json]     # input: 2 IMUs at HZ (default 100)
    nice python bench/pipeline.py --compare DIR [--rounds 3] [--quick] [--rate HZ]   # A/B against a patched copy

Inputs are made once, outside every timed loop: a simulated two-IMU ``flight`` capture (2 × 100 Hz,
``vimu_mav.sim``), its decoded events, and the virtual-IMU samples, estimator outputs and epochs a
pipeline run produces from them. Each stage is then timed on those inputs with ``time.perf_counter_ns``
around a plain Python loop; a stateful stage gets a fresh object per repeat (construction not timed);
the figure is the median over the repeats. Nothing global is changed (no gc tweaks, no affinity).

Stages (µs per unit; ``unit`` says which):

* ``decode_chunk`` — StreamDecoder.feed on 4096-byte chunks (replay), per frame;
  ``decode_frame`` — one frame per feed call (what the live loop sees at 400 Hz), per frame;
* ``est_quaternion`` / ``est_paper`` — ahrs.make_estimator(method).update on the virtual IMU, per update;
* ``fusion`` — VirtualImu.push of both IMUs' samples (alignment, health, eqs. (9)–(10)), per epoch;
* ``nav`` — Navigator.update, per epoch;
* ``mavlink`` — MavComponent.on_epoch at the default ``Rates()``, per epoch;
* ``pipeline`` — Pipeline.step over the decoded events (the pure core without decode or MAVLink);
  ``pipeline_output_level`` — the same with ``fusion.level = "output"`` (per-IMU estimators and navigators);
* ``replay`` — decode (4096-byte chunks) + Session.on_event (the embedded default configuration, i.e.
  the core and the MAVLink outputs of that epoch), per two-IMU epoch; also epochs per second;
* ``replay_paced`` / ``paced_wakeups`` — the replay loop paced at 800 frames/s with sleeps in between
  (as the live loop runs): CPU per epoch outside the sleeps, and in the sleep/wake-up cycles;
* peers, per update on the same virtual-IMU samples: ``vqf`` (VQF online, C++, 9D), ``imufusion``
  (Fusion Ahrs.update, °/s and g, 9D), ``ahrs_madgwick_marg`` / ``_imu``, ``ahrs_mahony_marg`` / ``_imu``
  (pure Python + numpy).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable

os.environ.setdefault("MAVLINK20", "1")
#: VIMU_TREE=DIR benchmarks the vimu_mav package in DIR instead of this checkout (``--compare``)
sys.path.insert(0, os.environ.get("VIMU_TREE") or os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from vimu_mav.ahrs import make_estimator  # noqa: E402
from vimu_mav.config import load_config  # noqa: E402
from vimu_mav.fusion import VirtualImu  # noqa: E402
from vimu_mav.mavlink import Identity, MavComponent, Rates  # noqa: E402
from vimu_mav.nav import Navigator  # noqa: E402
from vimu_mav.pipeline import Pipeline, _PeriodTracker  # noqa: E402
from vimu_mav.protocol import StreamDecoder  # noqa: E402
from vimu_mav.samples import ImuSample  # noqa: E402
from vimu_mav.session import Session, pipeline_config  # noqa: E402
from vimu_mav.sim import BoardSim, SimConfig  # noqa: E402

CHUNK = 4096
DEG = 180.0 / math.pi
G0 = 9.80665


@dataclass
class Result:
    name: str
    us: float           # median µs per unit
    unit: str
    n: int              # units per repeat
    spread: float       # (max - min) / median over the repeats
    note: str = ""
    cpu_us: float = float("nan")   # median process CPU time per unit over the same repeats

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "us": round(self.us, 3), "cpu_us": round(self.cpu_us, 3), "unit": self.unit,
                "n": self.n, "spread": round(self.spread, 3), "note": self.note}


def measure(name: str, setup: Callable[[], Any], run: Callable[[Any], int], repeats: int, unit: str,
            note: str = "") -> Result:
    """Median over ``repeats`` of the time of ``run(setup())`` (setup not timed) per returned unit.

    ``us`` is wall time (``perf_counter_ns``); ``cpu_us`` the process CPU time of the same loops
    (``process_time_ns``), which does not count the time other processes hold the core: on a shared
    machine it is the steadier of the two (A/B comparisons of a change use it).
    """
    per: list[float] = []
    cpu: list[float] = []
    n = 0
    for _ in range(repeats):
        state = setup()
        c0 = time.process_time_ns()
        t0 = time.perf_counter_ns()
        n = run(state)
        t1 = time.perf_counter_ns()
        c1 = time.process_time_ns()
        per.append((t1 - t0) / 1000.0 / max(n, 1))
        cpu.append((c1 - c0) / 1000.0 / max(n, 1))
    med = statistics.median(per)
    return Result(name, med, unit, n, (max(per) - min(per)) / med if med else 0.0, note, statistics.median(cpu))


# --------------------------------------------------------------------------------------------- inputs

@dataclass
class Inputs:
    wire: bytes
    frames: list[bytes]          # one wire frame each (with its 0x00)
    events: list[Any]
    n_frames: int
    virt: list[tuple]            # (gyr_rads, acc_mps2, mag_ut|None, dt_s) of the virtual IMU
    nav_in: list[tuple]          # (t_us, q, acc, dt, gyr, att_var, reset_count)
    epochs: list[Any]
    cfg: Any                     # vimu_mav Config (embedded default, no tlog)
    rate_hz: float


def make_inputs(duration_s: float, rate_hz: float = 100.0, seed: int = 0) -> Inputs:
    # above 100 Hz the chips run in AMG mode with their ODR at the poll rate (no STALE repeats)
    wire = b"".join(w for _, w in BoardSim(SimConfig(scenario="flight", duration_s=duration_s, seed=seed,
                                                     rate_hz=rate_hz,
                                                     odr_hz=rate_hz if rate_hz > 100.0 else None)).wire())
    frames = [f + b"\x00" for f in wire.split(b"\x00") if f]
    dec = StreamDecoder()
    events = []
    for i in range(0, len(wire), CHUNK):
        events += dec.feed(wire[i:i + CHUNK])
    cfg = load_config(None)
    pc = pipeline_config(cfg, calibrations={})
    p = Pipeline(pc)
    epochs = []
    for ev in events:
        epochs += p.step(ev)
    # the virtual IMU as the estimator sees it, with the pipeline's integration step (the time between epochs)
    per = _PeriodTracker(pc.max_dt_s)
    virt = []
    for e in epochs:
        dt = per.step(e.t_us)
        if dt is not None:
            v = e.virtual
            virt.append((v.gyr_rads, v.acc_mps2, v.mag_ut, dt, e.t_us))
    est = make_estimator("quaternion")
    nav_in = []
    for g, a, m, dt, t in virt:
        est.update(g, a, m, dt)
        nav_in.append((t, est.quat, a, dt, g, est.att_var, getattr(est, "reset_count", 0)))
    return Inputs(wire, frames, events, dec.counters.frames_ok, [v[:4] for v in virt], nav_in, epochs, cfg,
                  rate_hz)


# --------------------------------------------------------------------------------------------- stages

def bench_decode(inp: Inputs, repeats: int) -> list[Result]:
    wire, frames = inp.wire, inp.frames
    chunks = [wire[i:i + CHUNK] for i in range(0, len(wire), CHUNK)]

    def chunked(d: StreamDecoder) -> int:
        feed = d.feed
        for c in chunks:
            feed(c)
        return d.counters.frames_ok

    def single(d: StreamDecoder) -> int:
        feed = d.feed
        for f in frames:
            feed(f, 0.0)
        return d.counters.frames_ok

    return [measure("decode_chunk", StreamDecoder, chunked, repeats, "frame", "4096-byte chunks (replay)"),
            measure("decode_frame", StreamDecoder, single, repeats, "frame", "one frame per feed (live)")]


def bench_estimators(inp: Inputs, repeats: int) -> list[Result]:
    out = []
    for method in ("quaternion", "paper"):
        def run(est: Any) -> int:
            upd = est.update
            for g, a, m, dt in inp.virt:
                upd(g, a, m, dt)
            return len(inp.virt)
        out.append(measure(f"est_{method}", lambda method=method: make_estimator(method), run, repeats,
                           "update", "9D, virtual IMU"))
    return out


def bench_peers(inp: Inputs, repeats: int, ahrs_limit: int) -> list[Result]:
    out = []
    virt = inp.virt
    dt = statistics.median(v[3] for v in virt)
    mag_default = (20.0, 0.0, 45.0)
    gyr = [np.array(v[0], float) for v in virt]
    acc = [np.array(v[1], float) for v in virt]
    mag = [np.array(v[2] if v[2] is not None else mag_default, float) for v in virt]
    try:
        from vqf import VQF

        def run_vqf(f: Any) -> int:
            upd = f.update
            for g, a, m in zip(gyr, acc, mag):
                upd(g, a, m)
            return len(gyr)
        out.append(measure("vqf", lambda: VQF(dt), run_vqf, repeats, "update", "VQF online, C++, 9D"))
    except ImportError as e:                      # a peer missing is reported, not fatal
        out.append(Result("vqf", float("nan"), "update", 0, 0.0, f"not installed: {e}"))
    try:
        import imufusion
        gyr_dps = [g * DEG for g in gyr]
        acc_g = [a / G0 for a in acc]

        def run_fusion(f: Any) -> int:
            upd = f.update
            for g, a, m in zip(gyr_dps, acc_g, mag):
                upd(g, a, m)
            return len(gyr_dps)

        def make_fusion() -> Any:
            f = imufusion.Ahrs()
            st = imufusion.AhrsSettings()
            st.sample_rate = 1.0 / dt         # imufusion 1.3.3: the period is a setting, not an argument
            f.set_settings(st)
            return f
        out.append(measure("imufusion", make_fusion, run_fusion, repeats, "update",
                           "Fusion Ahrs.update, C, °/s and g, 9D"))
    except ImportError as e:
        out.append(Result("imufusion", float("nan"), "update", 0, 0.0, f"not installed: {e}"))
    try:
        from ahrs.filters import Madgwick, Mahony
        n = min(ahrs_limit, len(gyr))
        for name, cls in (("madgwick", Madgwick), ("mahony", Mahony)):
            for kind in ("marg", "imu"):
                def setup(cls=cls) -> Any:
                    return cls(frequency=1.0 / dt), np.array([1.0, 0.0, 0.0, 0.0])

                def run(st: Any, kind=kind) -> int:
                    f, q = st
                    if kind == "marg":
                        upd = f.updateMARG
                        for i in range(n):
                            q = upd(q, gyr[i], acc[i], mag[i])
                    else:
                        upd = f.updateIMU
                        for i in range(n):
                            q = upd(q, gyr[i], acc[i])
                    return n
                out.append(measure(f"ahrs_{name}_{kind}", setup, run, repeats, "update",
                                   f"ahrs {cls.__name__}.update{kind.upper()}, pure Python"))
    except ImportError as e:
        out.append(Result("ahrs_madgwick_marg", float("nan"), "update", 0, 0.0, f"not installed: {e}"))
    return out


def bench_fusion(inp: Inputs, repeats: int) -> Result:
    pc = pipeline_config(inp.cfg, calibrations={})
    samples = [e for e in inp.events if isinstance(e, ImuSample)]

    def run(vi: VirtualImu) -> int:
        push = vi.push
        n = 0
        for s in samples:
            n += len(push(s))
        return n
    return measure("fusion", lambda: VirtualImu(pc.mounts, pc.fusion), run, repeats, "epoch",
                   "VirtualImu.push ×2 (align, health, eqs. 9-10)")


def bench_nav(inp: Inputs, repeats: int) -> Result:
    pc = pipeline_config(inp.cfg, calibrations={})

    def run(nav: Navigator) -> int:
        upd = nav.update
        for t, q, a, dt, g, var, rc in inp.nav_in:
            upd(t, q, a, dt, g, var, rc)
        return len(inp.nav_in)
    return measure("nav", lambda: Navigator(pc.nav), run, repeats, "epoch", "Navigator.update")


def bench_mavlink(inp: Inputs, repeats: int) -> Result:
    def run(mc: MavComponent) -> int:
        on = mc.on_epoch
        for e in inp.epochs:
            on(e)
        return len(inp.epochs)
    return measure("mavlink", lambda: MavComponent(Identity.vehicle(), Rates()), run, repeats, "epoch",
                   "MavComponent.on_epoch, default Rates()")


def bench_pipeline(inp: Inputs, repeats: int) -> list[Result]:
    """The pure core as configured (sensor level: one estimator on the virtual IMU), and at output level
    (paper Figs. 6, 8: an estimator and a navigator per IMU as well, outputs fused)."""
    pc = pipeline_config(inp.cfg, calibrations={})
    po = dataclasses.replace(pc, fusion=dataclasses.replace(pc.fusion, level="output"))

    def run(p: Pipeline) -> int:
        step = p.step
        for ev in inp.events:
            step(ev)
        return p.epochs
    return [measure("pipeline", lambda: Pipeline(pc), run, repeats, "epoch",
                    "Pipeline.step: fusion + estimator + nav, no decode/MAVLink"),
            measure("pipeline_output_level", lambda: Pipeline(po), run, repeats, "epoch",
                    "the same at fusion level 'output': + an estimator and a navigator per IMU")]


def bench_replay(inp: Inputs, repeats: int) -> Result:
    wire = inp.wire
    chunks = [wire[i:i + CHUNK] for i in range(0, len(wire), CHUNK)]

    def setup() -> tuple:
        return StreamDecoder(), Session(inp.cfg, calibrations={})

    def run(st: tuple) -> int:
        dec, ses = st
        feed, on = dec.feed, ses.on_event
        for c in chunks:
            for ev in feed(c):
                on(ev, dec.counters.errors)
        return ses.epochs
    return measure("replay", setup, run, repeats, "epoch",
                   "decode + Session.on_event (core + MAVLink), 2-IMU epoch")


def bench_paced(inp: Inputs, seconds: float, frame_rate_hz: float = 800.0) -> list[Result]:
    """The replay loop paced like the live service: one frame every 1/800 s (2 × 400 Hz), sleeping in
    between, in this process. Process CPU time per epoch outside the sleeps (the same code as ``replay``
    but started cold after every sleep: other processes and the kernel have used the caches meanwhile),
    and inside them (the sleep → wake-up cycles). Wall-clock paced: a single run of ``seconds``."""
    frames = inp.frames[:max(2, int(seconds * frame_rate_hz))]
    dec, ses = StreamDecoder(), Session(inp.cfg, calibrations={})
    feed, on = dec.feed, ses.on_event
    c_sleep = 0
    t0 = time.monotonic()
    c0 = time.process_time_ns()
    for i, f in enumerate(frames):
        d = t0 + i / frame_rate_hz - time.monotonic()
        if d > 0:
            cs = time.process_time_ns()
            time.sleep(d)
            c_sleep += time.process_time_ns() - cs
        for ev in feed(f, 0.0):
            on(ev, 0)
    c = time.process_time_ns() - c0
    n = max(ses.epochs, 1)
    work = (c - c_sleep) / 1000.0 / n
    wake = c_sleep / 1000.0 / n
    return [Result("replay_paced", work, "epoch", n, 0.0, "replay paced at 800 frames/s: CPU outside the sleeps",
                   work),
            Result("paced_wakeups", wake, "epoch", n, 0.0, "... and in its sleep/wake-up cycles (2 per epoch)",
                   wake)]


def run_all(quick: bool = False, rate_hz: float = 100.0) -> dict[str, Any]:
    duration = 20.0 if quick else 60.0
    repeats = 3 if quick else 7
    t0 = time.perf_counter()
    inp = make_inputs(duration, rate_hz)
    res: list[Result] = []
    res += bench_decode(inp, repeats)
    res += bench_estimators(inp, repeats)
    res.append(bench_fusion(inp, repeats))
    res.append(bench_nav(inp, repeats))
    res.append(bench_mavlink(inp, repeats))
    res += bench_pipeline(inp, repeats)
    res.append(bench_replay(inp, repeats))
    res += bench_paced(inp, 2.5 if quick else 7.5)
    res += bench_peers(inp, repeats, ahrs_limit=500 if quick else 2000)
    by = {r.name: r for r in res}
    return {"input": f"sim flight {duration:g} s, 2 IMU x {inp.rate_hz:g} Hz, {len(inp.epochs)} epochs, "
                     f"{inp.n_frames} frames", "repeats": repeats, "results": [r.as_dict() for r in res],
            "epochs_per_s": 1e6 / by["replay"].us if by["replay"].us > 0 else float("nan"),
            "elapsed_s": time.perf_counter() - t0}


def profile_replay(inp: Inputs, top: int = 40) -> list[dict[str, Any]]:
    """cProfile of the replay loop (decode + Session.on_event): per function its share of the profiled
    self time and that share of the *unprofiled* replay CPU cost measured just before (µs per epoch). The
    profiler's per-call overhead inflates functions that are called often and do little, so the µs
    column is an attribution of the real cost, not a measurement of each function."""
    import cProfile
    import pstats
    base = bench_replay(inp, 5).cpu_us
    wire = inp.wire
    chunks = [wire[i:i + CHUNK] for i in range(0, len(wire), CHUNK)]
    dec, ses = StreamDecoder(), Session(inp.cfg, calibrations={})
    pr = cProfile.Profile()
    pr.enable()
    for c in chunks:
        for ev in dec.feed(c):
            ses.on_event(ev, dec.counters.errors)
    pr.disable()
    st = pstats.Stats(pr).stats  # type: ignore[attr-defined]
    total = sum(v[2] for v in st.values()) or 1.0
    n = max(ses.epochs, 1)
    rows = sorted(((v[2], k, v[0]) for k, v in st.items()), reverse=True)[:top]
    out = []
    for tt, (path, line, func), calls in rows:
        short = "/".join(path.split("/")[-2:]) if "/" in path else path
        out.append({"function": f"{short}:{line}({func})", "share": tt / total, "us_per_epoch": tt / total * base,
                    "calls_per_epoch": calls / n})
    return out


def compare(tree: str, rounds: int, quick: bool, rate_hz: float = 100.0) -> int:
    """A/B of this checkout against the package in ``tree`` (a patched copy): ``rounds`` alternating
    child runs each, CPU µs per stage (process time: steadier than wall time on a shared machine),
    median over the rounds, and the change in %."""
    import subprocess
    here = os.path.abspath(__file__)
    runs: dict[str, list[dict[str, float]]] = {"this": [], "tree": []}
    for _ in range(rounds):
        for key in ("tree", "this"):
            env = dict(os.environ)
            env.pop("VIMU_TREE", None)
            if key == "tree":
                env["VIMU_TREE"] = os.path.abspath(tree)
            cp = subprocess.run([sys.executable, here, "--json", "--rate", f"{rate_hz:g}"]
                                + (["--quick"] if quick else []), env=env,
                                capture_output=True, text=True, timeout=1800)
            if cp.returncode != 0:
                print(cp.stderr[-2000:], file=sys.stderr)
                return 1
            out = json.loads(cp.stdout.strip().splitlines()[-1])
            runs[key].append({r["name"]: r["cpu_us"] for r in out["results"]})
    print(f"CPU µs per unit, median of {rounds} alternating runs: this checkout vs {tree}")
    for name in runs["this"][0]:
        a = statistics.median(r[name] for r in runs["this"])
        b = statistics.median(r[name] for r in runs["tree"])
        print(f"  {name:22s} {a:9.2f} {b:9.2f}  {100 * (b - a) / a:+6.1f} %")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--compare", metavar="DIR", help="A/B against the vimu_mav package under DIR (CPU time)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating runs per side for --compare")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--rate", type=float, default=100.0, help="board poll rate per IMU, Hz (input of the stages)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--profile", action="store_true",
                    help="profile the replay loop instead: self-time shares scaled to the unprofiled µs/epoch")
    args = ap.parse_args()
    if args.compare:
        return compare(args.compare, args.rounds, args.quick, args.rate)
    if args.profile:
        inp = make_inputs(20.0 if args.quick else 60.0, args.rate)
        rows = profile_replay(inp)
        print(f"replay profile, {len(inp.epochs)} epochs; µs/epoch = share × unprofiled replay CPU µs/epoch")
        for r in rows:
            print(f"{100 * r['share']:5.1f}%  {r['us_per_epoch']:6.2f} µs/epoch  {r['calls_per_epoch']:5.2f} "
                  f"calls/epoch  {r['function']}")
        return 0
    out = run_all(args.quick, args.rate)
    if args.json:
        print(json.dumps(out))
        return 0
    print(out["input"])
    for r in out["results"]:
        print(f"{r['name']:22s} {r['us']:9.2f} µs/{r['unit']:7s} (CPU {r['cpu_us']:8.2f}) "
              f"±{100 * r['spread']:4.0f}%  {r['note']}")
    print(f"replay: {out['epochs_per_s']:.0f} epochs/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
