#!/usr/bin/env python3
"""The bridge over a silence of the link: the rotation it gives against the true one, on real and simulated motion.

    python bench/bridge.py [--gaps 0.1,0.2,0.5,1] [--seeds 3] [--no-sim] [--filter [--filter-gaps 0.25,0.45,0.75,1]]

After a silence of every IMU the pipeline turns the attitude through it by the trapezoid of the virtual
IMU's rates either side, each side the mean of a pair of epochs (``pipeline.GapBridge``,
``QuatFilter.bridge``). This script evaluates that rule on unbroken recordings: for gaps of G s placed
every few samples inside motion, the angle between the body's true rotation over the gap and

- ``stale``: none (the attitude before the gap; without a bridge the filter went on from it),
- ``hold``: the rate of the pair before the gap held through it,
- ``trap 1``: the trapezoid of the single samples either side,
- ``trap 2``: the trapezoid of the pairs (the service's rule),

as RMS over the gaps (degrees), and for the service's rule the share of gaps whose error is within twice
the σ the estimator adds to its variance (|Δω| · G / 2, Δω the change of the pairs' rate across the gap).

Then (``--filter``, BROAD only) the estimator itself through a gap: the service's ``QuatFilter`` on the
trial's samples with G s of them left out, from onsets every 9 s inside motion, and the RMSE of its
inclination and total attitude error over the 10 s after the gap (degrees, against the optical truth),
beside the same run without the gap, for four ways through it: ``stale`` (none), ``bridge`` (the
bridge alone: the service up to ``restart_gap_s``), ``restart`` (the bridge, then ``restart`` with the
prior (0.25 s / G)² s: the service from ``restart_gap_s`` to ``bridge_max_s``) and ``restart stale``
(the restart from the attitude before the gap: the service beyond ``bridge_max_s``).

Data: the BROAD trials in ``../shared/data/broad`` (IMU at 285.7 Hz, averaged in blocks of 3 to 95 Hz as
a BNO055 at 100 Hz delivers; optical truth; only ``movement`` samples with a valid reference) and the
simulator's flight and hover (the virtual IMU of two IMUs at 100 Hz through the service's ``Pipeline``,
each with its BNO055-like noise and vibration; truth from the simulator).
"""
from __future__ import annotations

import argparse
import glob
import os
import sys

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from broad import Q_ENU_NED, qconj, qmul  # noqa: E402
from fusion_gain import decode, mounts_from_sim, service_estimator_params  # noqa: E402
from vimu_mav.ahrs import QuatFilter  # noqa: E402
from vimu_mav.pipeline import GapBridge, Pipeline, PipelineConfig  # noqa: E402
from vimu_mav.sim import BoardSim, SimConfig  # noqa: E402

BROAD = os.path.join(ROOT, "..", "shared", "data", "broad")


def _exp(th: np.ndarray) -> np.ndarray:
    """Quaternions of rotation vectors (N, 3)."""
    n = np.maximum(np.linalg.norm(th, axis=-1, keepdims=True), 1e-15)
    return np.concatenate([np.cos(0.5 * n), th / n * np.sin(0.5 * n)], -1)


def _angle_deg(q: np.ndarray) -> np.ndarray:
    return np.degrees(2.0 * np.arccos(np.clip(np.abs(q[..., 0]), 0.0, 1.0)))


def evaluate(t_s: np.ndarray, gyr_rads: np.ndarray, q_true: np.ndarray, gap_s: float, stride: int
             ) -> tuple[int, float, float, float, float, float]:
    """(gaps, RMS deg of stale, hold, trap 1, trap 2, share of trap 2 within 2σ) for gaps of ``gap_s``.
    ``q_true[i]`` is the body -> earth truth at ``t_s[i]`` (NaN where there is none)."""
    i0 = np.arange(2, len(t_s) - 2, stride)
    i1 = np.searchsorted(t_s, t_s[i0] + gap_s)          # the first epoch after the gap
    keep = i1 < len(t_s) - 2
    i0, i1 = i0[keep], i1[keep]
    rel = qmul(qconj(q_true[i0]), q_true[i1])           # the true rotation over the gap (body frame)
    ok = np.all(np.isfinite(rel), axis=1)
    i0, i1, rel = i0[ok], i1[ok], rel[ok]
    h = (t_s[i1] - t_s[i0])[:, None]
    before = 0.5 * (gyr_rads[i0 - 1] + gyr_rads[i0])     # the pair before, the pair after (GapBridge)
    after = 0.5 * (gyr_rads[i1] + gyr_rads[i1 + 1])

    def err(rate: np.ndarray) -> np.ndarray:
        return _angle_deg(qmul(qconj(_exp(rate * h)), rel))

    e2 = err(0.5 * (before + after))
    sigma = np.degrees(np.linalg.norm(after - before, axis=1)) * h[:, 0] / 2.0
    rms = lambda e: float(np.sqrt(np.mean(e ** 2)))     # noqa: E731
    return (len(i0), rms(_angle_deg(rel)), rms(err(before)), rms(err(0.5 * (gyr_rads[i0] + gyr_rads[i1]))),
            rms(e2), float(np.mean(e2 <= 2.0 * sigma)))


