"""How soon any threshold on the slow gyro statistic could catch the simulator's bias ramp, given the
nominal flight in which it must not fire (issue 6 asks for an exclusion within 1 s of the onset).

A ramp starts from zero, so its latency is set by the healthy IMUs' own disagreement. This script
measures that bound on the boards of ``bench/faults.py``. Per board (seeds 0..N−1):

* a nominal run of ``--nominal`` seconds (default 330, of which the first 30 s are left out: 6 boards
  are 30 minutes). It records the largest slow statistic e_slow that two healthy IMUs reach:
  |LP_τ(r) − dead zone| / threshold, the service's own, ``VirtualImu.gate_statistics``. r is the
  residual between the two aligned, offset-corrected gyros; the gate fires once e_slow's excess over 1
  persists;
* a ramp run on each IMU in turn: the simulator's ``gyro_bias_ramp`` at 0.2 °/s per s per axis
  (0.35 °/s² as a norm), from 15 s. It records e_slow from the onset until an IMU is excluded (the
  healthy one set aside by a hold included).

Per ramp it prints:

* when e_slow passes the gate's 1;
* when it passes the largest nominal value of any board: the lowest threshold that stayed silent through
  those minutes, with no margin and no persistence, so no threshold on this statistic can detect sooner;
* e_slow's value 1 s after the onset, against that peak;
* when the service actually set an IMU aside (excluded it, or held the other alone).

The same bound is then printed for statistics shaped like the ramp. The first-order low-pass is replaced
by a filter matched to a ramp that began L s ago (FIR weights ∝ L − age over the last L s, scaled so
that a ramp's output is its bias now). The dead zone and threshold are kept. These show whether a
detector tuned to the ramp's shape would buy the time that the low-pass costs.

    python bench/ramp_bound.py                    # flight, 6 boards, 30 nominal minutes
    python bench/ramp_bound.py --scenario hover
    python bench/ramp_bound.py --seeds 3 --nominal 150
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import dataclass

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import fusion_gain
from vimu_mav.fusion import FusionParams
from vimu_mav.pipeline import Pipeline, PipelineConfig
from vimu_mav.samples import Health
from vimu_mav.sim import BoardSim, SimConfig

T_ONSET_S = 15.0
RAMP_DPS_S = 0.2           # per sensor axis (faults.py's "gyro ramp 0.35 dps/s")
MATCHED_L_S = (1.0, 2.0, 3.0)


@dataclass
class Trace:
    """Per-epoch slow-gate quantities of one session (two IMUs, pair epochs only)."""

    t_s: np.ndarray          # board time, s
    e_slow: np.ndarray       # the service's slow statistic (IMU 0's; equal for the pair)
    r: np.ndarray            # (N, 3) residual y0 − y1 of the offset-corrected body gyros, rad/s
    dz: np.ndarray           # (N, 3) the slow gate's per-axis skew dead zone, rad/s
    thr: np.ndarray          # (N,) fixed + scale allowance, rad/s
    t_aside_s: float         # first time an IMU was EXCLUDED (a hold included; inf: never)


def trace(cfg: SimConfig) -> Trace:
    """Run one session through the service's pure core and record the slow gate's inputs and output."""
    sim = BoardSim(cfg)
    events = fusion_gain.decode(sim)
    truth = sim.truth()
    pc = PipelineConfig(mounts=tuple(fusion_gain.mounts_from_sim(sim, truth, True)), estimator="quaternion",
                        estimator_params=fusion_gain.service_estimator_params("quaternion"), fusion=FusionParams())
    pipe = Pipeline(pc)
    vi = pipe.fusion
    t, es, r, dz, thr = [], [], [], [], []
    t_aside = math.inf
    for s in events:
        out = pipe.step_sample(s)
        if not out:
            continue
        tt = out[-1].t_us * 1e-6
        if t_aside == math.inf and any(h.state == Health.EXCLUDED for h in vi.health):
            t_aside = tt
        bodies = vi.last_bodies
        if bodies[0] is None or bodies[1] is None:
            continue                     # a split epoch: no pair residual
        g0 = np.subtract(bodies[0].gyr_rads, vi.gyr_offset_rads(0))
        g1 = np.subtract(bodies[1].gyr_rads, vi.gyr_offset_rads(1))
        fixed, scale, _ = vi.slow_gate_threshold()
        t.append(tt)
        es.append(vi.gate_statistics(0)[1])
        r.append(g0 - g1)
        dz.append(vi.slow_skew_allowance())
        thr.append(fixed + scale)
    return Trace(np.array(t), np.array(es), np.array(r), np.array(dz), np.array(thr), t_aside)


def matched(tr: Trace, length_s: float, rate_hz: float) -> np.ndarray:
    """The slow statistic with its low-pass replaced by a filter matched to a ramp begun ``length_s`` ago:
    FIR weights w_j ∝ (L − j·T) over the last L s, scaled so that a ramp's output is its bias now (Σ w_j
    (L − j·T) = L); then the gate's own dead zone and threshold."""
    T = 1.0 / rate_hz
    n = int(round(length_s * rate_hz))
    ramp = length_s - np.arange(n) * T          # a ramp begun L s ago, newest sample first
    w = ramp * length_s / np.sum(ramp * ramp)
    y = np.stack([np.convolve(tr.r[:, c], w, mode="full")[: len(tr.r)] for c in range(3)], axis=1)
    y = np.sign(y) * np.maximum(np.abs(y) - tr.dz, 0.0)
    return np.linalg.norm(y, axis=1) / tr.thr


