"""The service restarted in flight: the attitude from the first sample it reads, against truth.

Under systemd the service is restarted where it crashed or its loop hung (``systemd/vimu-mav.service``:
``Restart=on-failure``, ``WatchdogSec=10s``, ``RestartSec=5s``), in the air as well as on the ground. The
board runs on: the new process starts on its stream mid-manoeuvre, with no attitude, no gyro bias and no
reference field of its own. Two IMUs, 2 × 100 Hz (``--rate``); the service starts at T0 = 12 + 1.3 × seed
s into the profile, so that the starts fall in different phases of the manoeuvres, and runs 30 s.

Per board the script prints the RMSE of the attitude (total rotation angle) and of the inclination over
windows after the start, three figures each:

- ``cold``: the new process with nothing of the old one (after a board reset, or without a resume file);
- ``resumed``: the new process with the gyro biases of the old one (``resume.py``: the service saves
  them every ``resume_period_s``, 10 s, and takes them over when the board's boot is the same), saved
  ``RESUME_AGE_S`` before the start, the old process's run from the board's boot;
- ``boot``: that run itself over the same span of time, which had its stationary alignment on the ground.

The last rows are the means; then the IMU exclusions in the 30 s after the start (a fresh fusion has
learned no relative offsets and no noise floors yet).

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
from vimu_mav.resume import ResumeState
from vimu_mav.sim import BoardSim, SimConfig

RUN_S = 30.0
#: the resume state's age at the start (s): saved one period (10 s) before it, the old process's last save
#: before a crash at worst; systemd's RestartSec and the watchdog's timeout fall within it
RESUME_AGE_S = 10.0
WINDOWS = ((0.0, 1.0), (1.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, 30.0))


def attitude(sim: BoardSim, truth: dict, start_s: float, t0: float, resume: ResumeState | None = None,
             save_s: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, ResumeState | None]:
    """(epoch times s, attitude error deg, inclination error deg, IMU exclusions from ``t0`` on, the resume
    state at ``save_s``) of the service's virtual-IMU estimator started on the samples from ``start_s`` on
    (board time), taking over ``resume``."""
    pc = PipelineConfig(mounts=tuple(mounts_from_sim(sim, truth)),
                        estimator_params=service_estimator_params("quaternion"))
    pipe = Pipeline(pc)
    pipe.resume(resume)
    ts, qf = [], []
    excl = 0
    saved = None
    for s in decode(sim):
        if s.t_us * 1e-6 < start_s:
            continue
        if save_s is not None and saved is None and s.t_us * 1e-6 >= save_s:
            saved = pipe.resume_state()
        for e in pipe.step_sample(s):
            ts.append(e.t_us * 1e-6)
            qf.append(e.nav.q_nb)
            excl += sum("EXCLUDED" in x for x in e.events if e.t_us * 1e-6 >= t0)
    t = np.array(ts)
    tu = truth["t_us"]
    i = np.clip(np.searchsorted(tu, t * 1e6, "right") - 1, 0, len(tu) - 1)
    q = _qmul_rows(_decl_quat(truth), np.array(qf))
    return t, quat_angle_deg(q, truth["q_nb"][i]), inclination_deg(q, truth["q_nb"][i]), excl, saved


def window_rmse(t: np.ndarray, x: np.ndarray, t0: float) -> list[float]:
    out = []
    for a, b in WINDOWS:
        m = (t >= t0 + a) & (t < t0 + b)
        out.append(float(np.sqrt(np.mean(x[m] ** 2))) if m.any() else float("nan"))
    return out


def _cells(modes: list[list[float]]) -> str:
    """One string per window: the modes' figures, cold / resumed / from boot."""
    return " ".join(f"{c:7.2f}/{r:5.2f}/{b:5.2f}" for c, r, b in zip(*modes))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="flight")
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--rate", type=float, default=100.0, help="IMU rate, Hz (above 100: the chips' ODR too)")
    a = ap.parse_args(argv)
    head = " ".join(f"{f'{lo:g}-{hi:g} s':>20}" for lo, hi in WINDOWS)
    print(f"{a.scenario}, 2 × {a.rate:g} Hz: RMSE (deg) over windows after the service's start, "
          f"cold / resumed / from boot\n")
    print(f"{'board':>5} {'T0 s':>6} {'':>12} {head}")
    rows = []
    excl = [0, 0, 0]
    for seed in range(a.first_seed, a.first_seed + a.seeds):
        t0 = 12.0 + 1.3 * seed
        cfg = SimConfig(scenario=a.scenario, duration_s=t0 + RUN_S, seed=seed, n_imu=2, rate_hz=a.rate,
                        odr_hz=a.rate if a.rate > 100.0 else None)
        sim = BoardSim(cfg)
        truth = sim.truth()
        tb, eb, ib, xb, saved = attitude(sim, truth, 0.0, t0, save_s=t0 - RESUME_AGE_S)
        tc, ec, ic, xc, _ = attitude(sim, truth, t0, t0)
        tr, er, ir, xr, _ = attitude(sim, truth, t0, t0, resume=saved)
        for k, x in enumerate((xc, xr, xb)):
            excl[k] += x
        row = [[window_rmse(t, x, t0) for t, x in ((tc, ec), (tr, er), (tb, eb))],
               [window_rmse(t, x, t0) for t, x in ((tc, ic), (tr, ir), (tb, ib))]]
        rows.append(row)
        for j, label in ((0, "attitude"), (1, "inclination")):
            print(f"{seed if j == 0 else '':>5} {f'{t0:.1f}' if j == 0 else '':>6} {label:>12} {_cells(row[j])}",
                  flush=True)
    m = np.mean(np.array(rows), axis=0)
    for j, label in ((0, "attitude"), (1, "inclination")):
        print(f"{'mean':>5} {'':>6} {label:>12} {_cells(m[j])}")
    print(f"\nIMU exclusions over the 30 s after the start: cold {excl[0]}, resumed {excl[1]}, "
          f"from boot {excl[2]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