def broad_series(path: str) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    """(trial, t s, gyro rad/s, truth) of a BROAD trial at a third of its rate (block means)."""
    d = np.load(path)
    fs = float(d["sampling_rate"])
    n = len(d["imu_gyr"]) // 3
    g = d["imu_gyr"][:n * 3].reshape(n, 3, 3).mean(1)
    q = d["opt_quat"][2:n * 3:3].copy()                 # (the block's last instant)
    q[~d["movement"][2:n * 3:3]] = np.nan
    return os.path.basename(path)[:-4], np.arange(n) * 3.0 / fs, g, q


def sim_series(scenario: str, seed: int) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    """(name, epoch t s, virtual IMU gyro rad/s, truth) of a 40 s simulated run, 2 × 100 Hz."""
    sim = BoardSim(SimConfig(scenario=scenario, duration_s=40.0, seed=seed, n_imu=2))
    truth = sim.truth()
    pipe = Pipeline(PipelineConfig(mounts=tuple(mounts_from_sim(sim, truth))))
    eps = [e for s in decode(sim) for e in pipe.step_sample(s)]
    t = np.array([e.t_us for e in eps]) * 1e-6
    g = np.array([e.virtual.gyr_rads for e in eps])
    k = np.clip(np.searchsorted(truth["t_us"], t * 1e6), 0, len(truth["t_us"]) - 1)
    q = truth["q_nb"][k].copy()
    q[t < 6.0] = np.nan                                 # (the start-up rest)
    return f"{scenario} seed {seed}", t, g, q


