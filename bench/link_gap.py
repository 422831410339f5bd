"""A link outage: the attitude after every IMU was silent, restarted or continued, against ground truth.

Two IMUs, 2 × 100 Hz. The whole link drops out (``link:drop``, every frame lost) for G s, from an onset
that moves with the board (12 + 1.3 × seed s), so that the outages fall in different phases of the
manoeuvres. The body turns while no sample arrives: the estimators' attitude is stale when the samples
come back. A silence longer than ``PipelineConfig.restart_gap_s`` (the service's default, or
``--restart-gap``) restarts them (``QuatFilter.restart``: the inclination and the heading as running means
of their references, in which the stale attitude counts as (restart_gap_s / G)² s of samples); ``off``
goes on from the stale attitude. Per outage length the script prints the body's turn over the outage
(truth); over the first second after it and the 10 s after it, the mean and RMS attitude error of the
estimator on the virtual IMU with the restart and without it, beside the same board's RMSE over those
10 s without the outage; the largest error; and the share of the 10 s in which the inclination error
was within twice the standard deviation the estimator reports (ODOMETRY's covariance); and in how many
of the runs (with the restart and without it) an IMU was excluded.

    python bench/link_gap.py                       # flight, 6 boards
    python bench/link_gap.py --scenario hover --gaps 0.2,0.5,1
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


def run(scenario: str, seed: int, gap: tuple[float, float] | None, restart_gap_s: float) -> tuple:
    """(epoch times s, attitude error deg, truth dict, restarts, inclination error deg, the inclination's
    standard deviation the estimator reports deg, IMU exclusions) of the virtual IMU's estimator."""
    faults = (f"link:drop:{gap[0]:g}:{gap[1]:g}:1",) if gap else ()
    cfg = SimConfig(scenario=scenario, duration_s=DURATION_S, seed=seed, n_imu=2, faults=faults)
    sim = BoardSim(cfg)
    events = decode(sim)
    truth = sim.truth()
    pc = PipelineConfig(mounts=tuple(mounts_from_sim(sim, truth)),
                        estimator_params=service_estimator_params("quaternion"), restart_gap_s=restart_gap_s)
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
                    help="PipelineConfig.restart_gap_s of the restarted runs (default: the service's)")
    args = ap.parse_args(argv)
    gaps = [float(g) for g in args.gaps.split(",")]
    print(f"{args.scenario}, {args.seeds} boards, 2 x 100 Hz, restart after a silence > {args.restart_gap:g} s, "
          f"the stale attitude worth ({args.restart_gap:g} s / silence)^2 s")
    print(f"{'gap s':>6} {'turn deg':>9} {'restarts':>8} | {'first s: restart':>16} {'off':>7} | "
          f"{'10 s RMSE: restart':>18} {'off':>7} {'no gap':>7} | {'max: restart':>12} {'off':>7} | "
          f"{'2 sigma: restart':>15} {'off':>7} | {'excluded':>8}")
    base = {}
    for seed in range(args.seeds):
        t, e, *_ = run(args.scenario, seed, None, args.restart_gap)
        base[seed] = (t, e)
    for g in gaps:
        rows = []
        excluded = 0
        for seed in range(args.seeds):
            t0 = 12.0 + 1.3 * seed
            t1 = t0 + g
            win1 = (t1, t1 + 1.0)
            win = (t1, t1 + AFTER_S)
            row = []
            for rg in (args.restart_gap, 1e9):
                t, e, truth, n, inc, sd, ex = run(args.scenario, seed, (t0, t1), rg)
                m1 = (t >= win1[0]) & (t < win1[1])
                m = (t >= win[0]) & (t < win[1])
                row += [float(e[m1].mean()), rmse(e[m]), float(e[m].max()), n, float(np.mean(inc[m] <= 2.0 * sd[m]))]
                excluded += ex > 0
            tb, eb = base[seed]
            mb = (tb >= win[0]) & (tb < win[1])
            rows.append([turn_deg(truth, t0, t1)] + row + [rmse(eb[mb])])
        a = np.array(rows)
        print(f"{g:6.2f} {a[:, 0].mean():9.1f} {int(a[:, 4].sum()):8d} | {a[:, 1].mean():16.2f} "
              f"{a[:, 6].mean():7.2f} | "
              f"{a[:, 2].mean():18.2f} {a[:, 7].mean():7.2f} {a[:, 11].mean():7.2f} | {a[:, 3].max():12.2f} "
              f"{a[:, 8].max():7.2f} | {a[:, 5].mean():15.2f} {a[:, 10].mean():7.2f} | {excluded:8d}", flush=True)
    print("means over the boards (turn, first second, RMSE, within 2 sigma), the largest error of any board (max),"
          " runs in which an IMU was excluded (both modes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