def first_above(t: np.ndarray, x: np.ndarray, level: float, t0: float, t_end: float) -> float:
    """Time after ``t0`` at which ``x`` first exceeds ``level`` before ``t_end`` (NaN: not before it)."""
    i = np.flatnonzero((t >= t0) & (t < t_end) & (x > level))
    return float(t[i[0]] - t0) if len(i) else math.nan


def value_at(t: np.ndarray, x: np.ndarray, t_at: float) -> float:
    i = int(np.searchsorted(t, t_at))
    return float(x[min(i, len(x) - 1)])


def fmt(xs: list[float]) -> str:
    a = np.array(xs, dtype=float)
    ok = a[np.isfinite(a)]
    miss = len(a) - len(ok)
    s = f"mean {ok.mean():.2f} s, min {ok.min():.2f}, max {ok.max():.2f}" if len(ok) else "none"
    return s + (f" ({miss} of {len(a)} not before the service set an IMU aside)" if miss else "")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--nominal", type=float, default=330.0,
                    help="nominal seconds per board (the first --settle left out)")
    ap.add_argument("--scenario", default="flight")
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--settle", type=float, default=30.0, help="nominal seconds left out at the start")
    args = ap.parse_args(argv)
    rate = dict(rate_hz=args.rate, odr_hz=args.rate if args.rate > 100.0 else None)
    nominal = [trace(SimConfig(scenario=args.scenario, duration_s=args.nominal, seed=s, n_imu=2, **rate))
               for s in range(args.seeds)]
    ramps = [(s, k, trace(SimConfig(scenario=args.scenario, duration_s=T_ONSET_S + 11.0, seed=s, n_imu=2,
                                    faults=(f"{k}:gyro_bias_ramp:{T_ONSET_S:g}:{T_ONSET_S + 11.0:g}:"
                                            f"{RAMP_DPS_S:g}",), **rate)))
             for s in range(args.seeds) for k in (0, 1)]
    minutes = args.seeds * (args.nominal - args.settle) / 60.0
    print(f"# slow gyro statistic, {args.scenario}, 2 IMUs at {args.rate:g} Hz: {args.seeds} boards x "
          f"{args.nominal - args.settle:g} s nominal ({minutes:.0f} min), ramp {RAMP_DPS_S * math.sqrt(3):.2f} deg/s^2 "
          f"from {T_ONSET_S:g} s on each IMU")

    def peak(x: np.ndarray, tr: Trace) -> float:
        return float(x[tr.t_s >= args.settle].max())

    pk = [peak(tr.e_slow, tr) for tr in nominal]
    p = max(pk)
    print(f"nominal peak of e_slow per board: {' '.join(f'{x:.3f}' for x in pk)}; largest {p:.3f} "
          f"(the gate is at 1)")
    at_gate = [first_above(tr.t_s, tr.e_slow, 1.0, T_ONSET_S, tr.t_aside_s) for _, _, tr in ramps]
    at_peak = [first_above(tr.t_s, tr.e_slow, p, T_ONSET_S, tr.t_aside_s) for _, _, tr in ramps]
    at_1s = [value_at(tr.t_s, tr.e_slow, T_ONSET_S + 1.0) for _, _, tr in ramps]
    aside = [tr.t_aside_s - T_ONSET_S for _, _, tr in ramps]
    print(f"ramp: e_slow passes the gate (1): {fmt(at_gate)}")
    bias = RAMP_DPS_S * math.sqrt(3.0) * np.nanmean(at_peak)
    print(f"ramp: e_slow passes the nominal peak {p:.3f} (the earliest any threshold on it could fire): "
          f"{fmt(at_peak)}; the ramp's bias then {bias:.2f} deg/s on average")
    print(f"ramp: e_slow 1 s after the onset: mean {np.mean(at_1s):.3f}, max {np.max(at_1s):.3f} "
          f"(against the nominal peak {p:.3f})")
    print(f"ramp: the service set an IMU aside: {fmt(aside)}")
    for L in MATCHED_L_S:
        pk_l = max(peak(matched(tr, L, args.rate), tr) for tr in nominal)
        lat = [first_above(tr.t_s, matched(tr, L, args.rate), pk_l, T_ONSET_S, tr.t_aside_s) for _, _, tr in ramps]
        print(f"ramp-matched filter, L = {L:g} s: nominal peak {pk_l:.3f}; the ramp passes it: {fmt(lat)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
