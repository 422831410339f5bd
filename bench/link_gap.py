"""A link outage: the attitude after every IMU was silent, bridged, restarted or continued, against truth.

Two IMUs, 2 × 100 Hz (``--rate``). The whole link drops out (``link:drop``, every frame lost) for G s,
from an onset that moves with the board (12 + 1.3 × seed s), so that the outages fall in different
phases of the manoeuvres. The body turns while no sample arrives. Three modes of the estimator on the virtual IMU:

- ``service``: the service's defaults. A silence longer than ``PipelineConfig.max_dt_s`` and up to
  ``bridge_max_s`` (0.5 s) is bridged (``QuatFilter.bridge``: the attitude turns by the trapezoid of the
  rates either side); one longer than ``restart_gap_s`` (or ``--restart-gap``) restarts the estimators
  (``QuatFilter.restart``: the inclination and the heading as running means of their references, in which
  the attitude before the restart, bridged or not, counts as (restart_gap_s / G)² s of samples).
  ``--no-bridge`` runs it without the bridge, ``--bridge-max`` with another limit. (The silence is G
  plus a sample period: the 0.5 s outage is not bridged.)
- ``bridge``: the bridge without the restart (beyond ``bridge_max_s`` the same as ``stale``);
- ``stale``: neither: the estimator goes on from the attitude it had before the outage.

Per outage length the script prints the body's turn over the outage (truth); per mode the mean attitude
error over the first second after it, the RMSE over the 10 s after it (beside the same board's RMSE over
those 10 s without the outage) and the largest error; then the share of the 10 s in which the inclination
error was within twice the standard deviation the estimator reports (ODOMETRY's covariance), and in how
many of the runs an IMU was excluded.

    python bench/link_gap.py                       # flight, 6 boards
    python bench/link_gap.py --scenario hover --gaps 0.2,0.5,1
    python bench/link_gap.py --rate 400 --gaps 0.12,0.2     # 2 × 400 Hz (AMG, ODR 400 Hz)
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from fusion_gain import _decl_quat, _qmul_rows, decode, inclination_deg, mounts_from_sim, quat_angle_deg, rmse, \
    service_estimator_params
from vimu_mav.pipeline import Pipeline, PipelineConfig
from vimu_mav.sim import BoardSim, SimConfig

DURATION_S = 32.0
AFTER_S = 10.0


def run(scenario: str, seed: int, gap: tuple[float, float] | None, restart_gap_s: float,
        bridge_max_s: float = PipelineConfig.bridge_max_s, rate_hz: float = 100.0) -> tuple:
    """(epoch times s, attitude error deg, truth dict, restarts, inclination error deg, the inclination's
    standard deviation the estimator reports deg, IMU exclusions) of the virtual IMU's estimator."""
    faults = (f"link:drop:{gap[0]:g}:{gap[1]:g}:1",) if gap else ()
    cfg = SimConfig(scenario=scenario, duration_s=DURATION_S, seed=seed, n_imu=2, faults=faults, rate_hz=rate_hz,
                    odr_hz=rate_hz if rate_hz > 100.0 else None)
    sim = BoardSim(cfg)
    events = decode(sim)
    truth = sim.truth()
    pc = PipelineConfig(mounts=tuple(mounts_from_sim(sim, truth)),
                        estimator_params=service_estimator_params("quaternion"), restart_gap_s=restart_gap_s,
                        bridge_max_s=bridge_max_s)
    pipe = Pipeline(pc)
    ts, qf, var = [], [], []
    excl = 0
    for s in events:
        for e in pipe.step_sample(s):
            ts.append(e.t_us * 1e-6)
            qf.append(e.nav.q_nb)
            var.append(e.nav.att_var[0] + e.nav.att_var[1])
            excl += sum("EXCLUDED" in x for x in e.events)
    t = np.array(ts)
    tu = truth["t_us"]
    i = np.clip(np.searchsorted(tu, t * 1e6, "right") - 1, 0, len(tu) - 1)
    q = _qmul_rows(_decl_quat(truth), np.array(qf))
    err = quat_angle_deg(q, truth["q_nb"][i])
    return t, err, truth, pipe.restarts, inclination_deg(q, truth["q_nb"][i]), np.degrees(np.sqrt(var)), excl