def broad_blocks(path: str) -> tuple[str, float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(trial, period s, gyro rad/s, specific force m/s², field µT, truth IMU -> NED or NaN) of a BROAD
    trial in blocks of 3 samples (the means; the field and the truth at the block's last instant)."""
    d = np.load(path)
    n = len(d["imu_gyr"]) // 3
    mean = lambda x: x[:n * 3].reshape(n, 3, 3).mean(1)     # noqa: E731
    q = qmul(qconj(Q_ENU_NED), d["opt_quat"][2:n * 3:3])    # (Q_ENU_NED is its own inverse up to sign)
    q[~d["movement"][2:n * 3:3]] = np.nan
    return (os.path.basename(path)[:-4], 3.0 / float(d["sampling_rate"]), mean(d["imu_gyr"]), mean(d["imu_acc"]),
            d["imu_mag"][2:n * 3:3], q)


def run_through_gap(dt: float, gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray, gap: tuple[int, int] | None,
                    mode: str) -> np.ndarray:
    """The service's QuatFilter on the samples, those in [gap[0], gap[1]) left out; at gap[1] the ``mode``
    (stale / bridge / restart / restart stale). Returns its attitude (IMU -> NED) at every sample."""
    est = QuatFilter(service_estimator_params("quaternion"))
    br = GapBridge()
    g, a, m = gyr.tolist(), acc.tolist(), mag.tolist()
    i0, i1 = gap if gap else (-1, -1)
    out = np.empty((len(g), 4))
    for i in range(len(g)):
        if i0 <= i < i1:
            out[i] = est.quat
            continue
        h = (i1 - i0 + 1) * dt
        if i == i1:
            br.begin(tuple(g[i]), h)
        elif i == i1 + 1 and mode != "stale":
            br.after.append(tuple(g[i]))
            rate, spread, h = br.take()
            if mode != "restart stale":
                est.bridge(rate, h, spread)
            if mode != "bridge":
                est.restart((PipelineConfig.restart_gap_s / h) ** 2)
        else:
            br.before.append(tuple(g[i]))
        if i != i1:                                 # (the pipeline's first epoch after a gap sets the clock)
            est.update(g[i], a[i], m[i], dt)
        out[i] = est.quat
    return out


def _incl_total_deg(q: np.ndarray, q_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """BROAD's inclination and total error of q_est ⊗ q_true* (earth frame), deg."""
    e = qmul(q, qconj(q_true))
    w = np.abs(e[:, 0]).clip(0.0, 1.0)
    return (np.degrees(2.0 * np.arccos(np.sqrt(e[:, 0] ** 2 + e[:, 3] ** 2).clip(0.0, 1.0))),
            np.degrees(2.0 * np.arccos(w)))


def filter_table(gaps: list[float]) -> None:
    modes = ("stale", "bridge", "restart", "restart stale")
    print("\nthe estimator through a gap on BROAD: RMSE over the 10 s after it, inclination / total deg, "
          "mean over the onsets")
    print(f"{'trial':<46} {'gap s':>5} {'runs':>4} {'no gap':>11} " + " ".join(f"{m:>13}" for m in modes))
    for path in sorted(glob.glob(os.path.join(BROAD, "*.npz"))):
        name, dt, g, a, m, qt = broad_blocks(path)
        base = _incl_total_deg(run_through_gap(dt, g, a, m, None, "stale"), qt)
        for gap in gaps:
            rows = []
            for t0 in np.arange(20.0, len(g) * dt - 15.0, 9.0):
                i0 = int(t0 / dt)
                i1 = i0 + int(round(gap / dt))
                w = np.arange(i1, i1 + int(10.0 / dt))
                w = w[np.isfinite(qt[w, 0])]
                if len(w) < 200:
                    continue
                row = [[float(np.sqrt(np.mean(x[w] ** 2))) for x in base]]
                for mode in modes:
                    err = _incl_total_deg(run_through_gap(dt, g, a, m, (i0, i1), mode), qt)
                    row.append([float(np.sqrt(np.mean(x[w] ** 2))) for x in err])
                rows.append(row)
            r = np.mean(rows, axis=0)
            print(f"{name:<46} {gap:5.2f} {len(rows):4d} " + " ".join(f"{x[0]:6.2f}/{x[1]:6.2f}" for x in r),
                  flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gaps", default="0.1,0.2,0.5,1", help="gap lengths, s")
    ap.add_argument("--seeds", type=int, default=3, help="simulated boards per scenario")
    ap.add_argument("--no-sim", action="store_true", help="BROAD only")
    ap.add_argument("--filter", action="store_true", help="then the estimator through gaps on BROAD")
    ap.add_argument("--filter-gaps", default="0.25,0.45,0.75,1", help="their lengths, s")
    args = ap.parse_args(argv)
    gaps = [float(g) for g in args.gaps.split(",")]
    series = [broad_series(p) for p in sorted(glob.glob(os.path.join(BROAD, "*.npz")))]
    if not series:
        print(f"no BROAD trials under {os.path.normpath(BROAD)}")
    if not args.no_sim:
        series += [sim_series(sc, s) for sc in ("flight", "hover") for s in range(args.seeds)]
    print("rotation error of the bridge over a gap, RMS deg (stale: none; hold: the rate before; trap 1 / 2:\n"
          "the trapezoid of single samples / of pairs); in 2 sigma: the share of gaps with trap 2's error <= |dw| G")
    print(f"{'recording':<46} {'gap s':>5} {'gaps':>5} {'stale':>7} {'hold':>7} {'trap 1':>7} {'trap 2':>7} "
          f"{'in 2 sigma':>10}")
    for name, t, g, q in series:
        for gap in gaps:
            n, st, ho, t1, t2, share = evaluate(t, g, q, gap, 7)
            print(f"{name:<46} {gap:5.2f} {n:5d} {st:7.2f} {ho:7.2f} {t1:7.2f} {t2:7.2f} {share:10.2f}", flush=True)
    if args.filter:
        filter_table([float(g) for g in args.filter_gaps.split(",")])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
