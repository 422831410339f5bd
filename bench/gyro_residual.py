"""What the slow gyro gate of the virtual IMU sees in nominal flight, and why its threshold has the
parts it has (vimu_mav.fusion.FusionParams: a per-axis skew dead zone T·LP(|ω̇_c|), then fixed +
scale·LP(|ω|)).

Two IMUs, ``flight`` profile (vibration, yaw turns, translations, lever arms), through the service's
pure core (``pipeline.Pipeline``). Per epoch: the slow low-pass (``tau_slow_s``) of the residual
r = y₀ − y₁ between the two aligned, offset-corrected gyros, and the same low-pass of the part the
simulator's truth explains by the chips' sampling skew in manoeuvres, δ·ω̇ (δ: the difference of the
two chips' true sample instants in that epoch, ω̇: the true angular acceleration low-passed at 5 Hz
as the gate's). Prints the residual's peak with and without that part, the threshold's parts, the
residual left after the dead zone, and the peak statistic of the gate as it is (the fusion's own) and
of the former fixed gate (0.86 °/s + 0.01·|ω|) on the residual.

    python bench/gyro_residual.py                  # 1800 s, seed 1234 (the nominal run of faults.py)
    python bench/gyro_residual.py --duration 300 --rate 400
"""
from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import fusion_gain
from vimu_mav.ahrs import butter2_coeffs, lp2_vec
from vimu_mav.fusion import FusionParams
from vimu_mav.pipeline import Pipeline, PipelineConfig
from vimu_mav.sim import BoardSim, SimConfig

DEG = math.pi / 180.0


def lp1(x: np.ndarray, tau_s: float, dt_s: np.ndarray) -> np.ndarray:
    """First-order low-pass y += k (x − y), k = dt / (τ + dt), as the fusion's residual low-passes."""
    y = np.zeros_like(x)
    s = np.zeros(x.shape[1:])
    for i in range(len(x)):
        s = s + dt_s[i] / (tau_s + dt_s[i]) * (x[i] - s)
        y[i] = s
    return y


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=1800.0)
    ap.add_argument("--seed", type=int, default=1234)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--settle", type=float, default=10.0, help="seconds left out at the start (offset learning)")
    args = ap.parse_args(argv)
    rate = dict(rate_hz=args.rate, odr_hz=args.rate if args.rate > 100.0 else None)
    cfg = SimConfig(scenario="flight", duration_s=args.duration, seed=args.seed, n_imu=2, **rate)
    sim = BoardSim(cfg)
    events = fusion_gain.decode(sim)
    truth = sim.truth()
    params = FusionParams()
    pc = PipelineConfig(mounts=tuple(fusion_gain.mounts_from_sim(sim, truth, True)), estimator="quaternion",
                        estimator_params=fusion_gain.service_estimator_params("quaternion"), fusion=params)
    pipe = Pipeline(pc)
    vi = pipe.fusion
    t_us_truth = truth["t_us"]
    st = truth["imu_sample_t_s"]
    # the true angular acceleration through the same 5 Hz second-order low-pass as the gate's ω̇: the
    # manoeuvres (δ·ω̇ is linear in δ only where ω̇ changes slowly over δ; the 45-52 Hz motor vibration
    # does not, and sampled at two instants it is the vibration's own residual)
    c = butter2_coeffs(params.alpha_tau_s, 1.0 / args.rate)
    lp_st = [math.nan] * 6
    alpha = np.array([lp2_vec(a, lp_st, c) for a in truth["alpha_body_rads2"]])
    rows, model, thr, wn, own = [], [], [], [], []
    for s in events:
        out = pipe.step_sample(s)
        if not out:
            continue
        bodies = vi.last_bodies
        if bodies[0] is None or bodies[1] is None:
            continue            # a split epoch: no pair residual this epoch
        t = out[-1].t_us
        g0 = np.array(bodies[0].gyr_rads) - np.array(vi.gyr_offset_rads(0))
        g1 = np.array(bodies[1].gyr_rads) - np.array(vi.gyr_offset_rads(1))
        i = int(np.clip(np.searchsorted(t_us_truth, t, "right") - 1, 0, len(t_us_truth) - 1))
        rows.append((t * 1e-6, *(g0 - g1)))
        model.append(alpha[i] * (st[i, 0] - st[i, 1]))
        thr.append(vi.slow_gate_threshold())
        own.append(vi.gate_statistics(0)[1])
        wn.append(float(np.linalg.norm(out[-1].virtual.gyr_rads)))
    R = np.array(rows)
    t = R[:, 0]
    dt = np.diff(t, prepend=t[0] - 1.0 / args.rate)
    r = R[:, 1:4]
    model = np.array(model)
    thr = np.array(thr)
    tot = thr[:, 0] + thr[:, 1]             # what divides the residual left after the dead zone (thr[:, 2])
    m = t >= args.settle
    S = np.linalg.norm(lp1(r, params.tau_slow_s, dt), axis=1)
    S_rest = np.linalg.norm(lp1(r - model, params.tau_slow_s, dt), axis=1)
    old = 0.015 + 0.01 * np.array(wn)

    def pk(x: np.ndarray) -> str:
        return f"max {np.degrees(x[m].max()):.3f}, p99.9 {np.degrees(np.percentile(x[m], 99.9)):.3f}, " \
               f"median {np.degrees(np.median(x[m])):.3f} deg/s"

    own = np.array(own)
    left = own * tot                        # the fusion's own residual after the dead zone (holds over split epochs)
    print(f"# slow gyro residual, nominal flight {args.duration:g} s, seed {args.seed}, 2 IMUs at {args.rate:g} Hz "
          f"(tau_slow_s {params.tau_slow_s:g} s; from t >= {args.settle:g} s)")
    print(f"slow residual r, low-passed here (no hold over split epochs):  {pk(S)}")
    print(f"  and of r without the chips' skew in manoeuvres, r - d.w'_5Hz: {pk(S_rest)}")
    print(f"threshold parts: fixed {np.degrees(thr[m, 0].max()):.3f} deg/s; scale allowance {pk(thr[:, 1])}; "
          f"skew dead zone (length over the axes) {pk(thr[:, 2])}")
    print(f"the fusion's slow residual after its dead zone: {pk(left)}")
    print(f"peak statistic: {float(own[m].max()):.3f} (the gate as it is); {float((S / old)[m].max()):.3f} (the "
          "former 0.86 deg/s + 0.01 |w| on r); a gate fires once the excess over 1 persists")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
