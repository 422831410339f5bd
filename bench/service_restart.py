"""The service restarted in flight: the attitude from the first sample it reads, against truth.

Under systemd the service is restarted where it crashed or its loop hung (``systemd/vimu-mav.service``:
``Restart=on-failure``, ``WatchdogSec=10s``, ``RestartSec=5s``), in the air as well as on the ground. The
board runs on: the new process starts on its stream mid-manoeuvre, with no attitude, no gyro bias and no
reference field of its own. Two IMUs, 2 × 100 Hz (``--rate``); the service starts at T0 = 12 + 1.3 × seed
s into the profile, so that the starts fall in different phases of the manoeuvres, and runs 30 s.

Per board the script prints the RMSE of the attitude (total rotation angle) and of the inclination over
windows after the start, and beside each the same board's RMSE over the same span of time when the
service ran from the board's boot on the ground ("from boot"), which had its stationary alignment there.
The last rows are the means; then the IMU exclusions in the 30 s after the start, restarted and from
boot (a fresh fusion has learned no relative offsets and no noise floors yet).

    python bench/service_restart.py                   # flight, 6 boards
    python bench/service_restart.py --scenario hover --seeds 12
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from fusion_gain import _decl_quat, _qmul_rows, decode, inclination_deg, mounts_from_sim, quat_angle_deg, \
    service_estimator_params
from vimu_mav.pipeline import Pipeline, PipelineConfig
from vimu_mav.sim import BoardSim, SimConfig

RUN_S = 30.0
WINDOWS = ((0.0, 1.0), (1.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, 30.0))


def attitude(sim: BoardSim, truth: dict, start_s: float, t0: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(epoch times s, attitude error deg, inclination error deg, IMU exclusions from ``t0`` on) of the
    service's virtual-IMU estimator started on the samples from ``start_s`` on (board time)."""
    pc = PipelineConfig(mounts=tuple(mounts_from_sim(sim, truth)),
                        estimator_params=service_estimator_params("quaternion"))
    pipe = Pipeline(pc)
    ts, qf = [], []
    excl = 0
    for s in decode(sim):
        if s.t_us * 1e-6 < start_s:
            continue
        for e in pipe.step_sample(s):
            ts.append(e.t_us * 1e-6)
            qf.append(e.nav.q_nb)
            excl += sum("EXCLUDED" in x for x in e.events if e.t_us * 1e-6 >= t0)
    t = np.array(ts)
    tu = truth["t_us"]
    i = np.clip(np.searchsorted(tu, t * 1e6, "right") - 1, 0, len(tu) - 1)
    q = _qmul_rows(_decl_quat(truth), np.array(qf))
    return t, quat_angle_deg(q, truth["q_nb"][i]), inclination_deg(q, truth["q_nb"][i]), excl


def window_rmse(t: np.ndarray, x: np.ndarray, t0: float) -> list[float]:
    out = []
    for a, b in WINDOWS:
        m = (t >= t0 + a) & (t < t0 + b)
        out.append(float(np.sqrt(np.mean(x[m] ** 2))) if m.any() else float("nan"))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="flight")
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--rate", type=float, default=100.0, help="IMU rate, Hz (above 100: the chips' ODR too)")
    a = ap.parse_args(argv)
    head = " ".join(f"{f'{lo:g}-{hi:g} s':>15}" for lo, hi in WINDOWS)
    print(f"{a.scenario}, 2 × {a.rate:g} Hz: RMSE (deg) over windows after the service's start, "
          f"restarted / from boot\n")
    print(f"{'board':>5} {'T0 s':>6} {'':>12} {head}")
    rows = []
    excl = [0, 0]
    for seed in range(a.first_seed, a.first_seed + a.seeds):
        t0 = 12.0 + 1.3 * seed
        cfg = SimConfig(scenario=a.scenario, duration_s=t0 + RUN_S, seed=seed, n_imu=2, rate_hz=a.rate,
                        odr_hz=a.rate if a.rate > 100.0 else None)
        sim = BoardSim(cfg)
        truth = sim.truth()
        tr, er, ir, xr = attitude(sim, truth, t0, t0)
        tb, eb, ib, xb = attitude(sim, truth, 0.0, t0)
        excl[0] += xr
        excl[1] += xb
        row = [window_rmse(tr, er, t0), window_rmse(tb, eb, t0), window_rmse(tr, ir, t0), window_rmse(tb, ib, t0)]
        rows.append(row)
        for j, label in ((0, "attitude"), (2, "inclination")):
            cells = " ".join(f"{x:7.2f} /{y:6.2f}" for x, y in zip(row[j], row[j + 1]))
            print(f"{seed if j == 0 else '':>5} {f'{t0:.1f}' if j == 0 else '':>6} {label:>12} {cells}",
                  flush=True)
    m = np.mean(np.array(rows), axis=0)
    for j, label in ((0, "attitude"), (2, "inclination")):
        cells = " ".join(f"{x:7.2f} /{y:6.2f}" for x, y in zip(m[j], m[j + 1]))
        print(f"{'mean':>5} {'':>6} {label:>12} {cells}")
    print(f"\nIMU exclusions over the 30 s after the start: restarted {excl[0]}, from boot {excl[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