def turn_deg(truth: dict, t0: float, t1: float) -> float:
    """The body's rotation angle from t0 to t1 (truth), degrees."""
    tu = truth["t_us"]
    i0, i1 = (int(np.searchsorted(tu, x * 1e6)) for x in (t0, t1))
    q = truth["q_nb"]
    return float(quat_angle_deg(q[i0:i0 + 1], q[min(i1, len(q) - 1)][None, :])[0])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="flight", choices=("flight", "hover"))
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--gaps", default="0.2,0.5,1,2,5", help="outage lengths, s")
    ap.add_argument("--restart-gap", type=float, default=PipelineConfig.restart_gap_s,
                    help="PipelineConfig.restart_gap_s of the service mode (default: the service's)")
    ap.add_argument("--rate", type=float, default=100.0,
                    help="board poll rate per IMU, Hz (above 100 Hz the chips run AMG at that ODR)")
    ap.add_argument("--no-bridge", action="store_true", help="the service mode without the bridge")
    ap.add_argument("--bridge-max", type=float, default=PipelineConfig.bridge_max_s,
                    help="PipelineConfig.bridge_max_s of the service and bridge modes (default: the service's)")
    args = ap.parse_args(argv)
    gaps = [float(g) for g in args.gaps.split(",")]
    bm = args.bridge_max
    modes = (("service", args.restart_gap, 0.0 if args.no_bridge else bm), ("bridge", 1e9, bm), ("stale", 1e9, 0.0))
    print(f"{args.scenario}, {args.seeds} boards, 2 x {args.rate:g} Hz; service: "
          f"{'no bridge' if args.no_bridge else f'bridge up to {bm:g} s'}, restart after a silence > "
          f"{args.restart_gap:g} s, "
          f"the attitude before it worth ({args.restart_gap:g} s / silence)^2 s")
    names = " ".join(f"{m[0]:>7}" for m in modes)
    print(f"{'gap s':>6} {'turn deg':>8} {'restarts':>8} | first s: {names} | 10 s RMSE: {names} {'no gap':>7} | "
          f"max: {names}")
    base = {}
    for seed in range(args.seeds):
        t, e, *_ = run(args.scenario, seed, None, args.restart_gap, rate_hz=args.rate)
        base[seed] = (t, e)
    second = []
    for g in gaps:
        rows = []
        excluded = [0] * len(modes)
        for seed in range(args.seeds):
            t0 = 12.0 + 1.3 * seed
            t1 = t0 + g
            win1 = (t1, t1 + 1.0)
            win = (t1, t1 + AFTER_S)
            row = []
            for j, (_, rg, bmax) in enumerate(modes):
                t, e, truth, n, inc, sd, ex = run(args.scenario, seed, (t0, t1), rg, bmax, args.rate)
                m1 = (t >= win1[0]) & (t < win1[1])
                m = (t >= win[0]) & (t < win[1])
                row.append([float(e[m1].mean()), rmse(e[m]), float(e[m].max()), n,
                            float(np.mean(inc[m] <= 2.0 * sd[m]))])
                excluded[j] += ex > 0
            tb, eb = base[seed]
            mb = (tb >= win[0]) & (tb < win[1])
            rows.append((turn_deg(truth, t0, t1), row, rmse(eb[mb])))
        turn = np.mean([r[0] for r in rows])
        a = np.array([r[1] for r in rows])              # (board, mode, metric)
        nogap = np.mean([r[2] for r in rows])
        col = lambda k, f: " ".join(f"{f(a[:, j, k]):7.2f}" for j in range(len(modes)))   # noqa: E731
        print(f"{g:6.2f} {turn:8.1f} {int(a[:, 0, 3].sum()):8d} | {'':8} {col(0, np.mean)} | {'':10} "
              f"{col(1, np.mean)} {nogap:7.2f} | {'':4} {col(2, np.max)}", flush=True)
        second.append((g, col(4, np.mean), " ".join(f"{x:7d}" for x in excluded)))
    print("means over the boards (turn, first second, 10 s RMSE), the largest error of any board (max)")
    l1, l2 = "inclination within 2 sigma:", "runs with an IMU excluded:"
    print(f"{'gap s':>6} | {l1} {names} | {l2} {names}")
    for g, share, ex in second:
        print(f"{g:6.2f} | {'':{len(l1)}} {share} | {'':{len(l2)}} {ex}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
